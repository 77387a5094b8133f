"""How much device time the tail of continuous batching wastes, by tail scheme: a plain simulation of the
loop's slot filling (`ttsjax.evaluation.batching`'s order) over episode lengths taken from a results folder,
with a step cost linear in the batch size (seconds = a + b * slots; the defaults fit rigid, 16², Par 3 Ser 2
at B = 4 ... 256 on 2 cores). Prints, per scheme, the simulated device seconds and their ratio to the ideal
(every slot of every decision busy at the full batch's cost per slot). No JAX: a second to run.

    python benchmarks/sim_tail.py RUN_FOLDER [--episodes 768 3005] [--batch-size 256]
"""

from __future__ import annotations

import argparse
from collections import deque

import numpy as np
import pyarrow.parquet as pq

SCHEMES = {"full": (1, 256), "quarter, at least 16": (4, 16), "halve, at least 16": (2, 16),
           "halve, at least 8": (2, 8)}


def sizes(batch: int, factor: int, least: int) -> tuple[int, ...]:
    out = [batch]
    while factor > 1 and out[-1] // factor >= least:
        out.append(out[-1] // factor)
    return tuple(out)


def device_seconds(lengths, batch, allowed, cost) -> float:
    queue = deque(range(len(lengths)))
    slots = [queue.popleft() if queue else None for _ in range(batch)]
    age = [0] * len(lengths)
    total = 0.0
    while any(j is not None for j in slots):
        total += cost(len(slots))
        for j in slots:
            if j is not None:
                age[j] += 1
        for s, j in enumerate(slots):
            if j is not None and age[j] >= lengths[j]:
                slots[s] = queue.popleft() if queue else None
        live = [j for j in slots if j is not None]
        if not queue and live:
            target = min(x for x in allowed if x >= len(live))
            if target < len(slots):
                slots = live + [None] * (target - len(live))
    return total


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a results folder (its episodes.parquet gives the episode lengths)")
    ap.add_argument("--episodes", type=int, nargs="+", default=[768, 3005])
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--cost", type=float, nargs=2, default=[0.005, 0.0012], help="a, b of a + b * slots")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    base = pq.read_table(f"{args.run}/episodes.parquet").column("decisions").to_pylist()
    cost = lambda b: args.cost[0] + args.cost[1] * b  # noqa: E731
    rs = np.random.default_rng(args.seed)
    for n in args.episodes:
        lengths = [base[i % len(base)] for i in rs.permutation(n)]
        ideal = sum(lengths) * cost(args.batch_size) / args.batch_size
        for name, (factor, least) in SCHEMES.items():
            t = device_seconds(lengths, args.batch_size, sizes(args.batch_size, factor, least), cost)
            print(f"{n} episodes, {name:22s}: {t:7.1f} s simulated, {t / ideal:.2f}x the ideal {ideal:.1f} s")


if __name__ == "__main__":
    main()
