"""Scorer throughput (candidates scored per second): the jitted JAX scorer against two NumPy versions.

Both NumPy versions compute the same published formula: the tests' plain reference (one decision and one
candidate at a time) and a vectorised one. Sizes N x B = 8 x 4096 and 64 x 4096 with five 32^2 depth views;
also the pipeline's
decisions per second with the surrogate VLM (Par 3, Ser 2). Writes results/bench/scorer.json.

    python benchmarks/bench_scorer.py [--repeats 5]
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
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ttsjax.policy import pipeline, proposers, scoring  # noqa: E402
from ttsjax.sim import depth as depth_lib  # noqa: E402


def numpy_score(cands, pos, goal, depth, w=(0.5, 0.3, 0.2), alpha=10.0, roi=0.5):
    """The paper's score in vectorised NumPy (the peer; same maths as ttsjax.policy.scoring 'paper'/'oracle')."""
    h, wd = depth.shape[-2:]
    r0, r1 = int(round(h * (1 - roi) / 2)), int(round(h * (1 + roi) / 2))
    c0, c1 = int(round(wd * (1 - roi) / 2)), int(round(wd * (1 + roi) / 2))
    d_safe = depth[..., r0:r1, c0:c1].min(axis=(-3, -2, -1))
    s_obs = np.log1p(d_safe)[..., None]
    vc = cands - pos[..., None, :]
    vt = goal - pos
    lc = np.linalg.norm(vc, axis=-1)
    lt = np.linalg.norm(vt, axis=-1)[..., None]
    cos = np.einsum("...nk,...k->...n", vc, vt) / np.maximum(lc * lt, 1e-6)
    s_tar = (np.clip(cos, -1, 1) + 1) / 2
    s_prog = np.tanh(lc / alpha)
    return w[0] * s_obs + w[1] * s_tar + w[2] * s_prog


def loop_reference(cands, pos, goal, depth, w=(0.5, 0.3, 0.2), alpha=10.0, roi=0.5):
    """The plain reference of the tests: one decision at a time, one candidate at a time."""
    out = np.empty(cands.shape[:-1])
    for b in range(cands.shape[0]):
        h, wd = depth.shape[-2:]
        r0, r1 = int(round(h * (1 - roi) / 2)), int(round(h * (1 + roi) / 2))
        c0, c1 = int(round(wd * (1 - roi) / 2)), int(round(wd * (1 + roi) / 2))
        s_obs = np.log1p(min(float(depth[b, v, r0:r1, c0:c1].min()) for v in range(depth.shape[1])))
        vt = goal[b] - pos[b]
        for i, c in enumerate(cands[b]):
            vc = c - pos[b]
            cos = float(np.dot(vc, vt) / max(np.linalg.norm(vc) * np.linalg.norm(vt), 1e-6))
            out[b, i] = w[0] * s_obs + w[1] * (cos + 1) / 2 + w[2] * np.tanh(np.linalg.norm(vc) / alpha)
    return out


def timeit(fn, repeats):
    fn()  # warm-up (and compile)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--out", default="results/bench/scorer.json")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    b = args.batch
    rows = []
    for n in (8, 64):
        cands = rng.normal(0, 8, (b, n, 3)).astype(np.float32)
        pos = rng.normal(0, 3, (b, 3)).astype(np.float32)
        goal = rng.normal(0, 60, (b, 3)).astype(np.float32)
        depth = rng.uniform(0.5, 100, (b, 5, 32, 32)).astype(np.float32)
        args_dev = [jnp.asarray(x) for x in (cands, pos, goal, depth)]
        score_fn = jax.jit(lambda c, p, g, d: scoring.score(c, p, g, d).total)
        t0 = time.perf_counter()
        score_fn(*args_dev).block_until_ready()
        compile_s = time.perf_counter() - t0
        t_jax = timeit(lambda: score_fn(*args_dev).block_until_ready(), args.repeats)
        t_np = timeit(lambda: numpy_score(cands, pos, goal, depth), args.repeats)
        sub = 256  # the loop reference is slow: time 256 decisions and scale per candidate
        t_loop = timeit(lambda: loop_reference(cands[:sub], pos[:sub], goal[:sub], depth[:sub]), 1) * b / sub
        np.testing.assert_allclose(loop_reference(cands[:8], pos[:8], goal[:8], depth[:8]),
                                   numpy_score(cands[:8], pos[:8], goal[:8], depth[:8]), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(score_fn(*args_dev)), numpy_score(cands, pos, goal, depth),
                                   rtol=1e-4, atol=1e-4)
        # Corridor safety (candidate-conditioned) on the same inputs, for scale.
        cam_pos, cam_mat = jax.vmap(depth_lib.camera_frames)(args_dev[1], jnp.zeros(b))
        corr = jax.jit(lambda c, p, g, d, cp, cm: scoring.score(c, p, g, d, safety="corridor", cam_pos=cp,
                                                                  cam_mat=cm).total)
        t_corr = timeit(lambda: corr(*args_dev, cam_pos, cam_mat).block_until_ready(), args.repeats)
        row = {"N": n, "B": b, "candidates": n * b, "jax_s": t_jax, "numpy_s": t_np,
               "jax_candidates_per_s": n * b / t_jax, "numpy_candidates_per_s": n * b / t_np,
               "speedup_vs_numpy": t_np / t_jax, "jax_compile_s": compile_s,
               "loop_reference_s": t_loop, "loop_reference_candidates_per_s": n * b / t_loop,
               "speedup_vs_loop_reference": t_loop / t_jax,
               "corridor_s": t_corr, "corridor_candidates_per_s": n * b / t_corr}
        rows.append(row)
        print(f"N={n:3d} B={b}: JAX {n * b / t_jax / 1e6:7.2f} M cand/s  NumPy {n * b / t_np / 1e6:6.2f} M cand/s "
              f"(JAX {t_np / t_jax:4.1f}x)  loop reference {n * b / t_loop / 1e6:6.3f} M cand/s "
              f"(JAX {t_loop / t_jax:4.0f}x)  corridor {n * b / t_corr / 1e6:6.2f} M cand/s  compile {compile_s:.2f} s")

    # Pipeline decisions per second: surrogate VLM, Par 3 Ser 2, paper score, 32^2 views, B episodes.
    config = pipeline.PipelineConfig(p_max=3, s_max=2)
    vlm = proposers.SurrogateVLM(perception="range")
    pos = jnp.asarray(rng.normal(0, 30, (b, 3)) + np.array([0, 0, 20]), jnp.float32)
    cam_pos, cam_mat = jax.vmap(depth_lib.camera_frames)(pos, jnp.zeros(b))
    obs = proposers.Observation(position=pos, yaw=jnp.zeros(b), depth=jnp.asarray(
        rng.uniform(1, 100, (b, 5, 32, 32)), jnp.float32), cam_pos=cam_pos, cam_mat=cam_mat,
        fovy=jnp.full(b, 90.0), step=jnp.zeros(b, jnp.int32), hint=jnp.zeros(b, jnp.int32),
        bearing=jnp.tile(jnp.array([1.0, 0, 0]), (b, 1)))
    info = proposers.EpisodeInfo(target=pos + 30.0, distractors=pos[:, None, :] + 25.0,
                                 distractor_valid=jnp.ones((b, 1), bool))

    @jax.jit
    def decide(keys, obs, info):
        return jax.vmap(lambda k, o, i: pipeline.explore_refine_select(
            k, o, i, i.target, vlm, proposers.SurrogateParams(), pipeline.ScoreParams(), 3, 2, config))(keys, obs, info)

    keys = jax.random.split(jax.random.PRNGKey(0), b)
    t_dec = timeit(lambda: jax.block_until_ready(decide(keys, obs, info)), args.repeats)
    print(f"pipeline (surrogate, Par 3, Ser 2, B={b}): {b / t_dec:,.0f} decisions/s ({t_dec * 1e3:.1f} ms per batch)")
    out = {"scorer": rows, "pipeline": {"B": b, "par": 3, "ser": 2, "seconds_per_batch": t_dec,
                                        "decisions_per_s": b / t_dec},
           "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "jax": jax.__version__,
                       "numpy": np.__version__},
           "command": "python benchmarks/bench_scorer.py", "repeats": args.repeats}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
