"""Issue 13's check of the protocol: on the full `ts` split at Par 1, Ser 1 the default surrogate must have near
misses (OSR - SR >= 10 points), false stops and missed stops, and SR != 1 - collision rate. Runs (or reads) the
run folder and writes results/protocol/summary.json and summary.md: SR, OSR, collision, and each failure cause
with bootstrap 95 % intervals, per split.

    python experiments/protocol_check.py                 # runs `ttsjax run --split ts --par 1 --ser 1 ...` if needed
    python experiments/protocol_check.py --split ts,uo,um --out results/protocol/all_single_pass
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="ts")
    ap.add_argument("--protocol", default="baseline")
    ap.add_argument("--engine", default="rigid")
    ap.add_argument("--out", default=str(ROOT / "results" / "protocol" / "ts_single_pass"))
    ap.add_argument("--summary", default=str(ROOT / "results" / "protocol"))
    a = ap.parse_args(argv)
    out = Path(a.out)
    command = [sys.executable, "-m", "ttsjax.cli", "run", "--split", a.split, "--par", "1", "--ser", "1",
               "--protocol", a.protocol, "--engine", a.engine, "--batch-size", "256", "--quiet", "--out", str(out)]
    if not (out / "metrics.json").exists():
        subprocess.run(command + (["--resume"] if out.exists() else []), check=True)
    metrics = json.loads((out / "metrics.json").read_text())
    config = json.loads((out / "config.json").read_text())
    rows, md = {}, ["| split | n | SR | OSR | OSR - SR | collision | " + " | ".join(
        c[len("cause_"):] for c in CAUSE_KEYS) + " |", "|" + "---|" * (6 + len(CAUSE_KEYS))]
    for split in a.split.split(","):
        m = metrics[split]
        ci = lambda k, m=m: [round(x, 1) for x in m[f"{k}_ci"]]  # noqa: E731
        rows[split] = {"n": m["n"], "SR": m["SR"], "SR_ci": ci("SR"), "OSR": m["OSR"], "OSR_ci": ci("OSR"),
                       "near_miss_points": m["OSR"] - m["SR"], "collision": m["collision"],
                       "one_minus_collision": 100.0 - m["collision"],
                       **{k: m[k] for k in CAUSE_KEYS}, **{f"{k}_ci": ci(k) for k in CAUSE_KEYS}}
        md.append(f"| {split} | {m['n']} | {m['SR']:.1f} {ci('SR')} | {m['OSR']:.1f} {ci('OSR')} | "
                  f"{m['OSR'] - m['SR']:.1f} | {m['collision']:.1f} | "
                  + " | ".join(f"{m[k]:.1f}" for k in CAUSE_KEYS) + " |")
    checks = {s: {"near_misses_ge_10_points": r["near_miss_points"] >= 10, "false_stops": r["cause_false_stop"] > 0,
                  "missed_stops": r["cause_missed_stop"] > 0,
                  "sr_is_not_one_minus_collision": abs(r["SR"] - r["one_minus_collision"]) > 1e-9}
              for s, r in rows.items()}
    summary = Path(a.summary)
    summary.mkdir(parents=True, exist_ok=True)
    name = out.name
    (summary / f"{name}.json").write_text(json.dumps({"command": " ".join(["ttsjax"] + command[3:]),
                                                      "protocol": config.get("protocol"), "eval": config["eval"],
                                                      "splits": rows, "checks": checks}, indent=1))
    md += ["", f"Protocol **{config.get('protocol')}**, surrogate Par 1 Ser 1, physics `{a.engine}`; "
           "% of episodes, bootstrap 95 % intervals; causes: docs/protocol.md (Failure causes)."]
    (summary / f"{name}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    print(json.dumps(checks, indent=1))
    return 0


CAUSE_KEYS = ("cause_success", "cause_false_stop", "cause_missed_stop", "cause_collision", "cause_stuck",
              "cause_no_progress", "cause_max_steps")

if __name__ == "__main__":
    sys.exit(main())
