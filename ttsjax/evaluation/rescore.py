"""Open-loop re-scoring of a recorded run: re-select each episode's FIRST decision under other weights, alpha,
RoI, safety or goal mode, from the candidates stored in `decisions.parquet`, and report how often the choice
changes. No physics and no VLM: the first decision is taken at the episode's start pose, so its depth views are
re-rendered there by the JAX ray caster (exactly what the run observed, for the run's resolution).
This is the cheap part of an ablation; what the changed choices do downstream needs a closed-loop run.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq

from ttsjax.evaluation.env import bearing_direction, bucket_size
from ttsjax.policy import scoring
from ttsjax.sim import collision
from ttsjax.sim import depth as depth_lib
from ttsjax.world import maps
from ttsjax.world.episodes import SPLITS, load_split
from ttsjax.world.scene import Geoms


def episodes_by_id(ids, splits, config: dict | None = None) -> dict:
    """The run's episodes: from the episode files of your own its config.json records (checked against their
    recorded content hashes), else from the split files it names; ids not found there from the split their id
    names."""
    from ttsjax.world import sources

    paths = (config or {}).get("world_paths") or {}
    if sources.rerun_flags(paths):
        out = {}
        for f in paths["episode_files"]:
            out.update({e.episode_id: e for e in sources.read_episodes(f, paths.get("maps_option"))})
        used = [out[i] for i in ids if i in out]
        changed = sources.changes(config, {**config, **sources_section(used, paths)})
        if changed:
            raise ValueError(f"cannot rescore {config.get('out_dir')}: {'; '.join(changed)}")
        return out
    out = {}
    for s in splits:
        out.update({e.episode_id: e for e in load_split(s)} if s in SPLITS else {})
    for s in sorted({i.split("-")[0] for i in ids if i not in out}):
        if s in SPLITS:
            out.update({e.episode_id: e for e in load_split(s) if e.episode_id not in out})
    return out


def sources_section(eps, paths: dict) -> dict:
    from ttsjax.world import sources

    world, new_paths = sources.record(eps, paths.get("maps_option"))
    return {"world": world, "world_paths": new_paths}


def first_decisions(run_dir) -> dict:
    """The stored first decision of every episode: ids, candidates (E, N, 3) of the final round, chosen (E,)."""
    run_dir = Path(run_dir)
    path = run_dir / "decisions.parquet"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no decisions.parquet (is {run_dir} a finished ttsjax run?)")
    table = pq.read_table(path, columns=["episode_id", "step", "candidates", "chosen"])
    rows = [r for r in table.to_pylist() if r["step"] == 0]
    if not rows:
        raise ValueError(f"{path}: no first decisions recorded")
    cands = np.array([np.asarray(r["candidates"], float)[-1] for r in rows])
    return {"episode_id": [r["episode_id"] for r in rows], "candidates": cands,
            "chosen": np.array([r["chosen"] for r in rows], np.int32)}


def rescore(run_dir, *, weights=scoring.DEFAULT_WEIGHTS, alpha=10.0, roi=0.5, safety="paper",
            goal_mode="oracle", batch: int = 256) -> dict:
    """Re-select the first decisions of a run; returns counts of changed choices, overall and per split."""
    run_dir = Path(run_dir)
    config = json.loads((run_dir / "config.json").read_text())
    eval_cfg = config.get("eval", {})
    par = int(config.get("par", eval_cfg.get("p_max", 1)))
    resolution = int(eval_cfg.get("resolution", 16))
    first = first_decisions(run_dir)
    eps = episodes_by_id(first["episode_id"], config.get("splits", []), config)
    missing = [i for i in first["episode_id"] if i not in eps]
    if missing:
        raise KeyError(f"episodes not found in the split files: {missing[:5]}")
    episodes = [eps[i] for i in first["episode_id"]]
    n = first["candidates"].shape[1]
    valid = np.arange(n) < par
    pad = max(len(maps.episode_map(e).geoms) + len(e.object_geoms()) for e in episodes)
    pad = bucket_size(pad, 256)
    depth_fn = jax.jit(jax.vmap(depth_lib.make_depth_fn("jax", resolution)))
    frames = jax.jit(jax.vmap(depth_lib.camera_frames))
    select = jax.jit(scoring.select, static_argnames=("safety", "goal_mode"))
    chosen_new = []
    for s in range(0, len(episodes), batch):
        chunk = episodes[s:s + batch]
        geoms = jax.tree.map(lambda *a: jnp.stack(a), *[collision.to_device_geoms(
            Geoms.concatenate([e.object_geoms(), maps.episode_map(e).geoms]), pad) for e in chunk])
        pos = jnp.asarray(np.array([e.start_pos for e in chunk]), jnp.float32)
        yaw = jnp.asarray(np.array([e.start_yaw for e in chunk]), jnp.float32)
        views = depth_fn(geoms, pos, yaw)
        cam_pos, cam_mat = frames(pos, yaw)
        if goal_mode == "bearing":
            goal = np.array([bearing_direction(e) for e in chunk])
        else:
            goal = np.array([e.target_position for e in chunk])
        sel = select(jnp.asarray(first["candidates"][s:s + batch], jnp.float32), pos, jnp.asarray(goal, jnp.float32),
                     views, valid=jnp.asarray(valid), weights=jnp.asarray(weights, jnp.float32),
                     alpha=jnp.float32(alpha), roi=jnp.float32(roi), safety=safety, goal_mode=goal_mode,
                     cam_pos=cam_pos, cam_mat=cam_mat, fovy=90.0, geoms=geoms if safety == "geometric" else None)
        chosen_new.append(np.asarray(sel.index))
    chosen_new = np.concatenate(chosen_new)
    changed = chosen_new != first["chosen"]
    splits = np.array([e.split for e in episodes])
    per_split = {str(sp): {"n": int((splits == sp).sum()), "changed": int(changed[splits == sp].sum()),
                           "changed_pct": float(100 * changed[splits == sp].mean())} for sp in np.unique(splits)}
    return {"run": str(run_dir), "n": int(len(changed)), "changed": int(changed.sum()),
            "changed_pct": float(100 * changed.mean()), "par": par,
            "rescored_with": {"weights": list(map(float, weights)), "alpha": float(alpha), "roi": float(roi),
                              "safety": safety, "goal_mode": goal_mode},
            "recorded_with": {k: config.get(k) for k in ("weights", "alpha", "roi")} | {
                "safety": eval_cfg.get("safety"), "goal_mode": eval_cfg.get("goal_mode")},
            "per_split": per_split}
