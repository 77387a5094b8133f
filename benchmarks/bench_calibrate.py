"""One calibration generation as one batched program: 64 settings (a CMA-ES population around the default knobs,
`ttsjax calibrate`'s first ask) x 256 episodes (the first 86 / 85 / 85 of ts, uo, um), every setting on every
episode, in one `Evaluator.run_many` call, under the calibration's row (baseline protocol, rigid physics, 16²
views, Par 1 Ser 1, L1 hint). Writes results/bench/calibrate.json.

    python benchmarks/bench_calibrate.py                       # 64 x 256, batch 256
    python benchmarks/bench_calibrate.py --batch-size 256,512  # one generation per batch size
    python benchmarks/bench_calibrate.py --population 8 --episodes 32   # a quick look

The compile is paid once, before the clock, on a warm-up run of one batch (the same program: the batch size is
static). Reported per batch size: the generation's wall time, episode-decisions and their rate, the loop's host
stages (`Evaluator.stats`), the load average before and after (another job on the machine shows there). The
goal (issue 14): <= 5 min on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

from ttsjax.calibrate import fit as F  # noqa: E402
from ttsjax.calibrate import space as SP  # noqa: E402
from ttsjax.calibrate.targets import load_targets  # noqa: E402
from ttsjax.cli.common import setup_jax  # noqa: E402
from ttsjax.evaluation.protocol import name_of as protocol_name  # noqa: E402


def split_counts(total: int, splits) -> dict:
    """`total` episodes over the splits, as evenly as possible, the first splits taking the remainder."""
    base, extra = divmod(total, len(splits))
    return {s: base + (1 if i < extra else 0) for i, s in enumerate(splits)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--population", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=256, help="episodes in all, over ts, uo, um")
    ap.add_argument("--batch-size", default="256", help="comma-separated slot counts, one generation each")
    ap.add_argument("--engine", default="rigid")
    ap.add_argument("--resolution", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/bench/calibrate.json")
    args = ap.parse_args()
    setup_jax()
    targets = load_targets()
    counts = split_counts(args.episodes, targets.splits)
    rows = []
    for b in [int(x) for x in args.batch_size.split(",")]:
        setup = F.Setup(targets=targets, dims=SP.parse_knobs(None), population=args.population,
                        episodes=max(counts.values()), seed=args.seed, engine=args.engine,
                        resolution=args.resolution, batch_size=b)
        sim = F.Simulator(setup)
        keep = {s: [e for e in sim.episodes if e.split == s][: counts[s]] for s in targets.splits}
        sim.episodes = [e for s in targets.splits for e in keep[s]]
        es = F.new_optimiser(setup, SP.to_unit(setup.dims, sim.start_knobs(setup.dims)))
        knob_sets = [SP.to_knobs(setup.dims, [min(max(float(v), 0.0), 1.0) for v in x]) for x in es.ask()]
        t = time.perf_counter()   # compile + one batch, the same program (static batch size)
        for _ in sim.ev.run_many(sim.episodes[:b], [sim.base], seed=args.seed):
            pass
        warm = time.perf_counter() - t
        load_before = os.getloadavg()
        t = time.perf_counter()
        metrics = sim.evaluate(knob_sets, args.seed)
        wall = time.perf_counter() - t
        load_after = os.getloadavg()
        objectives = [F.objective(targets.targets, m) for m in metrics]
        rows.append({"batch_size": sim.config.batch_size, "wall_s": wall, "minutes": wall / 60,
                     "goal_met": wall <= 300.0, "warmup_compile_and_one_batch_s": warm,
                     "episode_decisions": sim.stats["episode_decisions"],
                     "episode_decisions_per_s": sim.stats["episode_decisions"] / wall,
                     "items": len(knob_sets) * len(sim.episodes),
                     "loop_stats": json.loads(json.dumps(sim.stats["loop"], default=float)),
                     "load_average_before": load_before, "load_average_after": load_after,
                     "objective_best": min(objectives), "objective_median": sorted(objectives)[len(objectives) // 2]})
        print(f"batch {b}: {args.population} settings x {len(sim.episodes)} episodes in {wall:.0f} s "
              f"({rows[-1]['episode_decisions_per_s']:.0f} episode-decisions/s; load {load_before[0]:.1f} -> "
              f"{load_after[0]:.1f})", flush=True)
    doc = {"protocol": protocol_name(sim.config),
           "command": "python benchmarks/bench_calibrate.py " + " ".join(
               f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k != "out"),
           "population": args.population, "episodes": len(sim.episodes), "episodes_per_split": counts,
           "knobs": [d.describe() for d in setup.dims], "engine": args.engine, "resolution": args.resolution,
           "par": 1, "ser": 1, "goal_s": 300.0, "rows": rows,
           "machine": {"cpus": os.cpu_count(), "machine": platform.machine(), "jax": jax.__version__,
                       "backend": jax.default_backend()}}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
