"""Batched flight throughput: MJX vs MuJoCo C (`mujoco.rollout`) vs the rigid-body engine.

    python benchmarks/bench_flight.py [--batches 256 1024 4096] [--n-steps 200] [--reps 3]

Env-steps/s = episodes x physics steps / wall time of one batched decision (median of `--reps`), compile
time measured separately (`jit(...).lower(...).compile()`). MJX and rigid run the whole closed loop
(`jit(vmap(scan(controller + step)))`); `mujoco.rollout` replays the rigid run's rotor thrusts open loop
(it has no controller, which favours it). MJX at B > 2048 runs in chunks of 2048 on one CPU device, since
`vmap(mjx.step)` at B >= 3072 can hang in `block_until_ready` on this jaxlib (docs: STACK.md item 5).
Writes results/bench/flight.json. Figures on a shared machine are noisy (+-30 %).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import mujoco.rollout  # noqa: E402
import numpy as np  # noqa: E402

from ttsjax.sim.flight import UAVState, make_flight  # noqa: E402
from ttsjax.sim.quadrotor import ControllerGains, QuadParams, flight_model  # noqa: E402
from ttsjax.world.files import atomic_write_text  # noqa: E402

MJX_CHUNK = 2048
NOT_NEEDED_IN_MJX_STEP = (
    "For one free rigid body whose frame is its centre of mass, mjx.step still runs: kinematics and com "
    "over the body tree, the composite-rigid-body mass matrix and its Cholesky factor/solve (the 6x6 matrix "
    "is constant diag(m, m, m, Ixx, Iyy, Izz) in these coordinates), recursive Newton-Euler in spatial "
    "algebra for bias forces (here only omega x I omega), site-transmission Jacobians for the actuators (a "
    "constant 6x4 wrench matrix here), passive/tendon/sensor/energy stages, and data-structure rebuilds "
    "from the template every step. Collision, constraint and the Euler-damping refactorisation are "
    "disabled in the flight model's flags."
)


def episodes(batch: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    start = np.column_stack([rng.uniform(-50, 50, (batch, 2)), rng.uniform(5, 40, batch)]).astype(np.float32)
    step = rng.normal(size=(batch, 3)) * np.array([5.0, 5.0, 1.0])
    return UAVState.hover(start, rng.uniform(-np.pi, np.pi, batch)), jnp.asarray(start + step, jnp.float32)


def time_jax(fn, args, reps):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # warm-up
    runs = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - t0)
    return compiled, out, compile_s, statistics.median(runs)


def bench_engine(engine, params, batch, n_steps, reps, max_speed):
    fly = jax.vmap(make_flight(params, engine, n_steps=n_steps), in_axes=(0, 0, None, None))
    state, waypoint = episodes(batch)
    gains = ControllerGains()
    chunk = MJX_CHUNK if engine == "mjx" and batch > MJX_CHUNK else batch
    n_chunks = batch // chunk
    sub = lambda x, i: jax.tree.map(lambda a: a[i * chunk:(i + 1) * chunk], x)  # noqa: E731
    compiled, out, compile_s, run_s = time_jax(fly, (sub(state, 0), sub(waypoint, 0), gains, max_speed), reps)
    if n_chunks > 1:
        outs, runs = [], []
        for _ in range(reps):
            t0 = time.perf_counter()
            outs = [jax.block_until_ready(compiled(sub(state, i), sub(waypoint, i), gains, max_speed))
                    for i in range(n_chunks)]
            runs.append(time.perf_counter() - t0)
        run_s = statistics.median(runs)
        out = jax.tree.map(lambda *a: np.concatenate(a), *outs)
    assert np.isfinite(np.asarray(out.positions)).all()
    return dict(engine=engine, batch=batch, chunks=n_chunks, compile_s=compile_s, run_s=run_s,
                env_steps_per_s=batch * n_steps / run_s), state, out


def bench_rollout(params, batch, n_steps, reps, state, ctrl, nthread):
    model = flight_model(params)
    data = mujoco.MjData(model)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    init = np.empty((batch, mujoco.mj_stateSize(model, spec)))
    qpos = np.asarray(state.qpos, np.float64)
    for b in range(batch):
        data.qpos[:] = qpos[b]
        mujoco.mj_getState(model, data, init[b], spec)
    ctrl = np.asarray(ctrl, np.float64)
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    runs = []
    with mujoco.rollout.Rollout(nthread=nthread) as ro:
        ro.rollout(model, datas, init, ctrl)  # warm-up (thread pool start)
        for _ in range(reps):
            t0 = time.perf_counter()
            ro.rollout(model, datas, init, ctrl)
            runs.append(time.perf_counter() - t0)
    run_s = statistics.median(runs)
    return dict(engine=f"mujoco.rollout (C, {nthread} threads, open-loop controls)", batch=batch, chunks=1,
                compile_s=0.0, run_s=run_s, env_steps_per_s=batch * n_steps / run_s)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[256, 1024, 4096])
    ap.add_argument("--n-steps", type=int, default=200)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--max-speed", type=float, default=2.0)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results/bench/flight.json"))
    args = ap.parse_args()
    params = QuadParams()
    nthread = os.cpu_count() or 1
    rows = []
    for batch in args.batches:
        for engine in ("rigid", "mjx"):
            row, state, out = bench_engine(engine, params, batch, args.n_steps, args.reps, args.max_speed)
            rows.append(row)
            print(f"{engine:>6} B={batch:5d}: {row['env_steps_per_s'] / 1e6:7.3f} M env-steps/s "
                  f"(run {row['run_s']:.3f} s, compile {row['compile_s']:.1f} s, chunks {row['chunks']})",
                  flush=True)
            if engine == "rigid":
                rigid_state, rigid_ctrl = state, out.ctrl
        row = bench_rollout(params, batch, args.n_steps, args.reps, rigid_state, rigid_ctrl, nthread)
        rows.append(row)
        print(f"     C B={batch:5d}: {row['env_steps_per_s'] / 1e6:7.3f} M env-steps/s "
              f"(run {row['run_s']:.3f} s)", flush=True)

    print(f"\n{'engine':<52} {'B':>6} {'M env-steps/s':>14} {'run s':>8} {'compile s':>10}")
    for r in rows:
        print(f"{r['engine']:<52} {r['batch']:>6} {r['env_steps_per_s'] / 1e6:>14.3f} {r['run_s']:>8.3f} "
              f"{r['compile_s']:>10.1f}")
    result = dict(
        benchmark="bench_flight",
        config=dict(batches=args.batches, n_steps=args.n_steps, timestep=params.timestep, reps=args.reps,
                    max_speed=args.max_speed, mjx_chunk=MJX_CHUNK, params=params.__dict__,
                    gains={k: float(v) for k, v in ControllerGains().__dict__.items()}),
        environment=dict(jax=jax.__version__, mujoco=mujoco.__version__, cpus=nthread,
                         device=str(jax.devices()[0]), platform=platform.platform(),
                         jax_cache=jax.config.jax_compilation_cache_dir),
        notes=["Shared machine (other jobs running): figures are noisy, +-30 %.",
               "MJX at B > 2048 runs as chunks of 2048 on one device (STACK.md item 5: B >= 3072 can hang).",
               "mujoco.rollout replays the rigid run's thrusts open loop: no controller cost in C's figures.",
               "Compile time: jit(vmap(fly)) at that batch, cold (this script sets no persistent cache).",
               NOT_NEEDED_IN_MJX_STEP],
        results=rows,
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
