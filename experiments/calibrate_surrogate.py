"""Check the surrogate VLM's calibration: a single pass (Par 1, Ser 1) on `ts` must land in the baseline's
range (SR 15-30 %; the paper's TravelUAV row: SR 22.94 %, OSR 44.92 %). Writes results/calibration/ with the
resolved config, the metrics and a Markdown table, and prints the table.

    python experiments/calibrate_surrogate.py                 # full ts (1,418 episodes), default physics
    python experiments/calibrate_surrogate.py --episodes 256 --engine rigid   # the quick loop used to tune it
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from ttsjax.evaluation import loop as EV  # noqa: E402
from ttsjax.world import episodes as E  # noqa: E402

PAPER_TS = {"NE": 110.99, "SR": 22.94, "OSR": 44.92, "SPL": 19.50}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--engine", default="mjx")
    ap.add_argument("--resolution", type=int, default=16)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--out", default="results/calibration")
    args = ap.parse_args()
    eps = E.load_split("ts")[: args.episodes] if args.episodes else E.load_split("ts")
    config = EV.EvalConfig(p_max=1, s_max=1, engine=args.engine, resolution=args.resolution,
                           batch_size=min(args.batch_size, len(eps)))
    ev = EV.Evaluator(config)
    params = ev.default_params(1, 1)
    t0 = time.perf_counter()
    records, metrics, timing = EV.evaluate(eps, config, params, evaluator=ev)
    wall = time.perf_counter() - t0
    m = metrics["ts"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    resolved = {"command": "python experiments/calibrate_surrogate.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None),
        "eval": dataclasses.asdict(config),
        "surrogate": {f.name: float(getattr(params.proposer, f.name)) for f in dataclasses.fields(params.proposer)},
        "detect_prob": float(params.detect_prob), "max_speed": float(params.max_speed), "episodes": len(eps)}
    (out / "config.json").write_text(json.dumps(resolved, indent=1))
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    lines = ["| | NE | SR | OSR | SPL | collision % | tokens / episode |", "|---|---|---|---|---|---|---|",
             f"| surrogate, Par 1 Ser 1, ts ({len(eps)} episodes) | {m['NE']:.1f} | {m['SR']:.1f} "
             f"[{m['SR_ci'][0]:.1f}, {m['SR_ci'][1]:.1f}] | {m['OSR']:.1f} | {m['SPL']:.1f} | {m['collision']:.1f} | "
             f"{m['tokens']:.0f} |",
             f"| paper: TravelUAV (Par 1 Ser 1), TS | {PAPER_TS['NE']} | {PAPER_TS['SR']} | {PAPER_TS['OSR']} | "
             f"{PAPER_TS['SPL']} | | 6,705 |"]
    verdict = "inside" if 15.0 <= m["SR"] <= 30.0 else "OUTSIDE"
    lines.append(f"\nSR {m['SR']:.1f} % is {verdict} the target range 15-30 %. Wall time {wall:.0f} s.")
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
