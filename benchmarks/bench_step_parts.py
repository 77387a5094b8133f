"""The fused decision step's parts under each protocol, or the baseline with one rule changed: observe, decide,
act, the fused step (seconds, median of repeats, with the process's user / system CPU seconds and minor page
faults per call), B episodes (the first B of ts at their start poses), rigid physics, 32² views, Par 3 Ser 2.
Writes results/bench/step_parts.json.

    python benchmarks/bench_step_parts.py                                   # legacy, baseline
    python benchmarks/bench_step_parts.py --variants baseline,detector=oracle,stuck=False --batch-size 64

A variant is a protocol name or FIELD=VALUE applied on top of the baseline preset (an EvalConfig field).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402
from start_batch import start_batch  # noqa: E402  (benchmarks/, the script's folder)

from ttsjax.evaluation import loop as EV  # noqa: E402
from ttsjax.evaluation import protocol  # noqa: E402
from ttsjax.world import episodes as E  # noqa: E402


def timed(fn, repeats):
    """(wall s, user s, system s, minor page faults): medians over `repeats` calls after a first (compiling) one."""
    jax.block_until_ready(fn())
    rows = []
    for _ in range(repeats):
        r0, t = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        jax.block_until_ready(fn())
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        rows.append((time.perf_counter() - t, r1.ru_utime - r0.ru_utime, r1.ru_stime - r0.ru_stime,
                     r1.ru_minflt - r0.ru_minflt))
    return dict(zip(("wall_s", "user_s", "sys_s", "minor_faults"), np.median(np.array(rows), axis=0).tolist()))


def overrides(variant: str) -> dict:
    if variant in protocol.PROTOCOLS:
        return dict(protocol.PROTOCOLS[variant]["config"])
    field, value = variant.split("=", 1)
    out = dict(protocol.PROTOCOLS["baseline"]["config"])
    out[field] = {"True": True, "False": False}.get(value, value)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--variants", default="legacy,baseline")
    ap.add_argument("--out", default="results/bench/step_parts.json")
    args = ap.parse_args()
    b = args.batch_size
    eps = E.load_split("ts")[:b]
    rows = []
    for variant in args.variants.split(","):
        cfg = EV.EvalConfig(batch_size=b, engine="rigid", resolution=args.resolution, p_max=3, s_max=2,
                            **overrides(variant))
        ev = EV.Evaluator(cfg)
        params = ev.default_params()
        batch, state = start_batch(ev, eps)
        keys = jax.vmap(lambda k: jax.random.split(k, 3))(state.key)
        decide = jax.jit(jax.vmap(ev.env.decide, in_axes=(0, 0, 0, None)))
        obs = ev.observe(batch, state)
        dec = decide(keys[:, 1], batch, obs, params)
        stacked, slot_config = EV.stack_params([params]), np.zeros(b, np.int32)
        per_slot = EV.take_params(stacked, slot_config)
        row = {"variant": variant, "protocol": protocol.name_of(cfg),
               "observe": timed(lambda: ev.observe(batch, state), args.repeats),
               "decide": timed(lambda: decide(keys[:, 1], batch, obs, params), args.repeats),
               "act": timed(lambda: ev.act(keys[:, 2], batch, state, obs, dec, per_slot), args.repeats),
               "fused_step": timed(lambda: ev.step(batch, state, stacked, slot_config), args.repeats)}
        rows.append(row)
        print(f"{variant:24s} " + "  ".join(f"{k} {row[k]['wall_s']:.3f} s" for k in
                                            ("observe", "decide", "act", "fused_step")), flush=True)
    out = {"rows": rows, "B": b, "resolution": args.resolution, "engine": "rigid", "par": 3, "ser": 2,
           "command": "python benchmarks/bench_step_parts.py " + " ".join(
               f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k != "out"),
           "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "jax": jax.__version__}}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
