"""Where a run's episodes and maps come from, and the record of them a results folder keeps.

A run reads the built-in splits (`episodes.load_split`), or an episode file of your own with the maps it names
(`read_episodes(file, maps)`: maps of your own from a folder or a file, `maps.open_maps`, the committed ones by
name). `record(episodes)` is what config.json keeps of them: the content hash of every episode file and map
file used (compared when a run resumes) and their paths (where to find them again; not compared, so a run can
be resumed from another checkout or after the files moved). `changes(stored, new)` says which file changed.
"""

from __future__ import annotations

from pathlib import Path

from ttsjax.world import episodes as E
from ttsjax.world import maps as M


def read_episodes(file, maps=None) -> list[E.Episode]:
    """The episodes of `file` (.jsonl or .jsonl.gz); `maps`: a folder or file of maps of your own (or a
    `MapSource`) where the episodes' maps are looked up before the committed ones."""
    source = maps if isinstance(maps, M.MapSource) or maps is None else M.open_maps(maps)
    return E.load_episodes(file, maps=source)


def split_names(episodes) -> list[str]:
    """The distinct `split` fields of `episodes`, in order of first appearance (a run's table columns)."""
    return list(dict.fromkeys(e.split for e in episodes))


def select(episodes, splits=None, first: int | None = None, where: str = "the file") -> tuple[list[str], list]:
    """(split names, episodes): the episodes whose split field is one of `splits` (None: every split, in order
    of first appearance), the first `first` of each. A split with no episode raises SceneFormatError listing
    the splits there are."""
    have = split_names(episodes)
    names = have if splits is None else list(dict.fromkeys(splits))
    missing = [s for s in names if s not in have]
    if missing:
        raise E.EpisodeFormatError(f"{where} holds no episode of split {missing[0]!r}; its splits (the episodes' "
                                   f"field 'split'): {', '.join(have)}")
    out = []
    for s in names:
        chosen = [e for e in episodes if e.split == s]
        out += chosen[:first] if first else chosen
    return names, out


def record(episodes, maps_option=None) -> tuple[dict, dict]:
    """(world, world_paths) for config.json. world: {"episode_files": [sha256, ...], "maps": {name: sha256}}
    of every file the episodes were read from and every map they fly in; world_paths: the same files' paths
    (and `maps_option`, the --maps given, resolved)."""
    files = list(dict.fromkeys(e.source for e in episodes if e.source))
    maps_used: dict[str, Path] = {}
    for e in episodes:
        if e.scene not in maps_used:
            maps_used[e.scene] = M.episode_map_path(e).resolve()
    world = {"episode_files": [M.file_sha256(f) for f in files],
             "maps": {name: M.file_sha256(p) for name, p in maps_used.items()}}
    paths = {"episode_files": [str(f) for f in files], "maps": {name: str(p) for name, p in maps_used.items()},
             "maps_option": str(Path(maps_option).expanduser().resolve()) if maps_option else None}
    return world, paths


def rerun_flags(paths: dict) -> str:
    """The --episodes / --maps flags that read the files of a `record`'s paths again ('' for built-in splits)."""
    files = [f for f in paths.get("episode_files", []) if not Path(f).resolve().is_relative_to(E.EPISODES_DIR)]
    if not files:
        return ""
    return " ".join([f"--episodes {f}" for f in files] + (
        [f"--maps {paths['maps_option']}"] if paths.get("maps_option") else []))


def changes(stored: dict, new: dict) -> list[str]:
    """What differs between the world of a stored config.json and a new one, each naming the file: an episode
    file or a map whose content changed, or episodes read from other files. Empty if the same (or if the stored
    config predates the record)."""
    old_w, new_w = stored.get("world"), new.get("world")
    if old_w is None or new_w is None:
        return []
    old_p, new_p = stored.get("world_paths") or {}, new.get("world_paths") or {}
    out = []
    old_files, new_files = old_w.get("episode_files", []), new_w.get("episode_files", [])
    old_fp, new_fp = old_p.get("episode_files", []), new_p.get("episode_files", [])
    if len(old_files) != len(new_files):
        flags = rerun_flags(old_p)
        then, now = ", ".join(old_fp) or "the built-in splits", ", ".join(new_fp) or "the built-in splits"
        out.append(f"the run read episodes from {then}" + (f" ({flags})" if flags else "") + f"; this one reads {now}")
        return out                        # other episodes: their maps differ too, which says nothing more
    else:
        for i, (a, b) in enumerate(zip(old_files, new_files)):
            if a != b:
                then = f" (the run read {old_fp[i]})" if i < len(old_fp) and old_fp[i] != new_fp[i] else ""
                out.append(f"episode file {new_fp[i]} changed since the run began: sha256 {a[:12]}... then, "
                           f"{b[:12]}... now{then}")
    old_m, new_m = old_w.get("maps", {}), new_w.get("maps", {})
    for name in list(dict.fromkeys(list(old_m) + list(new_m))):
        a, b = old_m.get(name), new_m.get(name)
        if a == b:
            continue
        if b is None:
            out.append(f"the run flew map {name!r} ({old_p.get('maps', {}).get(name)}); this one does not")
        elif a is None:
            out.append(f"map {name!r} ({new_p.get('maps', {}).get(name)}) was not flown by the run")
        else:
            out.append(f"map {name!r} in {new_p.get('maps', {}).get(name)} changed since the run began: sha256 "
                       f"{a[:12]}... then, {b[:12]}... now")
    return out
