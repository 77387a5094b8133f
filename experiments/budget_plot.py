"""Experiments 7 and 9 from a finished `equal_budget` sweep: SR against calls per decision and against tokens
per episode, Explore-Refine-Select (reflection helping or neutral) next to plain best-of-N, and a Markdown table.

    ttsjax sweep experiments/grids/equal_budget.toml --out results/equal_budget_sweep
    python experiments/budget_plot.py results/equal_budget_sweep
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def load(folder: Path, split: str) -> list[dict]:
    rows = []
    with open(folder / "summary.csv") as f:
        for r in csv.DictReader(f):
            if not r.get(f"{split}_SR"):
                continue
            par, ser = int(r["par"]), int(r["ser"])
            kind = "best-of-N" if ser == 1 and par > 1 else "single pass" if par == ser == 1 else \
                f"ERS, reflection {r['reflection']}"
            rows.append({"config": r["configuration"], "par": par, "ser": ser, "calls": par * ser, "kind": kind,
                         **{k: float(r[f"{split}_{k}"]) for k in ("SR", "SR_lo", "SR_hi", "OSR", "collision",
                                                                    "tokens")}})
    if not rows:
        raise SystemExit(f"{folder}/summary.csv has no finished rows for split {split!r}")
    return sorted(rows, key=lambda r: (r["calls"], r["kind"], -r["par"]))


def figure(rows, out: Path):
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    styles = {"single pass": ("k", "s"), "best-of-N": ("tab:blue", "o"), "ERS, reflection helps": ("tab:green", "^"),
              "ERS, reflection neutral": ("tab:red", "v")}
    for kind, (color, marker) in styles.items():
        mine = [r for r in rows if r["kind"] == kind]
        if not mine:
            continue
        for ax, x in zip(axes, ("calls", "tokens")):
            xs = [r[x] for r in mine]
            ax.errorbar(xs, [r["SR"] for r in mine], yerr=[[r["SR"] - r["SR_lo"] for r in mine],
                                                          [r["SR_hi"] - r["SR"] for r in mine]],
                        fmt=marker, color=color, label=kind, capsize=2, alpha=0.85)
            for r in mine:
                ax.annotate(f"({r['par']},{r['ser']})", (r[x], r["SR"]), fontsize=6, xytext=(3, 3),
                            textcoords="offset points")
    axes[0].set_xlabel("calls per decision (Par x Ser)")
    axes[1].set_xlabel("tokens per episode")
    for ax in axes:
        ax.set_ylabel("SR % (95 % CI)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def table(rows, split: str) -> str:
    lines = [f"# Equal budget and reflection regimes ({split}, corridor safety)", "",
             "| calls / decision | method | Par | Ser | SR % [95 % CI] | OSR % | collision % | tokens / episode |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['calls']} | {r['kind']} | {r['par']} | {r['ser']} | {r['SR']:.1f} "
                     f"[{r['SR_lo']:.1f}, {r['SR_hi']:.1f}] | {r['OSR']:.1f} | {r['collision']:.1f} | "
                     f"{r['tokens']:.0f} |")
    lines += ["", "`budget.png`: SR against calls per decision and against tokens per episode."]
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--split", default="ts")
    args = ap.parse_args(argv)
    rows = load(args.folder, args.split)
    figure(rows, args.folder / "budget.png")
    (args.folder / "table.md").write_text(table(rows, args.split))
    print((args.folder / "table.md").read_text())


if __name__ == "__main__":
    main()
