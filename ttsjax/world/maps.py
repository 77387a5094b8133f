"""Registry of the committed maps in `scenes/maps/` (`index.json` lists each map's file, style and role).

Role "seen" maps serve the `ts` and `uo` splits, role "unseen" maps only the `um` split.
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

from ttsjax.world import scene as sc
from ttsjax.world.paths import SCENES_DIR

# The repository's scenes/maps, found from the package so it works from an editable install and a clean clone;
# TTSJAX_MAPS_DIR points elsewhere (a folder with its own index.json).
MAPS_DIR = Path(os.environ.get("TTSJAX_MAPS_DIR", SCENES_DIR / "maps"))
INDEX_FORMAT = "ttsjax.maps/1"
ROLES = ("seen", "unseen")


@functools.lru_cache(maxsize=None)
def _index(maps_dir: Path = MAPS_DIR) -> dict:
    path = maps_dir / "index.json"
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise sc.SceneFormatError(f"{path}: no map index (run experiments/build_maps.py)") from None
    except json.JSONDecodeError as e:
        raise sc.SceneFormatError(f"{path}: not valid JSON ({e})") from None
    if d.get("format") != INDEX_FORMAT or not isinstance(d.get("maps"), dict):
        raise sc.SceneFormatError(f"{path}: expected {{'format': {INDEX_FORMAT!r}, 'maps': {{...}}}}")
    for name, info in d["maps"].items():
        for key in ("file", "style", "role"):
            if key not in info:
                raise sc.SceneFormatError(f"{path}: maps['{name}']: missing field '{key}'")
        if info["role"] not in ROLES:
            raise sc.SceneFormatError(
                f"{path}: maps['{name}']: field 'role' = {info['role']!r} is not one of {list(ROLES)}"
            )
    return d["maps"]


def list_maps(role: str | None = None) -> list[str]:
    """Names of the committed maps in index order; `role` ("seen"/"unseen") filters them."""
    if role is not None and role not in ROLES:
        raise KeyError(f"unknown map role {role!r}; valid roles: {list(ROLES)}")
    return [n for n, info in _index().items() if role is None or info["role"] == role]


def map_info(name: str) -> dict:
    """The index entry of a map: file, style, role, and where known seed, source, n_geoms, extent."""
    maps = _index()
    if name not in maps:
        raise KeyError(f"unknown map {name!r}; valid maps: {list(maps)}")
    return dict(maps[name])


@functools.lru_cache(maxsize=None)
def load_map(name: str) -> sc.Scene:
    """The map's scene, read once and cached (its arrays are read-only: copy before changing them)."""
    scene = sc.load_scene(MAPS_DIR / map_info(name)["file"])
    for arr in vars(scene.geoms).values():
        arr.flags.writeable = False
    return scene
