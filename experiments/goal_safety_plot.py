"""Experiment 8 in closed loop, from a finished `goal_safety` sweep: SR and collision rate per safety mode and
goal mode as grouped bars with 95 % intervals.

    ttsjax sweep experiments/grids/goal_safety.toml --out results/goal_safety
    python experiments/goal_safety_plot.py results/goal_safety
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--split", default="ts")
    args = ap.parse_args(argv)
    with open(args.folder / "summary.csv") as f:
        rows = [r for r in csv.DictReader(f) if r.get(f"{args.split}_SR")]
    if not rows:
        raise SystemExit(f"{args.folder}/summary.csv has no finished rows for split {args.split!r}")
    safeties = list(dict.fromkeys(r["safety"] for r in rows))
    goals = list(dict.fromkeys(r["goal_mode"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    width = 0.8 / len(goals)
    for gi, goal in enumerate(goals):
        mine = {r["safety"]: r for r in rows if r["goal_mode"] == goal}
        x = np.arange(len(safeties)) + (gi - (len(goals) - 1) / 2) * width
        sr = np.array([float(mine[s][f"{args.split}_SR"]) if s in mine else np.nan for s in safeties])
        lo = np.array([float(mine[s][f"{args.split}_SR_lo"]) if s in mine else np.nan for s in safeties])
        hi = np.array([float(mine[s][f"{args.split}_SR_hi"]) if s in mine else np.nan for s in safeties])
        col = np.array([float(mine[s][f"{args.split}_collision"]) if s in mine else np.nan for s in safeties])
        axes[0].bar(x, sr, width, yerr=[sr - lo, hi - sr], capsize=2, label=f"goal: {goal}")
        axes[1].bar(x, col, width, label=f"goal: {goal}")
    for ax, label in zip(axes, ("SR % (95 % CI)", "collision %")):
        ax.set_xticks(np.arange(len(safeties)), [f"safety: {s}" for s in safeties])
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Explore-Refine-Select (3, 2) on {args.split}: safety x goal mode in closed loop", fontsize=10)
    fig.tight_layout()
    out = args.folder / "goal_safety.png"
    fig.savefig(out, dpi=110)
    plt.close(fig)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
