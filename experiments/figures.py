"""Figures 4-5 of the experiments issue: (a) one decision's 100 parallel candidates in 3-D with the selected one
marked, under the paper's safety term and under `corridor`; (b) flown paths against reference paths on the
top-down map for a success, an oracle success (a waypoint within 20 m, no successful stop) and a failure,
read from a recorded run. Writes results/figures/candidates.png, trajectories.png and config.json.

    python experiments/figures.py [--run results/table1/runs/surrogate__single_pass__par_1__ser_1]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from ttsjax.evaluation import loop as EV  # noqa: E402
from ttsjax.sim.export import episode_geoms  # noqa: E402
from ttsjax.viz.topdown import draw_map  # noqa: E402
from ttsjax.world import episodes as E  # noqa: E402


def candidate_figure(episode, out: Path, n: int = 100, seed: int = 0) -> dict:
    fig = plt.figure(figsize=(13, 5.5))
    summary = {}
    for k, safety in enumerate(("paper", "corridor")):
        ev = EV.Evaluator(EV.EvalConfig(p_max=n, s_max=1, safety=safety, engine="rigid", resolution=32,
                                        batch_size=1))
        pads = ev.env.pads([episode])
        item = ev.env.load(episode, 0, pads)
        batch = jax.tree.map(lambda a: a[None], item)
        state = jax.tree.map(lambda a: a[None], ev.env.init(item, seed, 0))
        obs = ev.observe(batch, state)
        params = ev.default_params(n, 1)
        dec = jax.jit(jax.vmap(ev.env.decide, in_axes=(0, 0, 0, None)))(
            jax.random.split(jax.random.PRNGKey(seed), 1), batch, obs, params)
        cands = np.asarray(dec.candidates[0, 0])
        chosen = int(dec.chosen[0])
        total = np.asarray(dec.scores.total[0])
        pos = np.asarray(obs.position[0])
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        sc = ax.scatter(cands[:, 0], cands[:, 1], cands[:, 2], c=total, cmap="viridis", s=14)
        ax.scatter(*pos, c="black", marker="^", s=80, label="UAV")
        ax.scatter(*cands[chosen], facecolors="none", edgecolors="red", s=220, linewidths=2, label="selected")
        t = episode.target_position
        d = t - pos
        far = pos + 20 * d / np.linalg.norm(d)
        ax.plot([pos[0], far[0]], [pos[1], far[1]], [pos[2], far[2]], "r--", lw=1, label="toward target")
        ax.set_title(f"{n} candidates, safety = {safety}", fontsize=10)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.legend(loc="upper left", fontsize=8)
        fig.colorbar(sc, ax=ax, shrink=0.6, label="score (total)")
        summary[safety] = {"chosen": chosen, "chosen_length_m": float(np.linalg.norm(cands[chosen] - pos)),
                           "median_length_m": float(np.median(np.linalg.norm(cands - pos, axis=-1)))}
    fig.suptitle(f"{episode.episode_id}: one decision at the start pose (surrogate VLM, Par {n})", fontsize=11)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return summary


def pick_cases(table) -> dict:
    rows = table.to_pylist()
    cases = {}
    for r in rows:
        if "success" not in cases and r["success"]:
            cases["success"] = r
        if "oracle success" not in cases and r["oracle_success"] and not r["success"]:
            cases["oracle success"] = r
        if "failure" not in cases and not r["oracle_success"]:
            cases["failure"] = r
    return cases


def trajectory_figure(run_dir: Path, out: Path) -> dict:
    table = pq.read_table(run_dir / "episodes.parquet")
    cases = pick_cases(table)
    by_id = {}
    for split in {r["split"] for r in cases.values()}:
        by_id.update({e.episode_id: e for e in E.load_split(split)})
    fig, axes = plt.subplots(1, len(cases), figsize=(6 * len(cases), 6))
    for ax, (name, row) in zip(np.atleast_1d(axes), cases.items()):
        ep = by_id[row["episode_id"]]
        geoms = episode_geoms(ep)
        pts = np.concatenate([np.asarray(row["path"]), ep.reference_path, ep.target_position[None]])
        lo, hi = pts[:, :2].min(0) - 25, pts[:, :2].max(0) + 25
        side = (hi - lo).max()
        mid = (lo + hi) / 2
        extent = (mid[0] - side / 2, mid[1] - side / 2, mid[0] + side / 2, mid[1] + side / 2)
        draw_map(ax, geoms, ep, extent, f"{name}: {ep.episode_id} ({row['termination']})", False)
        path = np.asarray(row["path"])
        ax.plot(path[:, 0], path[:, 1], "-o", color="#d62728", ms=2.5, lw=1.4, zorder=8, label="flown")
        wps = np.asarray(row["waypoints"]).reshape(-1, 3)
        if len(wps):
            ax.plot(wps[:, 0], wps[:, 1], "x", color="#9467bd", ms=4, zorder=8, label="commanded waypoints")
        circle = plt.Circle(ep.target_position[:2], 20.0, fill=False, ls=":", color="darkred", zorder=8)
        ax.add_patch(circle)
        ax.legend(loc="lower left", fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return {name: {"episode_id": r["episode_id"], "termination": r["termination"]} for name, r in cases.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default="results/table1/runs/surrogate__single_pass__par_1__ser_1")
    ap.add_argument("--episode", default="ts/5", help="split/index of the candidate-scatter episode")
    ap.add_argument("--out", default="results/figures")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    split, index = args.episode.split("/")
    episode = E.load_split(split)[int(index)]
    cand = candidate_figure(episode, out / "candidates.png")
    traj = trajectory_figure(Path(args.run), out / "trajectories.png")
    (out / "config.json").write_text(json.dumps({"command": "python experiments/figures.py " + " ".join(
        f"--{k} {v}" for k, v in vars(args).items()), "candidates": cand, "trajectories": traj}, indent=1))
    print(json.dumps({"candidates": cand, "trajectories": traj}, indent=1))


if __name__ == "__main__":
    main()
