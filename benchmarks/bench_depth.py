"""Depth rays/s (JAX caster with and without culling vs MuJoCo C mj_multiRay, 1 and 2 threads) and
first_collision time. Writes results/bench/depth.json with the resolved config.

    python benchmarks/bench_depth.py [--quick]
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from ttsjax.sim import collision as C  # noqa: E402
from ttsjax.sim import depth as D  # noqa: E402
from ttsjax.world.files import atomic_write_text  # noqa: E402
from ttsjax.world.scene import load_scene  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _time(fn, repeats):
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best


def scenes(quick: bool):
    out = [(f"random_{n}", C.random_geoms(n, n, extent=500.0), 500.0) for n in (50, 200, 1000)]
    for p in sorted(glob.glob(str(ROOT / "scenes/maps/*.json"))):
        if p.endswith("index.json"):
            continue
        s = load_scene(p)
        x0, y0, x1, y1 = s.extent
        out.append((s.name, s.geoms, min(x1 - x0, y1 - y0)))
    return out[:4] if quick else out


def poses(b, extent, seed=0):
    rng = np.random.default_rng(seed)
    pos = np.column_stack([rng.uniform(-0.4, 0.4, (b, 2)) * extent, rng.uniform(2.0, 40.0, b)])
    return pos, rng.uniform(-np.pi, np.pi, b)


def bench_depth(name, geoms, extent, b, res, chunk, tiles, slots, repeats, with_unculled):
    pos, yaw = poses(b, extent)
    g = len(geoms)
    pad = max(8, int(np.ceil(g / 64)) * 64)
    dg = C.stack_device_geoms([geoms] * b, pad_to=pad)
    jpos, jyaw = jnp.asarray(pos, jnp.float32), jnp.asarray(yaw, jnp.float32)
    rays = b * 5 * res * res
    row = {"scene": name, "G": g, "B": b, "resolution": res, "rays": rays}
    depth_fn = D.make_depth_fn("jax", res, chunk=chunk, tiles=tiles, slots=slots)
    fn = jax.jit(D.map_episodes(depth_fn, batch_size=1))
    t = time.perf_counter()
    culled = jax.block_until_ready(fn(dg, jpos, jyaw))
    row["jax_culled_compile_s"] = time.perf_counter() - t
    row["jax_culled_s"] = _time(lambda: fn(dg, jpos, jyaw), repeats)
    fv = jax.jit(jax.vmap(depth_fn))
    culled_vmap = jax.block_until_ready(fv(dg, jpos, jyaw))
    row["jax_culled_vmap_s"] = _time(lambda: fv(dg, jpos, jyaw), repeats)
    row["map_vs_vmap_max_abs"] = float(np.abs(np.asarray(culled) - np.asarray(culled_vmap)).max())
    if with_unculled:
        fu = jax.jit(jax.vmap(D.make_depth_fn("jax", res, cull=False)))
        full = jax.block_until_ready(fu(dg, jpos, jyaw))
        row["jax_unculled_s"] = _time(lambda: fu(dg, jpos, jyaw), 1)
        # same program shape (vmap) on both sides; lax.map vs vmap differ by float32 rounding alone
        row["culled_vs_unculled_max_abs"] = float(np.abs(np.asarray(culled_vmap) - np.asarray(full)).max())
    for threads in (1, 2):
        host = D.DepthHost(res, threads=threads)
        for i in range(b):
            host.register(i, geoms)  # cached: one MjModel, one MjData per episode
        ids = np.arange(b)
        host_out = host.render(ids, pos, yaw)
        row[f"mj_multiRay_{threads}t_s"] = _time(lambda h=host, i=ids: h.render(i, pos, yaw), repeats)
        host.close()
    err = np.abs(np.asarray(culled) - host_out)
    row["jax_vs_mujoco_max_abs"] = float(err.max())
    row["jax_vs_mujoco_frac_over_1mm"] = float((err > 1e-3).mean())  # float32 grazing rays
    for k in [k for k in row if k.endswith("_s") and "compile" not in k]:
        row[k.replace("_s", "_Mrays_per_s")] = rays / row[k] / 1e6
    return row


def bench_collision(b, t_steps, g, chunk, repeats):
    geoms = C.random_geoms(7, g, extent=500.0)
    dg = C.stack_device_geoms([geoms] * b)
    rng = np.random.default_rng(1)
    start = np.column_stack([rng.uniform(-200, 200, (b, 2)), rng.uniform(2, 40, b)])
    vel = rng.normal(size=(b, 1, 3))
    vel /= np.linalg.norm(vel, axis=-1, keepdims=True)  # 1 m/s for 5 s: one decision of 5 m
    traj = jnp.asarray(start[:, None] + vel * np.linspace(0, 5, t_steps)[None, :, None], jnp.float32)
    out = {"B": b, "T": t_steps, "G": g, "chunk": chunk}
    fc = jax.jit(jax.vmap(lambda gg, p: C.first_collision(gg, p, 0.4, chunk=chunk)))
    fu = jax.jit(jax.vmap(lambda gg, p: C.first_collision_unculled(gg, p, 0.4)))
    a = jax.block_until_ready(fc(dg, traj))
    u = jax.block_until_ready(fu(dg, traj))
    out["culled_s"] = _time(lambda: fc(dg, traj), repeats)
    out["unculled_s"] = _time(lambda: fu(dg, traj), 1)
    out["results_identical"] = bool((np.asarray(a) == np.asarray(u)).all())
    out["collided"] = int((np.asarray(a) >= 0).sum())
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--res", type=int, default=32)
    ap.add_argument("--chunk", type=int, default=64)
    ap.add_argument("--tiles", type=int, default=None, help="tiles per side (default: resolution // 8, at most 4)")
    ap.add_argument("--slots", type=int, default=4)
    ap.add_argument("--batches", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--out", default=str(ROOT / "results/bench/depth.json"))
    args = ap.parse_args()
    repeats = 1 if args.quick else 2
    rows = []
    print(f"{'scene':<14}{'G':>5}{'B':>5} | Mrays/s: {'jax map':>8}{'jax vmap':>9}{'jax full':>9}{'C 1t':>7}"
          f"{'C 2t':>7}"
          f" | {'s/decision':>10} {'max|jax-C|':>10}")
    for name, geoms, extent in scenes(args.quick):
        for b in args.batches:
            row = bench_depth(name, geoms, extent, b, args.res, args.chunk, args.tiles, args.slots, repeats,
                              with_unculled=(b == min(args.batches)))
            rows.append(row)
            full = row.get("jax_unculled_Mrays_per_s", float("nan"))
            print(f"{name:<14}{row['G']:>5}{b:>5} |          {row['jax_culled_Mrays_per_s']:>8.2f}"
                  f"{row['jax_culled_vmap_Mrays_per_s']:>9.2f}{full:>9.2f}"
                  f"{row['mj_multiRay_1t_Mrays_per_s']:>7.2f}{row['mj_multiRay_2t_Mrays_per_s']:>7.2f}"
                  f" | {row['jax_culled_s']:>10.3f} {row['jax_vs_mujoco_max_abs']:>10.1e}", flush=True)
    coll = bench_collision(256 if args.quick else 1024, 200, 1000, 32, repeats)
    print(f"first_collision B={coll['B']} T={coll['T']} G={coll['G']}: culled {coll['culled_s']:.3f} s, "
          f"unculled {coll['unculled_s']:.3f} s, identical={coll['results_identical']}, "
          f"collided={coll['collided']}")
    config = {"resolution": args.res, "fovy_deg": 90.0, "max_depth": 100.0, "chunk": args.chunk,
              "tiles": args.tiles, "slots": args.slots, "batches": args.batches, "repeats": repeats,
              "poses": "xy uniform in the central 80% of the map, "
              "z 2-40 m, yaw uniform", "timing": "best of repeats after one warm-up/compile call",
              "jax": jax.__version__, "mujoco": mujoco.__version__, "cpus": os.cpu_count(),
              "machine": platform.processor() or platform.machine(), "backend": jax.default_backend()}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps({"config": config, "depth": rows, "first_collision": coll}, indent=1))
    print("wrote", args.out)


if __name__ == "__main__":
    main()
