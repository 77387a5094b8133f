"""Benchmark split generation: the sampling of one episode and of whole splits (the split registry
`SPLITS`, the episode records and their file format live in `ttsjax.world.episodes`).

Every episode is generated from its own random stream `(seed, split, index)`, so any one can be regenerated
alone (`generate_episode(*split_jobs(name)[i])`) and a split file is byte-identical for the same seed.
`generate_episodes(scene, n, split, seed)` runs the same generator on any map (`ttsjax episodes generate`).
"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np

from ttsjax.world import objects, planner
from ttsjax.world import scene as sc
from ttsjax.world.episodes import (
    SPLITS,
    Episode,
    ObjectInstance,
    difficulty_of,
    load_split,
    make_instruction,
    split_path,
)

# the target pools `generate_episodes` draws from: catalogue types of the seen split, the unseen split, or both
OBJECT_POOLS = {"seen": objects.SEEN_TYPES, "unseen": objects.UNSEEN_TYPES,
                "all": objects.SEEN_TYPES + objects.UNSEEN_TYPES}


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
    distractor_types: str | None = None,
) -> Episode:
    """Episode `index` of `split` on map `scene_name`, from its own random stream (seed, split, index).

    target_pool: the catalogue types the target is drawn from (`objects.SEEN_TYPES`, `objects.UNSEEN_TYPES`,
      or any other tuple of types). distractor_types: "seen" keeps look-alikes to seen types (no unseen type enters a
      seen split), "all" takes any look-alike; None: "seen" if the pool's first type is seen, else "all".
    Raises RuntimeError if no valid episode is found within `cfg.attempts` tries."""
    global _CACHE
    if cache is None:
        _CACHE = _CACHE or _MapCache()
        cache = _CACHE
    pc = cfg.planner
    scene, grid = cache.get(scene_name, pc)
    rng = _episode_rng(seed, split, index)
    if distractor_types is None:
        distractor_types = "seen" if objects.get_type(target_pool[0]).split == "seen" else "all"
    for _ in range(cfg.attempts):
        target_type = target_pool[int(rng.integers(len(target_pool)))]
        pool = objects.lookalikes(target_type)
        if distractor_types == "seen":  # keep unseen types out of seen splits entirely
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
        raise KeyError(f"unknown split {name!r}; valid splits: {list(SPLITS)}; to generate episodes for a map of "
                       "your own, use `generate_episodes(scene, n, split, seed)` or `ttsjax episodes generate`")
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


def generate_episodes(scene: sc.Scene, n: int, split: str, seed: int, objects_split: str = "seen",
                      cfg: GenConfig = GenConfig(), start: int = 0, progress=None) -> list[Episode]:
    """Episodes `start .. start + n - 1` of a split named `split` on `scene` (any map: a `Scene` you built or
    `maps.load_map_file(path)`), by the generator of the built-in splits: start, target and look-alike
    distractors, instruction, the planner's reference path, its clearance and line-of-sight checks. Ids are
    `<split>-<index:05d>`; episode i comes from its own stream (seed, split, i), so the same arguments give the
    same episodes. objects_split: "seen", "unseen" or "all" (`OBJECT_POOLS`: the target's pool; "seen" also
    keeps distractors to seen types). `progress(i)` is called after each episode. RuntimeError names an
    episode no valid draw was found for within `cfg.attempts` tries (a map too small or too crowded)."""
    if objects_split not in OBJECT_POOLS:
        raise ValueError(f"unknown object split {objects_split!r}; valid: {list(OBJECT_POOLS)}")
    cache = _MapCache(load_map=lambda name: scene)
    out = []
    for i in range(start, start + n):
        out.append(generate_episode(split, i, scene.name, OBJECT_POOLS[objects_split], seed, cfg, cache,
                                    distractor_types="seen" if objects_split == "seen" else "all"))
        if progress is not None:
            progress(i)
    return out
