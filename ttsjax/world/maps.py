"""Map registries: map names -> scene files.

The committed registry is `scenes/maps/` (`index.json` lists each map's file, style and role; role "seen" maps
serve the `ts` and `uo` splits, role "unseen" maps only the `um` split): `list_maps`, `map_info`, `load_map`.
Your own maps come in as a `MapSource` (`open_maps(path)`): a folder with its own `index.json`, a folder
without one (indexed from its `*.json` scene files, by their `name` field), or one scene file. Nothing here
is configured by the environment: a source is passed to whatever needs it (`episodes.load_episodes(path,
maps=...)`), and an episode read from a file keeps the file of its map (`Episode.map_file`, `episode_map`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from pathlib import Path

from ttsjax.world import scene as sc
from ttsjax.world.paths import SCENES_DIR

# The repository's scenes/maps, found from the package so it works from an editable install and a clean clone.
MAPS_DIR = SCENES_DIR / "maps"
INDEX_FORMAT = "ttsjax.maps/1"
ROLES = ("seen", "unseen")
HOW_TO_ADD = ("to fly in a map of your own, pass the folder or the file holding it (--maps DIR_OR_FILE; "
              "docs/formats.md, 'Bring your own world')")


class UnknownMapError(sc.SceneFormatError, KeyError):
    """A map name no registry or source holds (a user error: the message lists the known names and says how
    to add one). A KeyError too, as `load_map` raised before."""

    __str__ = ValueError.__str__       # KeyError's would quote the message


def _read_json(path: Path, what: str):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise sc.SceneFormatError(f"{path}: no such {what}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise sc.SceneFormatError(f"{path}: cannot be read ({e})") from None
    except json.JSONDecodeError as e:
        raise sc.SceneFormatError(f"{path}: not valid JSON ({e})") from None


def _index(maps_dir: Path) -> dict:
    path = maps_dir / "index.json"
    if not path.is_file():
        raise sc.SceneFormatError(f"{path}: no map index (run experiments/build_maps.py)")
    d = _read_json(path, "map index")
    if not isinstance(d, dict) or d.get("format") != INDEX_FORMAT or not isinstance(d.get("maps"), dict):
        raise sc.SceneFormatError(f"{path}: expected {{'format': {INDEX_FORMAT!r}, 'maps': {{...}}}}")
    for name, info in d["maps"].items():
        if not isinstance(info, dict):
            raise sc.SceneFormatError(f"{path}: maps['{name}'] must be an object {{file, style, role}}")
        for key in ("file", "style", "role"):
            if key not in info:
                raise sc.SceneFormatError(f"{path}: maps['{name}']: missing field '{key}'")
        if info["role"] not in ROLES:
            raise sc.SceneFormatError(
                f"{path}: maps['{name}']: field 'role' = {info['role']!r} is not one of {list(ROLES)}"
            )
    return d["maps"]


@dataclasses.dataclass(frozen=True)
class MapSource:
    """Map names -> scene files. `origin`: the folder or file it was opened from; `entries`: {name: info}, each
    info an index entry (`file`, `style`, `role`; `role` None outside an index) plus `path`, the file."""

    origin: Path
    entries: dict

    def names(self, role: str | None = None) -> list[str]:
        return [n for n, info in self.entries.items() if role is None or info.get("role") == role]

    def __contains__(self, name) -> bool:
        return name in self.entries

    def info(self, name: str) -> dict:
        if name not in self.entries:
            raise UnknownMapError(f"unknown map {name!r}; maps in {self.origin}: {self.names()}")
        return dict(self.entries[name])

    def path(self, name: str) -> Path:
        return self.info(name)["path"]

    def load(self, name: str) -> sc.Scene:
        """The map's scene (cached by file; read-only arrays)."""
        return load_map_file(self.path(name), name)


def _source_from_index(folder: Path) -> MapSource:
    entries = {n: {**info, "path": folder / info["file"]} for n, info in _index(folder).items()}
    return MapSource(folder, entries)


def _scene_name(path: Path) -> tuple[str, str | None]:
    """(name, style) of a scene file, read without building it (a malformed file raises its error)."""
    d = _read_json(path, "scene file")
    if not isinstance(d, dict) or d.get("format") != sc.SCENE_FORMAT:
        got = d.get("format") if isinstance(d, dict) else type(d).__name__
        raise sc.SceneFormatError(f"{path}: field 'format' = {got!r}, expected {sc.SCENE_FORMAT!r} (every .json "
                                  "file of a maps folder without index.json is read as a map)")
    if not isinstance(d.get("name"), str) or not d["name"]:
        raise sc.SceneFormatError(f"{path}: field 'name' must be a non-empty string (the map's name)")
    return d["name"], d.get("style") if isinstance(d.get("style"), str) else None


def open_maps(path) -> MapSource:
    """The maps at `path`: a folder with an `index.json` (the committed registry's format), a folder without
    one (every `*.json` in it is a scene file, named by its `name` field), or one scene file."""
    path = Path(path).expanduser().resolve()
    if path.is_file() and path.name == "index.json":
        path = path.parent
    if path.is_dir():
        if (path / "index.json").is_file():
            return _source_from_index(path)
        entries: dict = {}
        for f in sorted(p for p in path.glob("*.json") if not p.name.startswith(".")):
            name, style = _scene_name(f)
            if name in entries:
                raise sc.SceneFormatError(f"{f}: map name {name!r} is also the name of {entries[name]['path']}")
            entries[name] = {"file": f.name, "style": style, "role": None, "path": f}
        if not entries:
            raise sc.SceneFormatError(f"{path}: holds no map (.json scene files, or an index.json)")
        return MapSource(path, entries)
    if path.is_file():
        name, style = _scene_name(path)
        return MapSource(path, {name: {"file": path.name, "style": style, "role": None, "path": path}})
    raise sc.SceneFormatError(f"{path}: no such map folder or file")


@functools.lru_cache(maxsize=1)
def committed() -> MapSource:
    """The committed registry, `scenes/maps/index.json`."""
    return _source_from_index(MAPS_DIR)


def combined(user: MapSource | None) -> MapSource:
    """`user`'s maps, then the committed ones. A user map may not take a committed map's name unless it is the
    same file content (a copy): SceneFormatError naming both files."""
    base = committed()
    if user is None:
        return base
    for name, info in user.entries.items():
        if name in base and file_sha256(info["path"]) != file_sha256(base.path(name)):
            raise sc.SceneFormatError(f"{info['path']}: map {name!r} has the name of a committed map "
                                      f"({base.path(name)}); give yours another name (its field 'name')")
    return MapSource(user.origin, {**base.entries, **user.entries})


def list_maps(role: str | None = None) -> list[str]:
    """Names of the committed maps in index order; `role` ("seen"/"unseen") filters them."""
    if role is not None and role not in ROLES:
        raise KeyError(f"unknown map role {role!r}; valid roles: {list(ROLES)}")
    return committed().names(role)


def unknown_map(name: str, known) -> UnknownMapError:
    return UnknownMapError(f"unknown map {name!r}; known maps: {list(known)}; {HOW_TO_ADD}")


def map_info(name: str) -> dict:
    """The index entry of a committed map: file, style, role, and where known seed, source, n_geoms, extent."""
    maps = committed().entries
    if name not in maps:
        raise unknown_map(name, maps)
    return {k: v for k, v in maps[name].items() if k != "path"}


@functools.lru_cache(maxsize=None)
def load_map(name: str) -> sc.Scene:
    """The committed map's scene, read once and cached (its arrays are read-only: copy before changing them)."""
    map_info(name)
    return load_map_file(MAPS_DIR / map_info(name)["file"], name)


def _stat_key(path) -> tuple[str, int, int]:
    p = Path(path).resolve()
    try:
        st = p.stat()
    except FileNotFoundError:
        raise sc.SceneFormatError(f"{p}: no such file") from None
    return str(p), st.st_mtime_ns, st.st_size


def load_map_file(path, name: str | None = None) -> sc.Scene:
    """The scene in `path`, cached while the file is unchanged (its arrays are read-only); with `name`, the
    file's map must have that name."""
    scene = _load_file(*_stat_key(path))
    if name is not None and scene.name != name:
        raise sc.SceneFormatError(f"{path}: holds map {scene.name!r} (its field 'name'), not {name!r}")
    return scene


@functools.lru_cache(maxsize=64)
def _load_file(path: str, mtime_ns: int, size: int) -> sc.Scene:
    scene = sc.load_scene(path)
    for arr in vars(scene.geoms).values():
        arr.flags.writeable = False
    return scene


def file_sha256(path) -> str:
    """The sha256 of a file's bytes (cached while the file is unchanged)."""
    return _sha256(*_stat_key(path))


@functools.lru_cache(maxsize=256)
def _sha256(path: str, mtime_ns: int, size: int) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def episode_map(episode) -> sc.Scene:
    """The scene an episode is flown in: the file it was resolved to when read (`Episode.map_file`), else the
    committed map of its name."""
    if getattr(episode, "map_file", None):
        return load_map_file(episode.map_file, episode.scene)
    return load_map(episode.scene)


def episode_map_unseen(episode) -> bool:
    """Whether an episode's map is of role "unseen" (held out of training; the `um` split's maps). A map read
    from the user's own file or folder has no role unless its index gives one: not unseen."""
    if getattr(episode, "map_file", None):
        return False
    try:
        return map_info(episode.scene).get("role") == "unseen"
    except KeyError:
        return False


def episode_map_path(episode) -> Path:
    """The file of `episode_map(episode)`."""
    if getattr(episode, "map_file", None):
        return Path(episode.map_file)
    return MAPS_DIR / map_info(episode.scene)["file"]
