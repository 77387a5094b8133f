"""Start-up of a run, as `ttsjax run` starts one: in a fresh process each time, the seconds to import the
package (JAX included), to load the episodes, to build the evaluator, and to the first decision's result,
then the rest of the run; the default run (the ci subsets, 24 episodes, Par 3 Ser 2, MJX, 16²) unless told
otherwise. The first process may compile (a cold cache); the others show the warm-cache start-up. Writes
results/bench/startup.json.

    python benchmarks/bench_startup.py [--runs 3] [--split ci] [--episodes N] [--batch-size 64] [--engine mjx]
                                       [--flight-chunk C] [--tail full]

Runs the code on PYTHONPATH, so the same script times an older checkout (`--out` elsewhere).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

CHILD = r"""
import json, sys, tempfile, time
t0 = time.perf_counter()
from ttsjax.cli.common import setup_jax
setup_jax()
from ttsjax.evaluation import loop as EV
from ttsjax.evaluation import runspec
from ttsjax.evaluation.options import RunOptions
t1 = time.perf_counter()
args = RunOptions(**json.loads(sys.argv[1]))
splits, eps = runspec.load_episodes(args)
config = runspec.eval_config(args, len(eps))
t2 = time.perf_counter()
ev = EV.Evaluator(config)
params = runspec.eval_params(ev, args)
t3 = time.perf_counter()
first = []
progress = lambda done, d, a: first.append(time.perf_counter()) if d is not None and not first else None
with tempfile.TemporaryDirectory() as tmp:
    EV.evaluate(eps, config, params, out_dir=tmp + "/run", evaluator=ev, progress=progress)
t4 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "episodes_s": t2 - t1, "evaluator_s": t3 - t2,
                  "first_decision_s": first[0] - t3, "process_to_first_decision_s": first[0] - t0,
                  "rest_s": t4 - first[0], "episodes": len(eps),
                  "protocol": getattr(args, "protocol", "legacy")}))   # before the protocols: the legacy rules
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--split", default="ci")
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--engine", default="mjx")
    ap.add_argument("--flight-chunk", type=int, default=None, help="RunOptions.flight_chunk (default: the run's)")
    ap.add_argument("--tail", default=None, help="RunOptions.tail (default: the run's)")
    ap.add_argument("--out", default="results/bench/startup.json")
    args = ap.parse_args()
    options = {"split": args.split, "episodes": args.episodes, "batch_size": args.batch_size, "engine": args.engine,
               **{k: getattr(args, k) for k in ("flight_chunk", "tail") if getattr(args, k) is not None}}
    runs = []
    for i in range(args.runs):
        p = subprocess.run([sys.executable, "-c", CHILD, json.dumps(options)], capture_output=True, text=True,
                           env={**os.environ, "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")})
        if p.returncode:
            raise SystemExit(p.stderr[-2000:])
        runs.append(json.loads(p.stdout.strip().splitlines()[-1]))
        print(f"run {i}: " + ", ".join(f"{k} {v:.2f}" for k, v in runs[-1].items() if k.endswith("_s")), flush=True)
    warm = runs[1:] or runs
    median = {k: sorted(r[k] for r in warm)[len(warm) // 2] for k in runs[0] if k.endswith("_s")}
    out = {"protocol": runs[0]["protocol"], "options": options, "runs": runs, "warm_median": median,
           "command": "python benchmarks/bench_startup.py " + " ".join(
               f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None and k != "out"),
           "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
           "note": "first_decision_s counts from the evaluator built (evaluate's own clock); warm_median over "
                   "runs after the first"}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print("warm median: " + ", ".join(f"{k} {v:.2f}" for k, v in median.items()) + f"; wrote {args.out}")


if __name__ == "__main__":
    main()
