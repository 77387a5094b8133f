"""Where a decision's time goes: observe (five depth views + hint), decide (Explore-Refine-Select with the
surrogate), act (flight + per-step collisions + stop detector), per batch of B episodes, for both physics
engines in the same run on the same batch. Writes results/bench/step.json.

    python benchmarks/bench_step.py [--batch-size 256] [--resolution 32] [--repeats 5]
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
import numpy as np  # noqa: E402
from start_batch import start_batch  # noqa: E402  (benchmarks/, the script's folder)

from ttsjax.evaluation import loop as EV  # noqa: E402
from ttsjax.world import episodes as E  # noqa: E402


def timed(fn, repeats):
    t = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return out, first, float(np.median(times))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="results/bench/step.json")
    args = ap.parse_args()
    b = args.batch_size
    eps = E.load_split("ts")[:b]
    rows = []
    for engine in ("mjx", "rigid"):
        cfg = EV.EvalConfig(batch_size=b, engine=engine, resolution=args.resolution, p_max=3, s_max=2)
        ev = EV.Evaluator(cfg)
        params = ev.default_params()
        batch, state = start_batch(ev, eps)
        keys = jax.vmap(lambda k: jax.random.split(k, 3))(state.key)
        decide = jax.jit(jax.vmap(ev.env.decide, in_axes=(0, 0, 0, None)))
        obs, c_obs, t_obs = timed(lambda: ev.observe(batch, state), args.repeats)
        dec, c_dec, t_dec = timed(lambda: decide(keys[:, 1], batch, obs, params), args.repeats)
        stacked, slot_config = EV.stack_params([params]), np.zeros(b, np.int32)
        per_slot = EV.take_params(stacked, slot_config)
        _, c_act, t_act = timed(lambda: ev.act(keys[:, 2], batch, state, obs, dec, per_slot), args.repeats)
        _, c_step, t_step = timed(lambda: ev.step(batch, state, stacked, slot_config), args.repeats)
        row = {"engine": engine, "B": b, "resolution": args.resolution, "physics_steps": ev.n_steps,
               "observe_s": t_obs, "decide_s": t_dec, "act_s": t_act, "fused_step_s": t_step,
               "first_call_s": {"observe": c_obs, "decide": c_dec, "act": c_act, "fused_step": c_step},
               "rays_per_s": b * 5 * args.resolution ** 2 / t_obs,
               "physics_env_steps_per_s_in_act": b * ev.n_steps / t_act}
        rows.append(row)
        print(f"{engine:5s} B={b} {args.resolution}^2: observe {t_obs:.3f} s  decide {t_dec:.3f} s  act {t_act:.3f} s"
              f"  fused step {t_step:.3f} s  (compile of the fused step {c_step:.1f} s)", flush=True)
    out = {"rows": rows, "command": "python benchmarks/bench_step.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k != "out"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "jax": jax.__version__},
        "note": "median of repeats on one batch of the first B ts episodes at their start poses; shared machine"}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
