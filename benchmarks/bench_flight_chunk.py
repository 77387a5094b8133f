"""The batch's flights in chunks (`EvalConfig.flight_chunk`, `Environment.fly_batch`): what a chunk size costs, and
which rearrangements of the slots leave every number of the decision step unchanged. Writes
results/bench/flight_chunk.json.

    python benchmarks/bench_flight_chunk.py                        # mjx; chunks 0 (one vmap), 4, 8, 16, 32, 64
    python benchmarks/bench_flight_chunk.py --engine rigid --chunks 0,32

1. Time: the flights of B = 256 slots (500 physics steps, the default decision), median of 5 calls, with 256,
   128, 64, 24 and 8 slots live, scattered at random as a run's tail leaves them.
2. Invariance (64 `ts` episodes at their start poses, 8² views, 3 decisions of the whole step, per chunk size):
   - "lane class": the slots permuted so that each keeps its place within its chunk (slot s -> s' with
     s' = s mod C). Every leaf of the state and the log equal, bit for bit, means the tail could pack live
     episodes into fewer chunks without changing a number.
   - "any": an arbitrary permutation (how many slots' numbers moved).
   - "width": batches of 32 and 16 (the first slots) against 64: equal bits mean a slot's numbers do not
     depend on the batch size.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from start_batch import start_batch  # noqa: E402  (benchmarks/, the script's folder)

from ttsjax.cli.common import setup_jax  # noqa: E402
from ttsjax.evaluation import loop as EV  # noqa: E402
from ttsjax.evaluation.protocol import name_of as protocol_name  # noqa: E402
from ttsjax.sim.flight import UAVState  # noqa: E402
from ttsjax.sim.quadrotor import ControllerGains  # noqa: E402
from ttsjax.world import episodes as E  # noqa: E402

LIVE = (256, 128, 64, 24, 8)


def flights(b, rng):
    pos = np.column_stack([rng.uniform(-30, 30, (b, 2)), rng.uniform(3, 40, b)]).astype(np.float32)
    uav = jax.vmap(UAVState.hover)(pos, rng.uniform(-np.pi, np.pi, b).astype(np.float32))
    gains = jax.tree.map(lambda x: jnp.full((b,), x, jnp.float32), ControllerGains())
    return uav, jnp.asarray(pos + rng.uniform(-10, 10, (b, 3)), jnp.float32), gains, jnp.full((b,), 2.0, jnp.float32)


def flight_seconds(engine, chunk, rng):
    env = EV.Evaluator(EV.EvalConfig(engine=engine, batch_size=256, resolution=8, flight_chunk=chunk)).env
    fly, args = jax.jit(env.fly_batch), flights(256, rng)
    out = {}
    for live in LIVE:
        active = np.zeros(256, bool)
        active[rng.choice(256, live, replace=False)] = True
        jax.block_until_ready(fly(*args, jnp.asarray(active)))
        times = []
        for _ in range(5):
            t = time.perf_counter()
            jax.block_until_ready(fly(*args, jnp.asarray(active)))
            times.append(time.perf_counter() - t)
        out[str(live)] = float(np.median(times))
    return out


def steps(engine, chunk, eps, perm=None, decisions=3):
    """The state and log of `decisions` whole steps on eps (in slot order perm), as NumPy, in eps' order."""
    b = len(eps)
    ev = EV.Evaluator(EV.EvalConfig(batch_size=b, engine=engine, resolution=8, flight_chunk=chunk))
    order = np.arange(b) if perm is None else perm
    batch, state = start_batch(ev, [eps[i] for i in order], ev.env.pads(eps))
    stacked, slots = EV.stack_params([ev.default_params()]), np.zeros(b, np.int32)
    back = np.argsort(order)
    out = []
    for _ in range(decisions):
        state, log = ev.step(batch, state, stacked, slots)
        out.append(jax.tree.map(lambda x: np.asarray(x)[back] if np.ndim(x) else np.asarray(x), (state, log)))
    return out


def slots_differing(a, b, n) -> int:
    """Slots (of the first n) in which any leaf of any decision differs."""
    bad = np.zeros(n, bool)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        if np.ndim(x):
            x, y = np.asarray(x)[:n], np.asarray(y)
            bad |= ~((x == y) | (np.isnan(x) & np.isnan(y)) if x.dtype.kind == "f" else x == y).reshape(n, -1).all(1)
    return int(bad.sum())


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--engine", default="mjx")
    ap.add_argument("--chunks", default="0,4,8,16,32,64")
    ap.add_argument("--out", default="results/bench/flight_chunk.json")
    args = ap.parse_args()
    setup_jax()
    rng = np.random.default_rng(0)
    chunks = [int(c) for c in args.chunks.split(",")]
    timing = {}
    for c in chunks:
        timing[str(c)] = flight_seconds(args.engine, c, rng)
        print(f"chunk {c}: seconds per batch of flights by live slots {timing[str(c)]}", flush=True)
    eps = E.load_split("ts")[:64]
    invariance = {}
    for c in [c for c in chunks if c in (0, 16, 32)]:
        ref = steps(args.engine, c, eps)
        row = {"lane_class_permutation": None}        # one vmap over the batch: every slot is its own lane class
        if c:
            lane = np.arange(64).reshape(-1, c)
            for j in range(c):
                lane[:, j] = rng.permutation(lane[:, j])
            row["lane_class_permutation"] = slots_differing(ref, steps(args.engine, c, eps, lane.reshape(-1)), 64)
        row["any_permutation"] = slots_differing(ref, steps(args.engine, c, eps, rng.permutation(64)), 64)
        for b in (32, 16):
            row[f"batch_{b}_vs_64"] = slots_differing(ref, steps(args.engine, c, eps[:b]), b)
        invariance[str(c)] = row
        print(f"chunk {c}: slots whose numbers differ over 3 decisions {row}", flush=True)
    out = {"protocol": protocol_name(EV.EvalConfig(engine=args.engine)), "engine": args.engine, "B": 256,
           "physics_steps": 500, "timing_s_by_live_slots": timing,
           "invariance_slots_differing_of_64": invariance,
           "command": "python benchmarks/bench_flight_chunk.py " + " ".join(sys.argv[1:]),
           "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "jax": jax.__version__},
           "note": "timing: live slots scattered at random; invariance: 0 = every leaf bit-identical"}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
