"""Episodes: one navigation task each (map, start pose, target, distractors, instruction, reference path),
the benchmark splits, their generation and their file format (`docs/formats.md`, "Episode files").

Splits mirror the baseline benchmark: `ts` (seen maps, seen objects), `uo` (seen maps, unseen target types),
`um` (unseen maps, seen objects), small `ci_*` subsets of those, and `train` (seen maps and objects, its own
ids and seed). Every episode is generated from its own random stream `(seed, split, index)`, so any one can be
regenerated alone and a split file is byte-identical for the same seed.
"""

from __future__ import annotations

import dataclasses
import functools
import gzip
import io
import json
import math
import os
import zlib
from pathlib import Path

import numpy as np

from ttsjax.world import files, objects, planner
from ttsjax.world import scene as sc
from ttsjax.world.paths import SCENES_DIR

EPISODE_FORMAT = "ttsjax.episode/1"
EPISODES_DIR = Path(
    os.environ.get("TTSJAX_EPISODES_DIR", SCENES_DIR / "episodes")
)
EASY_MAX_LENGTH = 250.0  # metres; easy iff reference_length <= this (the baseline's split)
STOP_RANGE = 18.0  # metres; the baseline's stop detector fires below this depth to the target

INSTRUCTION_TEMPLATE = (
    "There is a target in the {orientation} of uav. "
    "Using your front as the x-axis and your right as the y-axis, "
    "The target is at a yaw angle of {angle} degrees from you. "
    "{description} Please control the drone and find the target."
)


class EpisodeFormatError(sc.SceneFormatError):
    """An episode file or record is malformed; the message names file, line/episode, field and problem."""


@dataclasses.dataclass(frozen=True)
class ObjectInstance:
    """An object placed in a map: catalogue type, centre of its base on the ground `pos` (3,), yaw (rad)."""

    type: str
    pos: np.ndarray
    yaw: float

    def geoms(self, role: str) -> sc.Geoms:
        return objects.object_geoms(self.type, self.pos, self.yaw, role=role)

    def to_dict(self) -> dict:
        return {"type": self.type, "pos": _r(self.pos), "yaw": round(float(self.yaw), 4)}


@dataclasses.dataclass(frozen=True)
class Episode:
    """One episode (host-side).

    Attributes:
      episode_id: unique id, e.g. "ts-00012".
      split: the split it belongs to.
      scene: map name (`maps.load_map`).
      start_pos: (3,) start position, metres (in the air).
      start_yaw: start heading, radians about +z from +x.
      target: the target object.
      distractors: look-alike objects near the target.
      instruction: the natural-language instruction (the baseline's template).
      reference_path: (P, 3) polyline from start_pos to near the target, metres.
      reference_length: its length, metres.
      difficulty: "easy" iff reference_length <= 250 m, else "hard".
    """

    episode_id: str
    split: str
    scene: str
    start_pos: np.ndarray
    start_yaw: float
    target: ObjectInstance
    distractors: tuple[ObjectInstance, ...]
    instruction: str
    reference_path: np.ndarray
    reference_length: float
    difficulty: str

    @property
    def target_position(self) -> np.ndarray:
        """(3,) centre of the target object (what the metrics measure to)."""
        return objects.object_centre(self.target.type, self.target.pos)

    def object_geoms(self) -> sc.Geoms:
        """Target and distractor geoms, categories "target" and "distractor"."""
        return sc.Geoms.concatenate(
            [self.target.geoms("target")] + [d.geoms("distractor") for d in self.distractors]
        )

    def to_dict(self) -> dict:
        return {
            "format": EPISODE_FORMAT,
            "episode_id": self.episode_id,
            "split": self.split,
            "scene": self.scene,
            "start_pos": _r(self.start_pos),
            "start_yaw": round(float(self.start_yaw), 4),
            "target": self.target.to_dict(),
            "distractors": [d.to_dict() for d in self.distractors],
            "instruction": self.instruction,
            "reference_path": [_r(p) for p in self.reference_path],
            "reference_length": round(float(self.reference_length), 2),
            "difficulty": self.difficulty,
        }

    def validate(self, where: str | None = None, known_scenes=None) -> None:
        """Raise EpisodeFormatError naming the field and the problem."""
        where = where or f"episode {self.episode_id!r}"

        def fail(field, problem):
            raise EpisodeFormatError(f"{where}: field '{field}' {problem}")

        for name in ("episode_id", "split", "scene", "instruction"):
            v = getattr(self, name)
            if not (isinstance(v, str) and v):
                fail(name, f"must be a non-empty string, got {v!r}")
        if known_scenes is not None and self.scene not in known_scenes:
            fail("scene", f"= {self.scene!r} is not a known map; known: {sorted(known_scenes)}")
        _check_vec(fail, "start_pos", self.start_pos, 3)
        if not math.isfinite(self.start_yaw):
            fail("start_yaw", "is not finite")
        for name, obj in [("target", self.target)] + [
            (f"distractors[{i}]", d) for i, d in enumerate(self.distractors)
        ]:
            if obj.type not in objects.CATALOGUE:
                fail(
                    f"{name}.type",
                    f"= {obj.type!r} is not an object type; valid: {sorted(objects.CATALOGUE)}",
                )
            _check_vec(fail, f"{name}.pos", obj.pos, 3)
            if not math.isfinite(obj.yaw):
                fail(f"{name}.yaw", "is not finite")
        path = np.asarray(self.reference_path)
        if path.ndim != 2 or path.shape[0] < 2 or path.shape[1] != 3:
            fail("reference_path", f"has shape {path.shape}, expected (P >= 2, 3)")
        if not np.all(np.isfinite(path)):
            fail("reference_path", "is not finite")
        if np.linalg.norm(path[0] - self.start_pos) > 0.05:
            fail("reference_path", f"starts at {path[0].tolist()}, not at start_pos {list(self.start_pos)}")
        length = planner.path_length(path)
        if not (
            math.isfinite(self.reference_length)
            and abs(self.reference_length - length) <= 0.05 + 1e-4 * length
        ):
            fail(
                "reference_length", f"= {self.reference_length} does not match the path's length {length:.2f}"
            )
        expected = difficulty_of(self.reference_length)
        if self.difficulty != expected:
            fail(
                "difficulty",
                f"= {self.difficulty!r} is inconsistent with reference_length "
                f"{self.reference_length:.2f} m (expected {expected!r}; easy iff <= {EASY_MAX_LENGTH} m)",
            )


def _r(v, nd: int = 2) -> list:
    return [round(float(x), nd) + 0.0 for x in np.asarray(v).reshape(-1)]


def _check_vec(fail, name, v, n):
    a = np.asarray(v)
    if a.shape != (n,):
        fail(name, f"has shape {a.shape}, expected ({n},)")
    if not np.all(np.isfinite(a)):
        fail(name, "is not finite")


def difficulty_of(reference_length: float) -> str:
    return "easy" if reference_length <= EASY_MAX_LENGTH else "hard"


# --------------------------------------------------------------------------------------------------------
# Instruction


def instruction_bearing(start_pos, start_yaw: float, end_pos) -> tuple[str, float]:
    """(orientation words, yaw angle in degrees) of `end_pos` seen from the start pose, in the UAV's body
    frame (x forward, y right): a point to the right has a positive angle. As in the baseline, a side
    word is used when its body-axis component exceeds 0.4 of the 3-D distance ("right front", "left")."""
    d = np.asarray(end_pos, float) - np.asarray(start_pos, float)
    c, s = math.cos(start_yaw), math.sin(start_yaw)
    fwd, right = d[0] * c + d[1] * s, d[0] * s - d[1] * c
    angle = math.degrees(math.atan2(right, fwd))
    norm = float(np.linalg.norm(d))
    side = "right" if right > 0.4 * norm else "left" if right < -0.4 * norm else ""
    ahead = "front" if fwd > 0.4 * norm else "back" if fwd < -0.4 * norm else ""
    words = " ".join(w for w in (side, ahead) if w)
    if not words:  # nearly vertical displacement: the baseline leaves this empty; name the larger component
        words = (
            ("right" if right > 0 else "left") if abs(right) >= abs(fwd) else ("front" if fwd > 0 else "back")
        )
    return words, angle


def object_sentence(type_name: str) -> str:
    desc = objects.get_type(type_name).description
    article = "an" if desc[:1].lower() in "aeiou" else "a"
    return f"The target is {article} {desc}."


def make_instruction(start_pos, start_yaw: float, end_pos, target_type: str) -> str:
    words, angle = instruction_bearing(start_pos, start_yaw, end_pos)
    return INSTRUCTION_TEMPLATE.format(
        orientation=words, angle=f"{float(round(angle)) + 0.0:.1f}", description=object_sentence(target_type)
    )


def episode_bearing(episode: Episode) -> float:
    """The instruction's yaw angle (degrees) for an episode: start pose -> end of the reference path."""
    return instruction_bearing(episode.start_pos, episode.start_yaw, episode.reference_path[-1])[1]


# --------------------------------------------------------------------------------------------------------
# File format


def episode_from_dict(d: dict, where: str = "<episode>", known_scenes=None) -> Episode:
    def fail(field, problem):
        raise EpisodeFormatError(f"{where}: field '{field}' {problem}")

    if not isinstance(d, dict):
        raise EpisodeFormatError(f"{where}: must be a JSON object")
    if "episode_id" in d:
        where = f"{where} (episode {d['episode_id']!r})"
    if d.get("format", EPISODE_FORMAT) != EPISODE_FORMAT:
        fail("format", f"= {d.get('format')!r}, expected {EPISODE_FORMAT!r}")
    for key in (
        "episode_id",
        "split",
        "scene",
        "start_pos",
        "start_yaw",
        "target",
        "distractors",
        "instruction",
        "reference_path",
        "reference_length",
        "difficulty",
    ):
        if key not in d:
            raise EpisodeFormatError(f"{where}: missing field '{key}'")

    def number(field, v):
        if not (isinstance(v, (int, float)) and not isinstance(v, bool)):
            fail(field, f"must be a number, got {v!r}")
        if not math.isfinite(v):
            fail(field, "is not finite")
        return float(v)

    def vec(field, v, n):
        if not (isinstance(v, list) and len(v) == n):
            fail(field, f"must be a list of {n} numbers, got {v!r}"[:200])
        return np.array([number(field, x) for x in v])

    def obj(field, v):
        if not isinstance(v, dict):
            fail(field, "must be an object {type, pos, yaw}")
        for k in ("type", "pos", "yaw"):
            if k not in v:
                raise EpisodeFormatError(f"{where}: missing field '{field}.{k}'")
        if v["type"] not in objects.CATALOGUE:
            fail(
                f"{field}.type", f"= {v['type']!r} is not an object type; valid: {sorted(objects.CATALOGUE)}"
            )
        return ObjectInstance(
            type=v["type"], pos=vec(f"{field}.pos", v["pos"], 3), yaw=number(f"{field}.yaw", v["yaw"])
        )

    if not isinstance(d["distractors"], list):
        fail("distractors", "must be a list")
    path = d["reference_path"]
    if not (isinstance(path, list) and len(path) >= 2):
        fail("reference_path", "must be a list of at least 2 points [x, y, z]")
    ep = Episode(
        episode_id=d["episode_id"],
        split=d["split"],
        scene=d["scene"],
        start_pos=vec("start_pos", d["start_pos"], 3),
        start_yaw=number("start_yaw", d["start_yaw"]),
        target=obj("target", d["target"]),
        distractors=tuple(obj(f"distractors[{i}]", v) for i, v in enumerate(d["distractors"])),
        instruction=d["instruction"],
        reference_path=np.stack([vec(f"reference_path[{i}]", p, 3) for i, p in enumerate(path)]),
        reference_length=number("reference_length", d["reference_length"]),
        difficulty=d["difficulty"],
    )
    ep.validate(where, known_scenes=known_scenes)
    return ep


def _known_scenes():
    try:
        from ttsjax.world import maps
    except ImportError:  # maps registry not available: scene names are not checked
        return None
    return set(maps.list_maps())


def load_episodes(path, check_scenes: bool = True) -> list[Episode]:
    """Read an episode file (`.jsonl.gz` or `.jsonl`, one JSON object per line) and validate every record.

    With `check_scenes`, each episode's scene must be a map in `maps.list_maps()`."""
    path = Path(path)
    known = _known_scenes() if check_scenes else None
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise EpisodeFormatError(f"{path}: no such episode file") from None
    try:
        text = (gzip.decompress(raw) if raw[:2] == b"\x1f\x8b" else raw).decode("utf-8")
    except (OSError, EOFError, UnicodeDecodeError) as e:
        raise EpisodeFormatError(f"{path}: cannot be read as gzip/UTF-8 text ({e})") from None
    episodes, seen = [], {}
    for n, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{path}: line {n}"
        try:
            d = json.loads(line)
        except json.JSONDecodeError as e:
            raise EpisodeFormatError(f"{where}: not valid JSON ({e})") from None
        ep = episode_from_dict(d, where, known_scenes=known)
        if ep.episode_id in seen:
            raise EpisodeFormatError(
                f"{where}: field 'episode_id' = {ep.episode_id!r} repeats line {seen[ep.episode_id]}"
            )
        seen[ep.episode_id] = n
        episodes.append(ep)
    return episodes


def save_episodes(path, episodes) -> None:
    """Write episodes as gzip JSON lines, atomically and byte-reproducibly (no timestamp in the header)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = "".join(json.dumps(e.to_dict(), separators=(",", ":")) + "\n" for e in episodes).encode("utf-8")
    buf = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=buf, mtime=0, compresslevel=9) as f:
        f.write(body)
    files.atomic_write_bytes(path, buf.getvalue())


def split_path(name: str) -> Path:
    return EPISODES_DIR / f"{name}.jsonl.gz"


@functools.lru_cache(maxsize=None)
def _load_split_cached(name: str) -> tuple[Episode, ...]:
    return tuple(load_episodes(split_path(name)))


def load_split(name: str) -> list[Episode]:
    """The committed episodes of split `name` (cached). Unknown names raise KeyError listing valid ones."""
    if name not in SPLITS:
        raise KeyError(f"unknown split {name!r}; valid splits: {list(SPLITS)}")
    return list(_load_split_cached(name))


# --------------------------------------------------------------------------------------------------------
# Splits and generation


@dataclasses.dataclass(frozen=True)
class SplitSpec:
    """How a split is drawn: its size, map role ("seen"/"unseen"), target object split and default seed.
    A CI split (`parent` set) takes `size` episodes of its parent, half easy and half hard."""

    size: int
    maps: str = "seen"
    targets: str = "seen"
    seed: int = 0
    parent: str | None = None


SPLITS: dict[str, SplitSpec] = {
    "ts": SplitSpec(1418, "seen", "seen", seed=1418),
    "uo": SplitSpec(629, "seen", "unseen", seed=629),
    "um": SplitSpec(958, "unseen", "seen", seed=958),
    "train": SplitSpec(2000, "seen", "seen", seed=2000),
    "ci_ts": SplitSpec(8, parent="ts"),
    "ci_uo": SplitSpec(8, parent="uo"),
    "ci_um": SplitSpec(8, parent="um"),
}


@dataclasses.dataclass(frozen=True)
class GenConfig:
    """Episode sampling ranges (metres, radians)."""

    start_alt: tuple[float, float] = (2.0, 10.0)  # start altitude above ground
    end_alt: tuple[float, float] = (3.0, 7.0)  # altitude of the path's end point
    end_offset: tuple[float, float] = (5.0, 11.0)  # horizontal distance of the end point from the target
    end_range: tuple[float, float] = (5.0, 15.0)  # 3-D distance of the end point from the target centre
    path_length: tuple[float, float] = (50.0, 500.0)  # reference length (drawn uniformly on the grid length)
    min_start_distance: float = 30.0  # straight-line start-target distance (no trivial successes)
    cruise_levels: tuple[float, ...] = (6.0, 8.0, 10.0, 14.0, 20.0)
    n_distractors: tuple[int, int] = (2, 4)
    distractor_range: tuple[float, float] = (5.0, 30.0)
    border: float = 8.0  # keep objects and starts this far inside the map extent
    attempts: int = 80
    planner: planner.PlannerConfig = planner.PlannerConfig()


def split_maps(role: str) -> tuple[str, ...]:
    """Sorted names of the committed maps with `map_info(name)["role"] == role`."""
    from ttsjax.world import maps

    return tuple(sorted(n for n in maps.list_maps() if maps.map_info(n)["role"] == role))


class _MapCache:
    """Per-process cache of each map's scene, height grid and free-grid graphs per cruise level."""

    def __init__(self, load_map=None):
        if load_map is None:
            from ttsjax.world.maps import load_map
        self.load_map = load_map
        self.scenes, self.grids, self.graphs = {}, {}, {}

    def get(self, name: str, cfg: planner.PlannerConfig):
        if name not in self.scenes:
            scene = self.load_map(name)
            self.scenes[name] = scene
            self.grids[name] = planner.height_grid(scene.geoms, scene.extent, cfg.cell, cfg.clearance)
        return self.scenes[name], self.grids[name]

    def graph(self, name: str, level: float, cfg: planner.PlannerConfig):
        key = (name, level)
        if key not in self.graphs:
            free = planner.free_mask(self.grids[name], level, cfg.vertical_margin)
            self.graphs[key] = (free, planner.grid_graph(free, cfg.cell))
        return self.graphs[key]


_CACHE: _MapCache | None = None


def _episode_rng(seed: int, split: str, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(split.encode()), int(index)]))


def _footprint_radius(g: sc.Geoms, base) -> float:
    return float((np.linalg.norm(g.pos[:, :2] - np.asarray(base)[:2], axis=-1) + g.bounding_radius()).max())


def _open_ground(grid: planner.HeightGrid, xy, radius: float) -> bool:
    """Nothing within the grid's clearance of a disc of `radius` about xy (street or lawn)."""
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    pts = np.concatenate(
        [np.asarray(xy)[None, :2], np.asarray(xy)[:2] + radius * np.stack([np.cos(ang), np.sin(ang)], -1)]
    )
    return bool(np.all(grid.top_at(pts) == 0.0))


def _inside(scene: sc.Scene, xy, margin: float) -> bool:
    x0, y0, x1, y1 = scene.extent
    return x0 + margin <= xy[0] <= x1 - margin and y0 + margin <= xy[1] <= y1 - margin


def _sample_objects(rng, scene, grid, target_type, distractor_pool, cfg: GenConfig):
    x0, y0, x1, y1 = scene.extent
    b = cfg.border
    for _ in range(50):
        xy = rng.uniform([x0 + b, y0 + b], [x1 - b, y1 - b])
        yaw = float(rng.uniform(-np.pi, np.pi))
        tgt = ObjectInstance(target_type, np.array([xy[0], xy[1], 0.0]), yaw)
        r_t = _footprint_radius(tgt.geoms("target"), tgt.pos)
        if _open_ground(grid, xy, r_t):
            break
    else:
        return None
    placed = [(tgt.pos[:2], r_t)]
    distractors = []
    n = int(rng.integers(cfg.n_distractors[0], cfg.n_distractors[1] + 1))
    for _ in range(n * 15):
        if len(distractors) == n or not distractor_pool:
            break
        kind = distractor_pool[int(rng.integers(len(distractor_pool)))]
        dist, ang = rng.uniform(*cfg.distractor_range), rng.uniform(-np.pi, np.pi)
        dxy = tgt.pos[:2] + dist * np.array([np.cos(ang), np.sin(ang)])
        obj = ObjectInstance(kind, np.array([dxy[0], dxy[1], 0.0]), float(rng.uniform(-np.pi, np.pi)))
        r = _footprint_radius(obj.geoms("distractor"), obj.pos)
        if not _inside(scene, dxy, cfg.border) or not _open_ground(grid, dxy, r):
            continue
        if any(np.linalg.norm(dxy - p) < r + q + 1.0 for p, q in placed):
            continue
        placed.append((dxy, r))
        distractors.append(obj)
    if len(distractors) < cfg.n_distractors[0]:
        return None
    return tgt, tuple(distractors)


def generate_episode(
    split: str,
    index: int,
    scene_name: str,
    target_pool,
    seed: int,
    cfg: GenConfig = GenConfig(),
    cache: _MapCache | None = None,
) -> Episode:
    """Episode `index` of `split` on map `scene_name`, from its own random stream (seed, split, index).

    Raises RuntimeError if no valid episode is found within `cfg.attempts` tries."""
    global _CACHE
    if cache is None:
        _CACHE = _CACHE or _MapCache()
        cache = _CACHE
    pc = cfg.planner
    scene, grid = cache.get(scene_name, pc)
    rng = _episode_rng(seed, split, index)
    target_split = objects.get_type(target_pool[0]).split
    for _ in range(cfg.attempts):
        target_type = target_pool[int(rng.integers(len(target_pool)))]
        pool = objects.lookalikes(target_type)
        if target_split == "seen":  # keep unseen types out of seen splits entirely
            pool = tuple(t for t in pool if objects.CATALOGUE[t].split == "seen")
        placed = _sample_objects(rng, scene, grid, target_type, pool, cfg)
        if placed is None:
            continue
        target, distractors = placed
        obj_geoms = sc.Geoms.concatenate(
            [target.geoms("target")] + [d.geoms("distractor") for d in distractors]
        )
        ogrid = grid.with_geoms(obj_geoms)
        centre = objects.object_centre(target.type, target.pos)
        # end point: near the target, in free space, with a clear line of sight to the target's centre
        others = sc.Geoms.concatenate([scene.geoms] + [d.geoms("distractor") for d in distractors])
        end = None
        for _ in range(20):
            r, a = rng.uniform(*cfg.end_offset), rng.uniform(-np.pi, np.pi)
            p = np.array([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a), rng.uniform(*cfg.end_alt)])
            if not (cfg.end_range[0] <= np.linalg.norm(p - centre) <= cfg.end_range[1]):
                continue
            if not _inside(scene, p, cfg.border) or ogrid.top_at(p[:2]) > p[2] - pc.vertical_margin:
                continue
            if planner.min_clearance(others, np.stack([p, centre]), 0.25) < 0.2:
                continue
            end = p
            break
        if end is None:
            continue
        levels = [h for h in cfg.cruise_levels if h >= end[2]]
        level = levels[int(rng.integers(len(levels)))]
        free, graph = cache.graph(scene_name, level, pc)
        ofree = planner.free_mask(ogrid, level, pc.vertical_margin)
        if not np.array_equal(free, ofree):  # an object reaches the cruise level: rebuild the graph
            graph = None
        try:
            field = planner.distance_field(
                ogrid, end[:2], level, pc.vertical_margin, limit=cfg.path_length[1] + 20.0, graph=graph
            )
        except planner.NoPathError:
            continue
        start_alt = rng.uniform(cfg.start_alt[0], min(cfg.start_alt[1], level))
        want = rng.uniform(*cfg.path_length) - (level - start_alt) - (level - end[2])
        rc = np.argwhere((np.abs(field.dist - want) < 8.0) & (ogrid.top <= start_alt - pc.vertical_margin))
        if not len(rc):
            continue
        xy = ogrid.to_world(rc)
        ok = np.linalg.norm(xy - target.pos[:2], axis=-1) >= cfg.min_start_distance
        x0, y0, x1, y1 = scene.extent
        b = cfg.border
        ok &= (xy[:, 0] >= x0 + b) & (xy[:, 0] <= x1 - b) & (xy[:, 1] >= y0 + b) & (xy[:, 1] <= y1 - b)
        if not ok.any():
            continue
        choice = np.flatnonzero(ok)[int(rng.integers(int(ok.sum())))]
        start = np.array([xy[choice, 0], xy[choice, 1], start_alt])
        path = np.round(planner.path_from_field(field, start, end, level), 2) + 0.0
        length = planner.path_length(path)
        if not (cfg.path_length[0] <= length <= cfg.path_length[1] + 20.0):
            continue
        all_geoms = sc.Geoms.concatenate([scene.geoms, obj_geoms])
        if planner.min_clearance(all_geoms, path, pc.sample_step) < pc.min_clearance:
            continue
        start_yaw = round(float(rng.uniform(-np.pi, np.pi)), 4)
        target = ObjectInstance(target.type, np.round(target.pos, 2) + 0.0, round(target.yaw, 4))
        distractors = tuple(
            ObjectInstance(d.type, np.round(d.pos, 2) + 0.0, round(d.yaw, 4)) for d in distractors
        )
        length = round(length, 2)
        return Episode(
            episode_id=f"{split}-{index:05d}",
            split=split,
            scene=scene_name,
            start_pos=path[0].copy(),
            start_yaw=start_yaw,
            target=target,
            distractors=distractors,
            instruction=make_instruction(path[0], start_yaw, path[-1], target.type),
            reference_path=path,
            reference_length=length,
            difficulty=difficulty_of(length),
        )
    raise RuntimeError(
        f"no valid episode {split}-{index:05d} on map {scene_name!r} after {cfg.attempts} attempts"
    )


def split_jobs(name: str, seed: int | None = None) -> list[tuple]:
    """(split, index, scene, target_pool, seed) for every episode of a non-CI split: maps in round robin."""
    spec = SPLITS[name]
    if spec.parent is not None:
        raise ValueError(f"{name!r} is a CI split drawn from {spec.parent!r}")
    seed = spec.seed if seed is None else seed
    names = split_maps(spec.maps)
    if not names:
        raise RuntimeError(f"no {spec.maps} maps available for split {name!r}")
    pool = objects.SEEN_TYPES if spec.targets == "seen" else objects.UNSEEN_TYPES
    return [(name, i, names[i % len(names)], pool, seed) for i in range(spec.size)]


def _run_job(job) -> Episode:
    return generate_episode(*job)


def generate_split(
    name: str, seed: int | None = None, processes: int = 1, parent: list[Episode] | None = None
) -> list[Episode]:
    """All episodes of split `name` (deterministic for a seed; the default is the split's own seed).

    A CI split takes `size` episodes of its parent (the `parent` list if given, else the committed file,
    else the parent's first 64 episodes regenerated): the first size/2 easy and size/2 hard ones in id
    order."""
    spec = SPLITS[name] if name in SPLITS else None
    if spec is None:
        raise KeyError(f"unknown split {name!r}; valid splits: {list(SPLITS)}")
    if spec.parent is not None:
        if parent is None:
            if split_path(spec.parent).exists():
                parent = load_split(spec.parent)
            else:
                parent = [_run_job(j) for j in split_jobs(spec.parent, seed)[:64]]
        easy = [e for e in parent if e.difficulty == "easy"]
        hard = [e for e in parent if e.difficulty == "hard"]
        k = spec.size // 2
        pick = easy[:k] + hard[: spec.size - min(k, len(easy))]
        ids = {e.episode_id for e in pick}
        pick = (pick + [e for e in parent if e.episode_id not in ids])[: spec.size]
        pick.sort(key=lambda e: e.episode_id)
        return [dataclasses.replace(e, split=name) for e in pick]
    jobs = split_jobs(name, seed)
    if processes > 1:
        import multiprocessing as mp

        jobs_by_map = sorted(jobs, key=lambda j: (j[2], j[1]))  # each worker meets few maps
        with mp.get_context("fork").Pool(processes) as pool:
            out = pool.map(_run_job, jobs_by_map, chunksize=16)
        return sorted(out, key=lambda e: e.episode_id)
    return [_run_job(j) for j in jobs]
