"""Experiment 6: the score's weights x alpha grid as one batched evaluation, with SR and collision heat maps.

Weights (w_obs, w_tar, w_prog) on the simplex at `--step` resolution, times `--alphas`; every configuration
flies the same `--episodes` episodes of `--split` (common random numbers). The configurations are a batch axis
of one compiled program (`ttsjax.evaluation.grid.ScoreGrid`): a decision is observed and proposed once for all
configurations that share its history, selected under every configuration at once, and flown once per distinct
choice. As a peer measured in the same run, `--peer-configs` of the configurations are also run the plain way
(`Evaluator.run_many`, per-slot parameters, nothing shared); their records must equal the grid's.

    python experiments/score_grid.py                      # 660 configurations x 256 ts episodes, corridor
    python experiments/score_grid.py --safety paper --out results/score_grid/paper
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path


def _devices_flag(argv) -> int:
    """--devices N must take effect before JAX starts: N host devices, one thread each."""
    n = 2
    for i, a in enumerate(argv):
        if a == "--devices" and i + 1 < len(argv):
            n = int(argv[i + 1])
        elif a.startswith("--devices="):
            n = int(a.split("=", 1)[1])
    if n > 1 and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_force_host_platform_device_count={n}").strip()
    return n


_devices_flag(sys.argv)
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.tri as mtri  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from ttsjax.evaluation import grid as G  # noqa: E402
from ttsjax.evaluation import loop as EV  # noqa: E402
from ttsjax.evaluation import metrics as M  # noqa: E402
from ttsjax.world import episodes as E  # noqa: E402

METRICS = ("SR", "OSR", "NE", "SPL", "collision", "tokens")


def simplex(step: float) -> np.ndarray:
    n = int(round(1 / step))
    pts = [(i, j, n - i - j) for i in range(n + 1) for j in range(n + 1 - i)]
    return np.array(pts, np.float64) / n


def outcome_table(result: G.GridResult, weights, alpha) -> pa.Table:
    rows = {k: [] for k in ("config", "w_obs", "w_tar", "w_prog", "alpha", "episode_id", "success", "collision",
                            "termination", "decisions", "tokens")}
    for c, recs in enumerate(result.records):
        b = M.stack_records(recs)
        ok = M.per_episode(b, ("SR",))["SR"][0]
        for r, s in zip(recs, np.asarray(ok)):
            for k, v in zip(rows, (c, *weights[c], alpha[c], r.episode_id, bool(s), r.collision, r.termination,
                                   r.decisions, r.tokens)):
                rows[k].append(v)
    return pa.table(rows)


def heatmaps(summary: list[dict], alphas_shown, out: Path):
    fig, axes = plt.subplots(2, len(alphas_shown), figsize=(4.2 * len(alphas_shown), 7.4), squeeze=False)
    for col, a in enumerate(alphas_shown):
        rows = [r for r in summary if abs(r["alpha"] - a) < 1e-6]
        wo, wt = np.array([r["w_obs"] for r in rows]), np.array([r["w_tar"] for r in rows])
        # barycentric -> 2-D: w_obs at the bottom left, w_tar at the bottom right, w_prog at the top
        x = wt + 0.5 * (1 - wo - wt)
        y = (1 - wo - wt) * np.sqrt(3) / 2
        tri = mtri.Triangulation(x, y)
        for row, (key, cmap, label) in enumerate((("SR", "viridis", "SR %"), ("collision", "magma_r",
                                                                              "collision %"))):
            ax = axes[row, col]
            v = np.array([r[key] for r in rows])
            pc = ax.tripcolor(tri, v, shading="gouraud", cmap=cmap,
                              vmin=min(r[key] for r in summary), vmax=max(r[key] for r in summary))
            ax.scatter(x, y, c="white", s=2)
            best = int(np.argmax(v) if key == "SR" else np.argmin(v))
            ax.scatter([x[best]], [y[best]], marker="*", c="red", s=90)
            default = np.flatnonzero((np.abs(wo - 0.5) < 1e-6) & (np.abs(wt - 0.3) < 1e-6))
            if len(default):
                ax.scatter(x[default], y[default], marker="o", facecolors="none", edgecolors="red", s=70)
            ax.text(-0.04, -0.06, "w_obs", ha="center", fontsize=8)
            ax.text(1.04, -0.06, "w_tar", ha="center", fontsize=8)
            ax.text(0.5, np.sqrt(3) / 2 + 0.03, "w_prog", ha="center", fontsize=8)
            ax.set_aspect("equal")
            ax.axis("off")
            ax.set_title(f"{label}, alpha = {a:g} m", fontsize=10)
            fig.colorbar(pc, ax=ax, shrink=0.7)
    fig.suptitle("Weights on the simplex (star: best; circle: the paper's 0.5 / 0.3 / 0.2)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def alpha_plot(summary: list[dict], out: Path):
    alphas = sorted({r["alpha"] for r in summary})
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for key, style in (("SR", "-o"), ("collision", "--s")):
        best = [max(r[key] for r in summary if r["alpha"] == a) if key == "SR" else
                min(r[key] for r in summary if r["alpha"] == a) for a in alphas]
        default = [next((r[key] for r in summary if r["alpha"] == a and abs(r["w_obs"] - 0.5) < 1e-6
                         and abs(r["w_tar"] - 0.3) < 1e-6), np.nan) for a in alphas]
        ax.plot(alphas, best, style, label=f"{key}: best weights at this alpha")
        ax.plot(alphas, default, style, alpha=0.5, label=f"{key}: weights 0.5 / 0.3 / 0.2")
    ax.set_xscale("log")
    ax.set_xlabel("alpha (m)")
    ax.set_ylabel("%")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def markdown(summary, timing, args) -> str:
    def row(r):
        ci = r["SR_ci"]
        return (f"| {r['w_obs']:.1f} / {r['w_tar']:.1f} / {r['w_prog']:.1f} | {r['alpha']:g} | {r['SR']:.1f} "
                f"[{ci[0]:.1f}, {ci[1]:.1f}] | {r['OSR']:.1f} | {r['NE']:.1f} | {r['SPL']:.1f} | "
                f"{r['collision']:.1f} |")
    head = ("| w_obs / w_tar / w_prog | alpha | SR [95 % CI] | OSR | NE | SPL | collision |\n"
            "|---|---|---|---|---|---|---|")
    by_sr = sorted(summary, key=lambda r: -r["SR"])
    default = [r for r in summary if abs(r["w_obs"] - 0.5) < 1e-6 and abs(r["w_tar"] - 0.3) < 1e-6
               and abs(r["alpha"] - 10) < 1e-6]
    corners = [r for r in summary if max(r["w_obs"], r["w_tar"], r["w_prog"]) > 0.999 and abs(r["alpha"] - 10) < 1e-6]
    lines = [f"# Weights x alpha grid: {len(summary)} configurations x {args.episodes} {args.split} episodes, "
             f"safety = {args.safety}, Par {args.par} Ser {args.ser}", "",
             f"Wall time {timing['wall_s']:.0f} s on {timing['machine']['cpus']} CPUs for the whole grid "
             f"({timing['node_decisions']} decisions computed for {timing['naive_decisions']} configuration-"
             f"episode decisions: {timing['sharing_factor']:.1f}x shared).", ""]
    if "peer" in timing:
        p = timing["peer"]
        lines += [f"Peer in the same run: {p['configs']} configurations the plain way (`Evaluator.run_many`) took "
                  f"{p['wall_s']:.0f} s; at that rate the grid would take {p['extrapolated_grid_s']:.0f} s "
                  f"({p['extrapolated_grid_s'] / timing['wall_s']:.1f}x the shared grid). Same episodes, same "
                  f"random streams: {p['episodes_differing']} of {p['episodes_compared']} episode outcomes "
                  f"differ from the grid's (float rounding differs between the two compiled programs and a "
                  f"near-tie or a 1-ulp position can flip a later choice); SR grid - peer per configuration: "
                  f"{', '.join(f'{d:+.1f}' for d in p['sr_grid_minus_peer'])} points.", ""]
    if "holdout" in timing:
        h = timing["holdout"]
        lines += [f"## Held out: {h['episodes']} further episodes of the split ({h['wall_s']:.0f} s)", "",
                  f"The best of {len(summary)} configurations on {args.episodes} episodes is an optimistic "
                  "estimate (winner's curse). "
                  "Re-evaluated on episodes the grid did not use:", "",
                  "| configuration | w_obs / w_tar / w_prog | alpha | SR on the grid's episodes | SR held out "
                  "[95 % CI] | collision held out |", "|---|---|---|---|---|---|"]
        for r in h["rows"]:
            lines.append(f"| {r['label']} | {r['w_obs']:.1f} / {r['w_tar']:.1f} / {r['w_prog']:.1f} | "
                         f"{r['alpha']:g} | {r['grid_SR']:.1f} | {r['SR']:.1f} [{r['SR_ci'][0]:.1f}, "
                         f"{r['SR_ci'][1]:.1f}] | {r['collision']:.1f} |")
        lines.append("")
    lines += ["## Best 10 by SR", "", head, *map(row, by_sr[:10]), "", "## Worst 5 by SR", "", head,
              *map(row, by_sr[-5:]), "", "## The paper's weights and the corners (alpha 10 m)", "", head,
              *map(row, default + corners), "",
              "Heat maps: `heatmap.png` (SR and collision rate on the weight simplex at three alphas), "
              "`alpha.png` (best and default weights against alpha). Per configuration: `configs.csv`; per "
              "configuration and episode: `outcomes.parquet`.", ""]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="ts")
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--step", type=float, default=0.1, help="simplex resolution of the weights")
    ap.add_argument("--alphas", default="1,2,3,5,7,10,15,20,30,50")
    ap.add_argument("--safety", default="corridor")
    ap.add_argument("--par", type=int, default=3)
    ap.add_argument("--ser", type=int, default=2)
    ap.add_argument("--engine", default="rigid")
    ap.add_argument("--resolution", type=int, default=16)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--peer-configs", type=int, default=8, help="configurations also run unshared (0: none)")
    ap.add_argument("--devices", type=int, default=2, help="host devices the grid's batches are split over")
    ap.add_argument("--holdout", type=int, default=-1, help="held-out episodes (after the grid's) on which the best "
                    "configuration and the paper's weights are re-evaluated (-1: the rest of the split, 0: none)")
    ap.add_argument("--out", default="results/score_grid/corridor")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    alphas = [float(a) for a in args.alphas.split(",")]
    simp = simplex(args.step)
    weights = np.repeat(simp, len(alphas), axis=0).astype(np.float32)
    alpha = np.tile(np.array(alphas, np.float32), len(simp))
    eps = E.load_split(args.split)[: args.episodes]
    cfg = EV.EvalConfig(p_max=args.par, s_max=args.ser, safety=args.safety, engine=args.engine,
                        resolution=args.resolution, batch_size=args.batch_size)
    config = {"eval": dataclasses.asdict(cfg), "args": vars(args), "configurations": len(weights),
              "episodes": [e.episode_id for e in eps], "command": "python " + " ".join(sys.argv)}
    (out / "config.json").write_text(json.dumps(config, indent=1))
    ev = EV.Evaluator(cfg)
    base = ev.default_params(args.par, args.ser)
    print(f"{len(weights)} configurations x {len(eps)} episodes ({args.split}), safety {args.safety}", flush=True)
    t_last = [time.perf_counter()]

    def progress(nodes, open_nodes, finished):
        if time.perf_counter() - t_last[0] > 10:
            t_last[0] = time.perf_counter()
            print(f"  {nodes} decisions, {open_nodes} open, {finished}/{len(weights) * len(eps)} finished",
                  flush=True)

    result = G.ScoreGrid(ev, devices=args.devices).run(eps, base, weights, alpha, seed=args.seed,
                                                        progress=progress)
    print(f"grid: {result.wall_s:.1f} s, {result.node_decisions} decisions computed for "
          f"{result.naive_decisions} ({result.naive_decisions / result.node_decisions:.1f}x shared)", flush=True)
    t0 = time.perf_counter()
    summary = []
    for c, recs in enumerate(result.records):
        m = M.compute_metrics(recs, METRICS, by=(), bootstrap=200, seed=args.seed)["all"]
        summary.append({"config": c, "w_obs": float(weights[c, 0]), "w_tar": float(weights[c, 1]),
                        "w_prog": float(weights[c, 2]), "alpha": float(alpha[c]), "episodes": m["n"],
                        **{k: m[k] for k in METRICS}, "SR_ci": m["SR_ci"], "collision_ci": m["collision_ci"]})
    metrics_s = time.perf_counter() - t0
    timing = {"wall_s": result.wall_s, "metrics_s": metrics_s, "node_decisions": result.node_decisions,
              "naive_decisions": result.naive_decisions, "flights": result.flights,
              "sharing_factor": result.naive_decisions / result.node_decisions,
              "configurations": len(weights), "episodes": len(eps), "devices": args.devices,
              "decisions_per_s": result.node_decisions / result.wall_s,
              "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "jax": jax.__version__}}
    if args.peer_configs > 0:
        pick = np.linspace(0, len(weights) - 1, args.peer_configs).round().astype(int)
        plist = [base.replace(score=base.score.replace(weights=weights[c], alpha=alpha[c])) for c in pick]
        t0 = time.perf_counter()
        peer = {c: [] for c in range(len(pick))}
        for c, recs, _ in ev.run_many(eps, plist, seed=args.seed):
            peer[c] += recs
        peer_s = time.perf_counter() - t0
        outcome = lambda r: (r.termination, r.decisions, r.stop_index)  # noqa: E731
        differ, sr_delta = 0, []
        for i, c in enumerate(pick):
            mine = {r.episode_id: outcome(r) for r in result.records[c]}
            differ += sum(mine[r.episode_id] != outcome(r) for r in peer[i])
            sr = lambda recs: 100 * np.mean(M.per_episode(M.stack_records(recs), ("SR",))["SR"][0])  # noqa: E731
            sr_delta.append(float(sr(result.records[c]) - sr(peer[i])))
        timing["peer"] = {"configs": len(pick), "config_indices": pick.tolist(), "wall_s": peer_s, "devices": 1,
                          "decisions_per_s": sum(r.decisions for rs in peer.values() for r in rs) / peer_s,
                          "extrapolated_grid_s": peer_s / len(pick) * len(weights),
                          "episodes_compared": len(pick) * len(eps), "episodes_differing": differ,
                          "records_equal": differ == 0, "sr_grid_minus_peer": sr_delta}
        print(f"peer: {len(pick)} configurations unshared in {peer_s:.1f} s -> {len(weights)} would take "
              f"{timing['peer']['extrapolated_grid_s']:.0f} s; {differ} of {len(pick) * len(eps)} episode "
              f"outcomes differ; SR grid - peer: {np.round(sr_delta, 2).tolist()}", flush=True)
    holdout = E.load_split(args.split)[args.episodes:]
    holdout = holdout if args.holdout < 0 else holdout[: args.holdout]
    if holdout:  # the best of 660 on 256 episodes is optimistic (winner's curse): check it on unseen episodes
        best = max(summary, key=lambda r: r["SR"])
        paper = next((r for r in summary if abs(r["w_obs"] - 0.5) < 1e-6 and abs(r["w_tar"] - 0.3) < 1e-6
                      and abs(r["alpha"] - 10) < 1e-6), None)
        rows = [("best on the grid", best)] + ([("paper weights", paper)] if paper else [])
        plist = [base.replace(score=base.score.replace(weights=weights[r["config"]], alpha=alpha[r["config"]]))
                 for _, r in rows]
        t0 = time.perf_counter()
        recs = {i: [] for i in range(len(plist))}
        offset = args.episodes
        items = [(k, c, offset + k) for c in range(len(plist)) for k in range(len(holdout))]
        for c, rs, _ in ev.run_many(holdout, plist, items, seed=args.seed):
            recs[c] += rs
        timing["holdout"] = {"episodes": len(holdout), "wall_s": time.perf_counter() - t0, "rows": []}
        for i, (label, r) in enumerate(rows):
            m = M.compute_metrics(recs[i], METRICS, by=(), bootstrap=1000, seed=args.seed)["all"]
            timing["holdout"]["rows"].append({"label": label, "config": r["config"], "w_obs": r["w_obs"],
                                              "w_tar": r["w_tar"], "w_prog": r["w_prog"], "alpha": r["alpha"],
                                              "grid_SR": r["SR"], "SR": m["SR"], "SR_ci": m["SR_ci"],
                                              "collision": m["collision"]})
            print(f"held out ({len(holdout)} episodes): {label} {r['w_obs']:.1f}/{r['w_tar']:.1f}/{r['w_prog']:.1f} "
                  f"alpha {r['alpha']:g}: SR {m['SR']:.1f} {m['SR_ci']} (grid {r['SR']:.1f})", flush=True)
    (out / "timing.json").write_text(json.dumps(timing, indent=1))
    with open(out / "configs.csv", "w") as f:
        keys = ["config", "w_obs", "w_tar", "w_prog", "alpha", "episodes", *METRICS, "SR_lo", "SR_hi"]
        f.write(",".join(keys) + "\n")
        for r in summary:
            vals = [r[k] for k in keys[:-2]] + list(r["SR_ci"])
            f.write(",".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in vals) + "\n")
    pq.write_table(outcome_table(result, weights, alpha), out / "outcomes.parquet")
    shown = [a for a in (2.0, 10.0, 50.0) if a in alphas] or alphas[:3]
    heatmaps(summary, shown, out / "heatmap.png")
    alpha_plot(summary, out / "alpha.png")
    (out / "table.md").write_text(markdown(summary, timing, args))
    print((out / "table.md").read_text())


if __name__ == "__main__":
    main()
