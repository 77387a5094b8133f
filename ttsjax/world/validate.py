"""Check map and episode files a user wrote, reporting every problem at once (`ttsjax scene validate`).

`problems(paths, maps=None)` reads each file by its kind (a `.json` scene file or map index, a `.jsonl` /
`.jsonl.gz` episode file; a folder: its index or its map files, and its episode files) and returns one message
per problem, each naming the file, the geom or line, the
field and the problem:

- format errors: everything `load_scene` / `load_episodes` would refuse, but all of them (every geom of a map;
  every line of an episode file, its first problem each), including a geom size a type does not read (a
  cylinder given 3 sizes), colours outside 0..1, and the categories reserved for an episode's objects;
- for each episode that parses, on its map (from `maps`, the maps among `paths`, or the committed ones): a
  start inside a geom or within the UAV's radius of one; a target or distractor inside a map geom; a reference
  path that comes closer to a geom than the UAV's radius (it collides); a path end without a clear line of
  sight to the target's centre (the stop detector could not see it from there).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ttsjax.world import episodes as E
from ttsjax.world import maps as M
from ttsjax.world import planner
from ttsjax.world import scene as sc

SIGHT_STEP = 0.1     # metres between samples of the sight line; a sample within half of it of a geom blocks it


def kind_of(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(".jsonl") or name.endswith(".jsonl.gz"):
        return "episodes"
    if name == "index.json":
        return "index"
    if name.endswith(".json"):
        return "map"
    return "unknown"


def map_problems(path: Path) -> tuple[sc.Scene | None, list[str]]:
    """(scene or None, every problem) of one scene file."""
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None, [f"{path}: no such file"]
    except (OSError, UnicodeDecodeError) as e:
        return None, [f"{path}: cannot be read ({e})"]
    except json.JSONDecodeError as e:
        return None, [f"{path}: not valid JSON ({e})"]
    return sc.parse_scene(d, str(path))


def index_problems(path: Path) -> tuple[dict, list[str]]:
    """({name: scene} of the maps an index lists that are valid, every problem of the index and its maps)."""
    try:
        source = M.open_maps(path.parent)
    except sc.SceneFormatError as e:
        return {}, [str(e)]
    scenes, out = {}, []
    for name in source.names():
        scene, bad = map_problems(source.path(name))
        out += bad
        if scene is not None and scene.name != name:
            out.append(f"{source.path(name)}: holds map {scene.name!r} (its field 'name'), but {path} names it "
                       f"{name!r}")
        elif scene is not None:
            scenes[name] = scene
    return scenes, out


def _closest(geoms: sc.Geoms, points: np.ndarray) -> tuple[float, int, int]:
    """(smallest signed distance, its point index, its geom index) of points (N, 3) to geoms (inf if none)."""
    if not len(geoms) or not len(points):
        return np.inf, -1, -1
    best = (np.inf, -1, -1)
    step = max(1, 200_000 // len(geoms))
    for s in range(0, len(points), step):
        d = planner.geom_distance(geoms, points[s:s + step])
        i, g = np.unravel_index(int(np.argmin(d)), d.shape)
        if d[i, g] < best[0]:
            best = (float(d[i, g]), s + int(i), int(g))
    return best


def _geom_name(g: int, n_map: int, ep: E.Episode, map_geoms: sc.Geoms) -> str:
    if g < n_map:
        return f"geom {g} ({sc.CATEGORIES[int(map_geoms.category[g])]}) of map {ep.scene!r}"
    return "the episode's objects"


def episode_problems(ep: E.Episode, scene: sc.Scene, where: str) -> list[str]:
    """The geometric problems of one parsed episode on its map (see the module docstring)."""
    out = []
    r = planner.UAV_RADIUS
    g_map = scene.geoms
    objs = ep.object_geoms()
    everything = sc.Geoms.concatenate([g_map, objs])
    d, _, g = _closest(everything, ep.start_pos[None])
    if d < r:
        what = "inside" if d < 0 else f"{d:.2f} m from"
        out.append(f"{where}: field 'start_pos' = {ep.start_pos.tolist()} is {what} "
                   f"{_geom_name(g, len(g_map), ep, g_map)} (the UAV's radius is {r} m)")
    for field, obj, role in [("target", ep.target, "target")] + [
            (f"distractors[{i}]", o, "distractor") for i, o in enumerate(ep.distractors)]:
        d, _, g = _closest(g_map, obj.geoms(role).pos)
        if d < 0:
            out.append(f"{where}: field '{field}.pos' = {obj.pos.tolist()}: the {obj.type} is inside geom {g} "
                       f"({sc.CATEGORIES[int(g_map.category[g])]}) of map {ep.scene!r}")
    samples = planner.sample_polyline(ep.reference_path, 0.25)
    d, i, g = _closest(everything, samples)
    if d < r:
        out.append(f"{where}: field 'reference_path' collides: at {np.round(samples[i], 2).tolist()} it is "
                   f"{'inside' if d < 0 else f'{d:.2f} m from'} {_geom_name(g, len(g_map), ep, g_map)} "
                   f"(the UAV's radius is {r} m)")
    end, centre = ep.reference_path[-1], ep.target_position
    others = sc.Geoms.concatenate([g_map] + [o.geoms("distractor") for o in ep.distractors])
    sight = planner.sample_polyline(np.stack([end, centre]), SIGHT_STEP)
    d, i, g = _closest(others, sight)
    if d < SIGHT_STEP / 2:
        blocker = (f"geom {g} ({sc.CATEGORIES[int(g_map.category[g])]}) of map {ep.scene!r}" if g < len(g_map)
                   else "a distractor")
        out.append(f"{where}: field 'reference_path' ends at {np.round(end, 2).tolist()} without a line of sight to "
                   f"the target's centre {np.round(centre, 2).tolist()}: {blocker} is in the way "
                   f"{np.linalg.norm(sight[i] - end):.1f} m along it")
    return out


def episode_file_problems(path: Path, scenes: dict) -> list[str]:
    """Every problem of an episode file: each line's format problem, or its geometry on its map."""
    try:
        lines = E.read_lines(path)
    except sc.SceneFormatError as e:
        return [str(e)]
    if not lines:
        return [f"{path}: holds no episodes"]
    out, seen = [], {}
    for n, line in lines:
        where = f"{path}: line {n}"
        try:
            d = json.loads(line)
        except json.JSONDecodeError as e:
            out.append(f"{where}: not valid JSON ({e})")
            continue
        try:
            ep = E.episode_from_dict(d, where, known_scenes=set(scenes))
        except sc.SceneFormatError as e:
            out.append(str(e))
            continue
        where = f"{where} (episode {ep.episode_id!r})"
        if ep.episode_id in seen:
            out.append(f"{where}: field 'episode_id' = {ep.episode_id!r} repeats line {seen[ep.episode_id]}")
        seen.setdefault(ep.episode_id, n)
        scene = scenes[ep.scene]
        if scene is None:
            continue                      # the map has its own problems, reported with it
        out += episode_problems(ep, scene() if callable(scene) else scene, where)
    return out


def problems(paths, maps=None) -> list[str]:
    """Every problem of the files `paths` (maps and map indexes first, then episode files, which may fly in
    the maps given here, in `maps` (a folder or file of maps) or the committed maps)."""
    paths = [q for p in map(Path, paths) for q in (_folder_files(p) if p.is_dir() else [p])]
    out = []
    scenes: dict = {name: (lambda name=name: M.load_map(name)) for name in M.list_maps()}
    if maps is not None:
        try:
            source = M.combined(M.open_maps(maps))
        except sc.SceneFormatError as e:
            out.append(str(e))
        else:
            for name in source.names():
                scenes[name] = (lambda name=name, source=source: source.load(name))
    for p in paths:
        kind = kind_of(p)
        if kind == "map":
            scene, bad = map_problems(p)
            out += bad
            name = scene.name if scene is not None else _name_of(p)
            if name is not None:
                scenes[name] = scene
        elif kind == "index":
            found, bad = index_problems(p)
            out += bad
            scenes.update(found)
        elif kind == "unknown":
            out.append(f"{p}: not a map (.json), a map index (index.json) or an episode file (.jsonl, .jsonl.gz)")
    for p in paths:
        if kind_of(p) == "episodes":
            out += episode_file_problems(p, scenes)
    return out


def _folder_files(folder: Path) -> list[Path]:
    """A folder given as a FILE: its map index, or else its map files, then its episode files."""
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    index = [p for p in files if p.name == "index.json"]
    return index + [p for p in files if kind_of(p) == "episodes"] if index else [
        p for p in files if kind_of(p) in ("map", "episodes")]


def _name_of(path: Path) -> str | None:
    """The `name` field of a map file that did not validate (its episodes are then not checked), if readable."""
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return d.get("name") if isinstance(d, dict) and isinstance(d.get("name"), str) else None
