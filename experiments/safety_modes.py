"""Does the published safety term change any selection at all? Open-loop re-selection of the recorded first
decisions of a Par 3, Ser 2 run (3,005 episodes) under other safety and goal modes (`ttsjax.evaluation.rescore`: no
physics, no VLM), against the choices the run made with the paper's score. Closed-loop effects of the same
switch are in results/table1/ (paper vs corridor rows). Writes results/safety_modes/.

    python experiments/safety_modes.py [--run results/table1/runs/surrogate__ers__par_3__ser_2]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from ttsjax.evaluation import rescore  # noqa: E402

VARIANTS = [
    ("paper safety, w_obs = 0 (the term removed)", dict(weights=(0.0, 0.3, 0.2), safety="paper")),
    ("paper safety, w_obs = 5 (the term ten times heavier)", dict(weights=(5.0, 0.3, 0.2), safety="paper")),
    ("paper safety, RoI = whole image", dict(roi=1.0, safety="paper")),
    ("corridor safety", dict(safety="corridor")),
    ("geometric safety (privileged)", dict(safety="geometric")),
    ("bearing goal (no privileged target)", dict(goal_mode="bearing")),
    ("corridor safety + bearing goal", dict(safety="corridor", goal_mode="bearing")),
]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default="results/table1/runs/surrogate__ers__par_3__ser_2")
    ap.add_argument("--out", default="results/safety_modes")
    args = ap.parse_args()
    rows = []
    for label, kw in VARIANTS:
        r = rescore.rescore(args.run, **kw)
        rows.append({"variant": label, **kw, "n": r["n"], "changed": r["changed"], "changed_pct": r["changed_pct"],
                     "per_split": r["per_split"]})
        print(f"{label}: {r['changed']}/{r['n']} first decisions change ({r['changed_pct']:.1f} %)", flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    md = ["| re-selected with | first decisions that change | ts | uo | um |", "|---|---|---|---|---|"]
    for r in rows:
        ps = r["per_split"]
        md.append(f"| {r['variant']} | {r['changed']} / {r['n']} ({r['changed_pct']:.1f} %) | "
                  + " | ".join(f"{ps[s]['changed_pct']:.1f} %" if s in ps else "" for s in ("ts", "uo", "um")) + " |")
    md.append(f"\nRecorded run: `{args.run}` (surrogate VLM, Par 3, Ser 2, paper score 0.5 / 0.3 / 0.2, alpha 10).")
    (out / "table.md").write_text("\n".join(md) + "\n")
    (out / "results.json").write_text(json.dumps(rows, indent=1, default=list))
    (out / "config.json").write_text(json.dumps({"command": f"python experiments/safety_modes.py --run {args.run}",
                                                 "variants": [[lbl, kw] for lbl, kw in VARIANTS]}, indent=1,
                                                default=list))
    print("\n".join(md))


if __name__ == "__main__":
    main()
