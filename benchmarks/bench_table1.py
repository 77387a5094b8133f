"""A Table-1-sized evaluation: all three splits at full size (ts 1,418, uo 629, um 958), Explore-Refine-Select at
Par 3, Ser 2 with the surrogate VLM and five 32^2 depth views; wall time, time to the first decision
(compile), and decisions per second, written to results/bench/table1_<engine>.json.

    python benchmarks/bench_table1.py --engine mjx        # the default physics
    python benchmarks/bench_table1.py --engine rigid      # the single-rigid-body option, for comparison
    python benchmarks/bench_table1.py --episodes 64       # a quick look (first 64 of each split)
    python benchmarks/bench_table1.py --tail full         # the baseline loop's tail (batch_size slots to the end)
    python benchmarks/bench_table1.py --knobs handset     # the hand-set knobs (the default before 2026-12-22)

The knobs are the baseline protocol's knob set (`--knobs protocol`, what `ttsjax run` applies: the fit to the
paper's single pass) or a named set or knob file; a checkout without knob sets runs its built-in values.

The persistent compilation cache is used as `ttsjax run` uses it (cli.common.setup_jax): a second run reports
the warm-cache first decision. `--tail` and `--flight-chunk` are ignored by a checkout without those options, so
the same script times an older checkout beside this one
(PYTHONPATH=<old checkout> python benchmarks/bench_table1.py ...).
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

from ttsjax.cli.common import setup_jax  # noqa: E402
from ttsjax.evaluation import loop as EV  # noqa: E402
from ttsjax.world import episodes as E  # noqa: E402

try:  # the preset the configuration follows (results name their protocol); absent before the protocols
    from ttsjax.evaluation.protocol import name_of as protocol_name  # noqa: E402
except ImportError:
    protocol_name = lambda config: None  # noqa: E731


def knob_values(spec: str):
    """{knob: value} of `--knobs` (None in a checkout without knob sets: its built-in values run)."""
    try:
        from ttsjax.evaluation import protocol
        return protocol.default_knobs("baseline", spec=None if spec == "protocol" else spec)
    except (ImportError, AttributeError):
        return None


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--engine", default="mjx")
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--par", type=int, default=3)
    ap.add_argument("--ser", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=None, help="first N of each split (default: all)")
    ap.add_argument("--depth-backend", default="jax")
    ap.add_argument("--tail", default=None,
                    help="full, shrink or compact (EvalConfig.tail, default its own; compact needs flight chunks)")
    ap.add_argument("--knobs", default="protocol", help="protocol (the baseline protocol's knob set), handset, or "
                                                          "a knob file")
    ap.add_argument("--flight-chunk", type=int, default=None,
                    help="EvalConfig.flight_chunk (default: its own, 32 since 2026-12-23, 0 before; ignored by a "
                         "checkout without it)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    setup_jax()
    fields = {f.name for f in dataclasses.fields(EV.EvalConfig)}
    has_tail = "tail" in fields
    chunk = {"flight_chunk": args.flight_chunk} if "flight_chunk" in fields and args.flight_chunk is not None else {}
    splits = ("ts", "uo", "um")
    eps = []
    for s in splits:
        eps += E.load_split(s)[: args.episodes] if args.episodes else E.load_split(s)
    config = EV.EvalConfig(p_max=args.par, s_max=args.ser, engine=args.engine, resolution=args.resolution,
                           batch_size=args.batch_size, depth_backend=args.depth_backend,
                           **({"tail": args.tail} if has_tail and args.tail is not None else {}), **chunk)
    decisions = {"n": 0, "t": []}

    def progress(done, decision, active):
        if decision is not None:
            decisions["n"] += 1
            decisions["t"].append(time.perf_counter())
            if decisions["n"] % 25 == 0:
                print(f"  {done}/{len(eps)} episodes done, batch decision {decisions['n']}, {active} flying, "
                      f"{time.perf_counter() - t0:.0f} s", flush=True)

    t0 = time.perf_counter()
    ev = EV.Evaluator(config)
    knobs = knob_values(args.knobs)
    params = None
    if knobs:
        from ttsjax.evaluation import knobs as K
        params = K.apply_knobs(ev.default_params(args.par, args.ser), knobs)
    with tempfile.TemporaryDirectory() as tmp:
        records, metrics, timing = EV.evaluate(eps, config, params, par=args.par, ser=args.ser,
                                               out_dir=Path(tmp) / "run", progress=progress, evaluator=ev)
    wall = time.perf_counter() - t0
    episode_decisions = sum(r.decisions for r in records)
    steady = decisions["t"][-1] - decisions["t"][0] if len(decisions["t"]) > 1 else float("nan")
    result = {
        "command": "python benchmarks/bench_table1.py " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None and k != "out"),
        "episodes": len(eps), "splits": {s: sum(e.split == s for e in eps) for s in splits},
        "protocol": protocol_name(config), "knobs": knobs,
        "config": {"engine": args.engine, "resolution": args.resolution, "batch_size": args.batch_size,
                   "par": args.par, "ser": args.ser, "depth_backend": args.depth_backend,
                   "tail": getattr(config, "tail", None),
                   "flight_chunk": getattr(config, "flight_chunk", None),
                   "decision_time_s": config.decision_time, "physics_steps_per_decision":
                   round(config.decision_time / 0.01), "max_decisions": config.max_decisions},
        "wall_s": wall, "first_decision_s": timing["first_decision_s"], "batch_decisions": decisions["n"],
        "seconds_per_batch_decision_steady": steady / max(decisions["n"] - 1, 1),
        "episode_decisions": episode_decisions, "episode_decisions_per_s": episode_decisions / wall,
        "loop_stats": json.loads(json.dumps(getattr(ev, "stats", None), default=float)),
        "metrics": {s: {k: metrics[s][k] for k in ("NE", "SR", "OSR", "SPL", "collision", "tokens")}
                    for s in splits if s in metrics},
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "jax": jax.__version__},
    }
    out = Path(args.out or f"results/bench/table1_{args.engine}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(json.dumps({k: result[k] for k in ("episodes", "wall_s", "first_decision_s", "episode_decisions",
                                             "episode_decisions_per_s", "seconds_per_batch_decision_steady")}))
    for s, m in result["metrics"].items():
        print(f"{s}: NE {m['NE']:.1f}  SR {m['SR']:.1f}  OSR {m['OSR']:.1f}  SPL {m['SPL']:.1f}  "
              f"collision {m['collision']:.1f}  tokens {m['tokens']:.0f}")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
