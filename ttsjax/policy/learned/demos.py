"""Demonstrations for the learned navigators, from the `train` split only (seen maps, disjoint from
ts / uo / um; `build_demos` refuses any other split).

Per episode (deterministic from (seed, episode index)):
  * the start pose (start position, start yaw: exactly what the evaluator's first decision sees);
  * `n_on` poses on the reference path at arc lengths uniform in [0, L];
  * `n_off` poses off the path: a path point moved by a lateral offset (horizontal, perpendicular to the path,
    |.| ~ U(1, `max_lateral`) m, either side), a vertical offset ~ N(0, `vertical_sigma`) m and an along-path
    offset ~ N(0, 2) m, so the policy learns to recover. A perturbed pose within `clearance` m of an obstacle
    (or below `min_altitude`) falls back to its on-path point.
  Yaw = heading of the path at that arc length (a vertical segment takes the next horizontal heading), plus
  noise: with probability `p_uniform_yaw` uniform on the circle, else N(0, `yaw_sigma`).
Decision history of each pose (what the baseline's hint reads besides the pose: `assistant.gt_hint_index`):
  * the start pose: `n_decisions` 0, `prev_position` = the start (the evaluator's first decision: the
    baseline's L1 hint is then always "take off", fewer than 6 logged frames);
  * an on/off-path pose at arc length s: `n_decisions` 1 (any count >= 1 reads the same) and `prev_position`
    = where the UAV was one decision earlier, d ~ U(`prev_step_min`, `prev_step_max`) m back (5-10 m: a
    decision's step; the CMA greedy step is ~8 m), per `prev_mode`:
      "heading" (default): d metres behind the pose along its yaw, plus horizontal N(0, `prev_noise`) m per
        axis; height: the pose's minus the path's climb over those d metres. This is what the evaluator
        produces: a flight holds the yaw that faces its waypoint (`quadrotor.desired_yaw`), so after a decision
        the UAV faces its last move, and the baseline's turn rule (angle between the last move and the target
        direction) reads left / right relative to the heading the network sees;
      "path": the reference point d metres of arc length back, plus u times the pose's own offset from its
        path point (u ~ U(0, 1)), plus the same noise: the last move follows the path while the pose's yaw
        noise is independent of it (a first retrain used this; see docs/learned.md).
    Only the horizontal part of the last move enters the hint. A pose that falls back to its path point
    (clearance) takes the previous position built for that point.
  These draws use their own random stream ([seed, index, 1]), so the poses are those of the legacy demos.
Observation at each pose: the five depth views (JAX caster, `resolution`^2, batched over poses and chunked over
episodes), the hint of assistant level `hint_level` (default "L1", the baseline's own rule), computed exactly
as the evaluator computes it (`ttsjax.evaluation.env`: `assistant.stage_hint(level, position, yaw,
n_decisions, reference, valid, depth, prev_position=...)` on `assistant.level_reference(level, path)`, padded
with its last point, and the pose's own depth views), the world bearing of the instruction (as the evaluator
computes it) and the instruction token ids (`ttsjax.world.text.encode`). `hint_lookahead` also stores the
legacy look-ahead hint ("L1_lookahead") at the same pose, for the label check only (not a network input).
Label: the expert waypoint = the reference-path point `lookahead` (8) m of arc length beyond the path point
nearest to the pose (clipped at the path's end), relative to the pose, in the BODY frame:
x forward, y LEFT, z up (`ttsjax.sim.frames.world_to_body`).

`load_or_build(cfg)` caches the arrays as a .npz under `cache_dir()` ($TTSJAX_CACHE or ~/.cache/ttsjax),
keyed by the config's hash; nothing is committed.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ttsjax.sim import assistant, collision
from ttsjax.sim import depth as depth_lib
from ttsjax.sim.frames import world_to_body
from ttsjax.world import episodes as episodes_lib
from ttsjax.world import files, maps, text
from ttsjax.world.scene import Geoms

TRAIN_SPLIT = "train"
EVAL_SPLITS = ("ts", "uo", "um", "ci_ts", "ci_uo", "ci_um")


def instruction_bearing_world(ep) -> np.ndarray:
    """(3,) world unit direction of the instruction's bearing, exactly as `evaluate.episode_arrays` builds it."""
    world_yaw = ep.start_yaw - math.radians(round(episodes_lib.episode_bearing(ep)))
    return np.array([math.cos(world_yaw), math.sin(world_yaw), 0.0], np.float32)


# ------------------------------------------------------------------------------------------ path geometry

def arc_lengths(path: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=-1))])


def point_at(path: np.ndarray, s) -> np.ndarray:
    """Point(s) at arc length s (clipped to [0, L])."""
    arc = arc_lengths(path)
    s = np.clip(np.asarray(s, float), 0.0, arc[-1])
    i = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, max(len(path) - 2, 0))
    if len(path) == 1:
        return np.broadcast_to(path[0], np.shape(s) + (3,)).copy()
    seg = np.maximum(arc[i + 1] - arc[i], 1e-9)
    f = np.clip((s - arc[i]) / seg, 0.0, 1.0)
    return path[i] + f[..., None] * (path[i + 1] - path[i])


def nearest_arc(path: np.ndarray, point: np.ndarray) -> float:
    """Arc length of the path point nearest to `point` (projection onto the polyline)."""
    if len(path) == 1:
        return 0.0
    arc = arc_lengths(path)
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(np.sum((point - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-9), 0.0, 1.0)
    d = np.linalg.norm(a + t[:, None] * ab - point, axis=-1)
    k = int(np.argmin(d))
    return float(arc[k] + t[k] * (arc[k + 1] - arc[k]))


def expert_waypoint(path: np.ndarray, point: np.ndarray, lookahead: float = 8.0) -> np.ndarray:
    """World point `lookahead` m of arc length beyond the path point nearest to `point`, clipped at the end."""
    return point_at(path, nearest_arc(path, point) + lookahead)


def path_heading(path: np.ndarray, s: float, fallback: float) -> float:
    """Horizontal heading (rad) of the path at arc length s; vertical segments take the next horizontal one
    (then the previous one, then `fallback`)."""
    arc = arc_lengths(path)
    if len(path) < 2:
        return fallback
    i = int(np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(path) - 2))
    order = list(range(i, len(path) - 1)) + list(range(i - 1, -1, -1))
    for j in order:
        d = path[j + 1] - path[j]
        if math.hypot(d[0], d[1]) > 0.5:
            return math.atan2(d[1], d[0])
    return fallback


# ------------------------------------------------------------------------------------------ the dataset

@dataclasses.dataclass(frozen=True)
class DemoConfig:
    seed: int = 0
    n_episodes: int | None = None       # None: all 2,000 train episodes
    val_fraction: float = 0.1           # held-out episodes (by episode, not by pose)
    n_on: int = 8
    n_off: int = 8
    lookahead: float = 8.0
    max_lateral: float = 6.0
    vertical_sigma: float = 2.0
    yaw_sigma: float = 0.3
    p_uniform_yaw: float = 0.2
    clearance: float = 1.0
    min_altitude: float = 2.0
    resolution: int = 16
    chunk_episodes: int = 50
    hint_level: str = "L1"              # assistant level of the hint input (`ttsjax.sim.assistant.LEVELS`)
    prev_step_min: float = 5.0          # m: the previous decision's position lies U(min, max) back along the path
    prev_step_max: float = 10.0
    prev_noise: float = 1.0             # m: horizontal N(0, .) per axis on the previous position
    prev_mode: str = "heading"          # "heading": the last move along the pose's yaw; "path": along the path

    def key(self) -> str:
        blob = json.dumps(dataclasses.asdict(self), sort_keys=True) + "|" + "|".join(text.vocabulary())
        return hashlib.sha256(blob.encode()).hexdigest()[:12]


FIELDS = ("depth", "position", "yaw", "hint", "bearing", "instruction", "label", "episode", "kind", "is_val",
          "prev_position", "n_decisions", "hint_lookahead")


def _episode_poses(ep, index: int, cfg: DemoConfig):
    """Host part for one episode: candidate poses (on-path fallback beside each), yaws, kinds and the arc
    length of each pose's path point (0 for the start)."""
    rng = np.random.default_rng([cfg.seed, index])
    path = np.asarray(ep.reference_path, float)
    length = arc_lengths(path)[-1]
    n = 1 + cfg.n_on + cfg.n_off
    pos = np.zeros((n, 3))
    base = np.zeros((n, 3))
    yaw = np.zeros(n)
    kind = np.zeros(n, np.int8)              # 0 start, 1 on path, 2 off path
    pos[0] = base[0] = ep.start_pos
    yaw[0] = ep.start_yaw
    s_all = rng.uniform(0.0, length, cfg.n_on + cfg.n_off)
    arc = np.concatenate([[0.0], s_all])
    for j, s in enumerate(s_all):
        k = 1 + j
        p = point_at(path, s)
        h = path_heading(path, s, ep.start_yaw)
        base[k] = p
        if j >= cfg.n_on:
            kind[k] = 2
            side = rng.choice([-1.0, 1.0]) * rng.uniform(1.0, cfg.max_lateral)
            lat = np.array([-math.sin(h), math.cos(h), 0.0])
            fwd = np.array([math.cos(h), math.sin(h), 0.0])
            p = p + side * lat + rng.normal(0.0, 2.0) * fwd + np.array([0, 0, rng.normal(0.0, cfg.vertical_sigma)])
        else:
            kind[k] = 1
        pos[k] = p
        noise = rng.uniform(-math.pi, math.pi) if rng.uniform() < cfg.p_uniform_yaw else rng.normal(0, cfg.yaw_sigma)
        yaw[k] = math.atan2(math.sin(h + noise), math.cos(h + noise))
    return pos, base, yaw, kind, arc


def previous_positions(ep, index: int, cfg: DemoConfig, pos, base, yaw, kind, arc):
    """(prev, prev_base, n_decisions) for the poses of `_episode_poses`: the position one decision earlier for
    the pose and for its on-path fallback, and the decision count (see the module docstring, `prev_mode`)."""
    if cfg.prev_mode not in ("heading", "path"):
        raise ValueError(f"prev_mode must be 'heading' or 'path', got {cfg.prev_mode!r}")
    rng = np.random.default_rng([cfg.seed, index, 1])
    path = np.asarray(ep.reference_path, float)
    prev, prev_base = pos.copy(), base.copy()
    n_dec = (kind != 0).astype(np.int32)
    for k in range(len(pos)):
        if kind[k] == 0:
            continue
        d = rng.uniform(cfg.prev_step_min, cfg.prev_step_max)
        u = rng.uniform()
        noise = np.array([*rng.normal(0.0, cfg.prev_noise, 2), 0.0])
        back = point_at(path, max(0.0, arc[k] - d))
        if cfg.prev_mode == "heading":
            step = np.array([d * math.cos(yaw[k]), d * math.sin(yaw[k]), base[k][2] - back[2]])
            prev[k], prev_base[k] = pos[k] - step + noise, base[k] - step + noise
        else:
            prev_base[k] = back + noise
            prev[k] = back + noise + u * (pos[k] - base[k])
    return prev, prev_base, n_dec


@functools.lru_cache(maxsize=4)
def _make_chunk_fn(resolution: int, clearance: float, hint_level: str):
    depth_fn = depth_lib.make_depth_fn("jax", resolution)
    history = assistant.initial_help_history()

    def one(geoms, pos, base, yaw, prev, prev_base, n_dec, path, valid, path_la, valid_la):
        clear = jax.vmap(lambda p: collision.min_clearance(geoms, p, 0.0))(pos)
        ok = clear >= clearance
        pos = jnp.where(ok[:, None], pos, base)
        prev = jnp.where(ok[:, None], prev, prev_base)
        dep = jax.vmap(lambda p, y: depth_fn(geoms, p, y))(pos, yaw)
        # as `Environment._observation_one` computes it (the L2 level: an empty help deque, no detection)
        hint = jax.vmap(lambda p, y, q, n, d: assistant.stage_hint(
            hint_level, p, y, n, path, valid, d, prev_position=q, help_history=history))(pos, yaw, prev, n_dec, dep)
        hint_la = jax.vmap(lambda p, y, n: assistant.stage_hint("L1_lookahead", p, y, n, path_la, valid_la, None))(
            pos, yaw, n_dec)
        return pos, prev, dep, hint, hint_la

    return jax.jit(lambda *a: jax.lax.map(lambda x: one(*x), a))


def _padded(paths, p_max: int) -> tuple[np.ndarray, np.ndarray]:
    """(E, p_max, 3) float32 paths padded with their last point (as `env.episode_arrays` pads), (E, p_max) valid."""
    out = np.stack([np.concatenate([p, np.repeat(p[-1:], p_max - len(p), 0)]) for p in paths]).astype(np.float32)
    return out, np.stack([np.arange(p_max) < len(p) for p in paths])


def build_demos(cfg: DemoConfig = DemoConfig(), split: str = TRAIN_SPLIT, log=print) -> dict:
    """The demonstration arrays (see the module docstring). Only the train split is allowed."""
    if split != TRAIN_SPLIT:
        raise ValueError(f"demonstrations come from the {TRAIN_SPLIT!r} split only, not {split!r}")
    eps = episodes_lib.load_split(split)
    if cfg.n_episodes is not None:
        eps = eps[: cfg.n_episodes]
    n_ep = len(eps)
    perm = np.random.default_rng(cfg.seed).permutation(n_ep)
    n_val = max(1, int(round(cfg.val_fraction * n_ep))) if n_ep > 1 else 0
    is_val_ep = np.zeros(n_ep, bool)
    is_val_ep[perm[:n_val]] = True

    if cfg.hint_level not in assistant.LEVELS:
        raise ValueError(f"unknown hint level {cfg.hint_level!r}; valid: {assistant.LEVELS}")
    g_max = max(len(maps.load_map(e.scene).geoms) + len(e.object_geoms()) for e in eps)
    pad = -(-g_max // 64) * 64
    refs = [assistant.level_reference(cfg.hint_level, e.reference_path) for e in eps]   # what the hint reads
    refs_la = [assistant.level_reference("L1_lookahead", e.reference_path) for e in eps]
    p_max = max(len(r) for r in refs)
    p_max_la = max(len(r) for r in refs_la)
    fn = _make_chunk_fn(cfg.resolution, cfg.clearance, cfg.hint_level)
    out = {k: [] for k in FIELDS}
    t0 = time.perf_counter()
    for c0 in range(0, n_ep, cfg.chunk_episodes):
        chunk = list(range(c0, min(n_ep, c0 + cfg.chunk_episodes)))
        # pad the chunk to a static size so one compile serves all chunks
        idx = chunk + [chunk[-1]] * (cfg.chunk_episodes - len(chunk))
        geoms, P, B, Y, Q, QB, N = [], [], [], [], [], [], []
        for i in idx:
            ep = eps[i]
            g = Geoms.concatenate([ep.object_geoms(), maps.load_map(ep.scene).geoms])
            geoms.append(collision.to_device_geoms(g, pad))
            pos, base, yaw, kind, arc = _episode_poses(ep, i, cfg)
            prev, prev_base, n_dec = previous_positions(ep, i, cfg, pos, base, yaw, kind, arc)
            P.append(pos), B.append(base), Y.append(yaw), Q.append(prev), QB.append(prev_base), N.append(n_dec)
        paths, valid = _padded([refs[i] for i in idx], p_max)
        paths_la, valid_la = _padded([refs_la[i] for i in idx], p_max_la)
        G = jax.tree.map(lambda *a: jnp.stack(a), *geoms)
        f32 = lambda a: jnp.asarray(np.stack(a), jnp.float32)  # noqa: E731
        pos, prev, dep, hint, hint_la = jax.device_get(fn(
            G, f32(P), f32(B), f32(Y), f32(Q), f32(QB), jnp.asarray(np.stack(N)), jnp.asarray(paths),
            jnp.asarray(valid), jnp.asarray(paths_la), jnp.asarray(valid_la)))
        for r, i in enumerate(chunk):
            ep = eps[i]
            path = np.asarray(ep.reference_path, float)
            _, _, yaw, kind, _ = _episode_poses(ep, i, cfg)
            labels = []
            for p, y in zip(pos[r], yaw):
                wp = expert_waypoint(path, np.asarray(p, float), cfg.lookahead)
                labels.append(world_to_body(wp - p, y, xp=np))
            n = len(yaw)
            out["depth"].append(dep[r].astype(np.float16))
            out["position"].append(pos[r].astype(np.float32))
            out["yaw"].append(yaw.astype(np.float32))
            out["hint"].append(hint[r].astype(np.int8))
            out["hint_lookahead"].append(hint_la[r].astype(np.int8))
            out["prev_position"].append(prev[r].astype(np.float32))
            out["n_decisions"].append((kind != 0).astype(np.int32))
            out["bearing"].append(np.repeat(instruction_bearing_world(ep)[None], n, 0))
            out["instruction"].append(np.repeat(text.encode(ep.instruction)[None].astype(np.int16), n, 0))
            out["label"].append(np.asarray(labels, np.float32))
            out["episode"].append(np.full(n, i, np.int32))
            out["kind"].append(kind)
            out["is_val"].append(np.full(n, is_val_ep[i]))
        if log:
            log(f"demos: {chunk[-1] + 1}/{n_ep} episodes, {time.perf_counter() - t0:.1f} s")
    data = {k: np.concatenate(v) for k, v in out.items()}
    data["build_seconds"] = np.float64(time.perf_counter() - t0)
    return data


def cache_dir() -> Path:
    return Path(os.environ.get("TTSJAX_CACHE", Path.home() / ".cache" / "ttsjax"))


def load_or_build(cfg: DemoConfig = DemoConfig(), log=print) -> dict:
    """Cached `build_demos(cfg)` (a .npz under `cache_dir()/demos`, keyed by the config hash)."""
    path = cache_dir() / "demos" / f"demos_{cfg.key()}.npz"
    if path.exists():
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
        if log:
            log(f"demos: loaded {len(data['label'])} samples from {path}")
        return data
    data = build_demos(cfg, log=log)
    path.parent.mkdir(parents=True, exist_ok=True)
    def write(tmp):
        with open(tmp, "wb") as fh:  # a file object: np.savez would append ".npz" to a path without it
            np.savez(fh, **data)

    files.atomic_write(path, write)
    if log:
        log(f"demos: built {len(data['label'])} samples in {float(data['build_seconds']):.1f} s -> {path}")
    return data
