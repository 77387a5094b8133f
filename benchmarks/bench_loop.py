"""The closed loop against its compiled step, in one run: episode-decisions per second of `evaluate` (continuous
batching, a results folder written as `ttsjax run` writes it) over N episodes, the fused decision step's rate
on a full batch (as benchmarks/bench_step.py measures it: B episodes at their start poses, B / seconds per
step), their ratio, and where the loop's host time goes, for each engine. Writes results/bench/loop_<engine>.json.

    python benchmarks/bench_loop.py                               # rigid and mjx, 768 ts episodes, B 256, 16²
    python benchmarks/bench_loop.py --engine rigid --episodes 256 --repeats 1       # a quick look
    python benchmarks/bench_loop.py --tail full                   # the baseline's tail (batch_size to the end)

Each repeat times the fused step (median of --step-repeats calls) and then one whole loop run, so every ratio
compares two numbers measured side by side; the figures reported are the medians over repeats. The first loop
run (compiles included: the step at every tail size, the refill) is reported apart and not in the medians.
loop_full_batch_step_s: the median time of the loop's own decisions with every slot live (mid-flight poses),
beside the fused step's time on start poses. Stage breakdown (seconds, from `Evaluator.stats`: the loop's own
clock, `ttsjax.evaluation.batching`): wait =
blocked on the device; refill, tail, dispatch, rows, staging = host work; consumer = the records and the
results writer while the device computes the next decision. Runs with the code on PYTHONPATH, so the same
script measures an older checkout (its loop has no stage clock and no tail option: those fields are null).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import tempfile
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402
from start_batch import start_batch  # noqa: E402  (benchmarks/, the script's folder)

from ttsjax.cli.common import setup_jax  # noqa: E402
from ttsjax.evaluation import loop as EV  # noqa: E402
from ttsjax.world import episodes as E  # noqa: E402

try:  # the preset the configuration follows (results name their protocol); absent before the protocols
    from ttsjax.evaluation.protocol import name_of as protocol_name  # noqa: E402
except ImportError:
    protocol_name = lambda config: None  # noqa: E731


def fused_step_seconds(ev, eps, pads, params, repeats):
    """Median seconds of one fused decision step on the first B episodes at their start poses."""
    b = ev.config.batch_size
    batch, state = start_batch(ev, eps[:b], pads)
    stacked, slot_config = EV.stack_params([params]), np.zeros(b, np.int32)
    jax.block_until_ready(ev.step(batch, state, stacked, slot_config))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(ev.step(batch, state, stacked, slot_config))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def loop_run(ev, eps, params, writer: bool):
    """One `evaluate` over eps: (seconds, episode-decisions, first decision seconds, stage stats or None)."""
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        records, _, timing = EV.evaluate(eps, ev.config, params, evaluator=ev,
                                         out_dir=Path(tmp) / "run" if writer else None)
    wall = time.perf_counter() - t
    stats = getattr(ev, "stats", None)
    return wall, sum(r.decisions for r in records), timing["first_decision_s"], json.loads(json.dumps(
        stats, default=float)) if stats else None


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--engine", default="rigid,mjx", help="comma-separated: rigid, mjx")
    ap.add_argument("--split", default="ts")
    ap.add_argument("--episodes", type=int, default=768)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--resolution", type=int, default=16)
    ap.add_argument("--par", type=int, default=3)
    ap.add_argument("--ser", type=int, default=2)
    ap.add_argument("--tail", default=None,
                    help="full, shrink or compact (default: EvalConfig's; ignored by a checkout without the option)")
    ap.add_argument("--flight-chunk", type=int, default=None,
                    help="EvalConfig.flight_chunk (default: its own, 32 since 2026-12-23, 0 before; ignored by a "
                         "checkout without it)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--step-repeats", type=int, default=5)
    ap.add_argument("--no-writer", action="store_true", help="no results folder (the loop alone)")
    ap.add_argument("--out-dir", default="results/bench")
    ap.add_argument("--label", default="", help="suffix of the output file names (loop_<engine><label>.json)")
    args = ap.parse_args()
    setup_jax()
    eps = E.load_split(args.split)[: args.episodes]
    fields = {f.name for f in dataclasses.fields(EV.EvalConfig)}
    has_tail = "tail" in fields
    for engine in args.engine.split(","):
        extra = {"tail": args.tail} if has_tail and args.tail is not None else {}
        if "flight_chunk" in fields and args.flight_chunk is not None:
            extra["flight_chunk"] = args.flight_chunk
        config = EV.EvalConfig(batch_size=min(args.batch_size, len(eps)), engine=engine,
                               resolution=args.resolution, p_max=args.par, s_max=args.ser, **extra)
        ev = EV.Evaluator(config)
        params = ev.default_params()
        pads = ev.env.pads(eps)
        b = config.batch_size
        t = time.perf_counter()
        step_s = fused_step_seconds(ev, eps, pads, params, 1)
        first_step_call_s = time.perf_counter() - t
        wall0, n0, first0, stats0 = loop_run(ev, eps, params, not args.no_writer)
        print(f"{engine}: first run (compiles included) {wall0:.1f} s, {n0 / wall0:.1f} episode-decisions/s",
              flush=True)
        reps = []
        for r in range(args.repeats):
            step_s = fused_step_seconds(ev, eps, pads, params, args.step_repeats)
            wall, n, first, stats = loop_run(ev, eps, params, not args.no_writer)
            rep = {"fused_step_s": step_s, "fused_rate": b / step_s, "loop_wall_s": wall,
                   "episode_decisions": n, "loop_rate": n / wall, "ratio": (n / wall) / (b / step_s),
                   "first_decision_s": first, "stats": stats}
            if stats:
                sec = stats["seconds"]
                rep["host_s"] = wall - sec["wait"]
                full = [x[2] for x in stats.get("trace", [])[1:] if x[0] == b and x[1] == b]
                # the loop's own full-batch steps (mid-flight, all slots live): against the fused step's
                # start-pose batch, what the loop's steps cost
                rep["loop_full_batch_step_s"] = float(np.median(full)) if full else None
                stats.pop("trace", None)
            reps.append(rep)
            print(f"{engine} repeat {r}: loop {rep['loop_rate']:.1f}/s, fused step {rep['fused_rate']:.1f}/s, "
                  f"ratio {rep['ratio']:.2f}" + (f"; loop full-batch step {rep['loop_full_batch_step_s']} s, "
                                                  f"stages {json.dumps({k: round(v, 2) for k, v in sec.items()})}"
                                                  f", batch sizes {stats['batch_sizes']}" if stats else ""),
                  flush=True)
        med = lambda key: float(np.median([x[key] for x in reps]))  # noqa: E731
        full_steps = [x["loop_full_batch_step_s"] for x in reps if x.get("loop_full_batch_step_s")]
        stage_median = None
        if reps and reps[0]["stats"]:
            keys = reps[0]["stats"]["seconds"].keys()
            stage_median = {k: float(np.median([x["stats"]["seconds"].get(k, 0.0) for x in reps])) for k in keys}
        out = {
            "protocol": protocol_name(config),
            "engine": engine, "episodes": len(eps), "split": args.split, "B": b, "resolution": args.resolution,
            "par": args.par, "ser": args.ser, "tail": getattr(config, "tail", None),
            "flight_chunk": getattr(config, "flight_chunk", None),
            "writer": not args.no_writer,
            "median": {"loop_rate": med("loop_rate"), "fused_rate": med("fused_rate"), "ratio": med("ratio"),
                       "loop_wall_s": med("loop_wall_s"), "stage_seconds": stage_median,
                       "fused_step_s": med("fused_step_s"),
                       "loop_full_batch_step_s": float(np.median(full_steps)) if full_steps else None},
            "first_run": {"wall_s": wall0, "episode_decisions": n0, "first_decision_s": first0,
                          "first_step_call_s": first_step_call_s, "stats": stats0},
            "repeats": reps,
            "command": "python benchmarks/bench_loop.py " + " ".join(
                f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()
                if k not in ("out_dir", "label", "engine", "no_writer") and v is not None) + f" --engine {engine}"
                + (" --no-writer" if args.no_writer else ""),
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "jax": jax.__version__},
            "note": "ratio = loop episode-decisions/s over fused-step episode-decisions/s, each repeat side by "
                    "side, median over repeats; shared machine: compare ratios, not absolute rates",
        }
        path = Path(args.out_dir) / f"loop_{engine}{args.label}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=1))
        print(f"{engine}: median loop {out['median']['loop_rate']:.1f}/s, fused {out['median']['fused_rate']:.1f}/s, "
              f"ratio {out['median']['ratio']:.2f}; wrote {path}", flush=True)


if __name__ == "__main__":
    main()
