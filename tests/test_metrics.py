"""Metric kernels against a loop-based reference, hand-built trajectories, and the bootstrap aggregation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsjax.evaluation import metrics as M

R = 20.0


def rec(path, waypoints, target, ref_path, ref_len=None, stop_index=-1, stop_position=None, collision=False,
        termination="max_steps", tokens=0, decisions=None, split="TS", difficulty="easy", eid="e"):
    path = np.asarray(path, float)
    waypoints = np.asarray(waypoints, float).reshape(-1, 3)
    ref_path = np.asarray(ref_path, float)
    if ref_len is None:
        ref_len = float(np.sum(np.linalg.norm(np.diff(ref_path, axis=0), axis=1)))
    return M.EpisodeRecord(
        episode_id=eid, split=split, difficulty=difficulty, target=target, reference_path=ref_path,
        reference_length=ref_len, path=path, waypoints=waypoints, stop_index=stop_index,
        stop_position=np.full(3, np.nan) if stop_position is None else stop_position, collision=collision,
        termination=termination, tokens=tokens, decisions=len(waypoints) if decisions is None else decisions)


# ---- an independent, loop-based reference -------------------------------------------------------------

def dist(a, b):
    return math.sqrt(sum((float(x) - float(y)) ** 2 for x, y in zip(a, b, strict=True)))


def reference(r):
    stopped = r.stop_index >= 0
    d_stop = dist(r.stop_position, r.target) if stopped else None
    success = stopped and d_stop <= R and not r.collision
    oracle = success
    for w in r.waypoints:
        if dist(w, r.target) <= R:
            oracle = True
    flown = 0.0
    for i in range(len(r.path) - 1):
        flown += dist(r.path[i], r.path[i + 1])

    def spl_with(length):
        if not success or length <= 0:
            return 0.0
        return max(0.0, length / max(length, flown))

    out = {
        "SR": float(success),
        "OSR": float(oracle),
        "NE": dist(r.path[-1], r.reference_path[-1]),
        "NE_target": dist(r.path[-1], r.target),
        "SPL": spl_with(r.reference_length - R),
        "SPL_shortest": spl_with(dist(r.path[0], r.target)),
        "collision": float(r.collision),
        "stopped_early": float(stopped and d_stop > R),
        "path_length": flown,
        "tokens": float(r.tokens),
        "decisions": float(r.decisions),
    }
    for t in M.TERMINATIONS:
        out[f"term_{t}"] = float(r.termination == t)
    # the primary failure cause, first that applies (metrics.py docstring)
    near_waypoint = any(dist(w, r.target) <= R for w in r.waypoints)
    if success:
        cause = "success"
    elif stopped and d_stop > R:
        cause = "false_stop"
    elif near_waypoint and not stopped:
        cause = "missed_stop"
    elif r.termination in ("collision", "stuck", "no_progress"):
        cause = r.termination
    else:
        cause = "max_steps"
    for c in M.CAUSES:
        out[f"cause_{c}"] = float(cause == c)
    return out, d_stop


def random_records(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        t = int(rng.integers(1, 40))
        start = rng.uniform(-50, 50, 3) * [1, 1, 0]
        path = start + np.cumsum(np.vstack([np.zeros(3), rng.normal(0, 6, (t - 1, 3))]), axis=0)
        d = int(rng.integers(0, t + 1))
        waypoints = path[1 : d + 1] + rng.normal(0, 2, (min(d, t - 1), 3))
        target = path[int(rng.integers(0, t))] + rng.normal(0, 15, 3)
        ref = np.vstack([path[0], rng.uniform(-80, 80, (int(rng.integers(1, 5)), 3))])
        ref_len = float(rng.choice([rng.uniform(0, 30), rng.uniform(30, 400)]))
        stop_index = int(rng.integers(0, max(1, len(waypoints)))) if rng.random() < 0.6 else -1
        stop_position = path[int(rng.integers(0, t))] if stop_index >= 0 else None
        collision = bool(rng.random() < 0.2)
        term = "collision" if collision else str(rng.choice(M.TERMINATIONS))
        out.append(rec(path, waypoints, target, ref, ref_len, stop_index, stop_position, collision, term,
                       tokens=int(rng.integers(0, 5000)), decisions=len(waypoints),
                       split=str(rng.choice(["TS", "UO"])), difficulty=str(rng.choice(["easy", "hard"])),
                       eid=f"ep{i}"))
    return out


RECORDS = random_records(200)


def test_kernels_match_reference():
    names = [n for n in M.METRICS if n not in ("stop_distance", "tokens_per_decision")]
    got = M.per_episode(RECORDS, names)
    refs = [reference(r) for r in RECORDS]
    assert 10 < sum(r["SR"] for r, _ in refs) < 190  # the random set exercises both branches
    assert sum(r["stopped_early"] for r, _ in refs) > 10
    for name in names:
        value, valid = got[name]
        assert valid.all(), name
        np.testing.assert_allclose(value, [r[name] for r, _ in refs], rtol=1e-12, atol=1e-9, err_msg=name)
    value, valid = M.per_episode(RECORDS, ["stop_distance"])["stop_distance"]
    np.testing.assert_array_equal(valid, [d is not None for _, d in refs])
    np.testing.assert_allclose(value[valid], [d for _, d in refs if d is not None])


def test_kernels_under_jit_match_numpy():
    batch = M.stack_records(RECORDS, pad_path_to=64, pad_waypoints_to=64)
    jbatch = jax.tree_util.tree_map(jnp.asarray, batch)
    for name in M.DEFAULT_METRICS:
        v_np, m_np = M.METRICS[name](batch)
        v_j, m_j = jax.jit(M.METRICS[name])(jbatch)
        np.testing.assert_allclose(np.asarray(v_j), v_np, rtol=1e-4, atol=1e-3, err_msg=name)
        np.testing.assert_array_equal(np.asarray(m_j), m_np)


def test_compute_metrics_matches_reference_means():
    result = M.compute_metrics(RECORDS, bootstrap=200, seed=1)
    refs = [reference(r)[0] for r in RECORDS]
    for key in ("all", "TS", "UO/hard"):
        sel = [i for i, r in enumerate(RECORDS)
               if key == "all" or key in (r.split, f"{r.split}/{r.difficulty}")]
        assert result[key]["n"] == len(sel)
        for name in M.DEFAULT_METRICS:
            expect = np.mean([refs[i][name] for i in sel]) * M.METRICS[name].scale
            assert result[key][name] == pytest.approx(expect), (key, name)
            assert result[key][f"{name}_n"] == len(sel)
    assert set(result) == {"all", "TS", "UO", "TS/easy", "TS/hard", "UO/easy", "UO/hard"}


# ---- hand-built trajectories --------------------------------------------------------------------------

TARGET = (100.0, 0.0, 5.0)
REF = [(0, 0, 0), (100, 0, 0)]  # reference_length 100 m, ends at (100, 0, 0)


def one(r, name):
    return float(M.per_episode([r], [name])[name][0][0])


def test_clean_success():
    path = [(0, 0, 0), (0, 0, 10), (40, 0, 10), (85, 0, 10)]  # flown 10 + 40 + 45 = 95 m
    r = rec(path, path[1:], TARGET, REF, stop_index=2, stop_position=path[-1], termination="success_stop")
    assert one(r, "SR") == 1 and one(r, "OSR") == 1 and one(r, "stopped_early") == 0
    assert one(r, "SPL") == pytest.approx(80 / 95)  # L = 100 - 20
    assert one(r, "NE") == pytest.approx(math.hypot(15, 10))
    assert one(r, "NE_target") == pytest.approx(math.hypot(15, 5))
    # straight start->target is 100.1 m > 95 m flown (the stop is 15.8 m short of the target): clipped to 1
    assert one(r, "SPL_shortest") == 1.0
    detour = [(0, 0, 0), (0, 0, 10), (40, 0, 10), (40, 20, 10), (85, 0, 10)]
    flown = sum(math.dist(a, b) for a, b in zip(detour[:-1], detour[1:], strict=True))  # 70 + 49.24 m
    longer = rec(detour, detour[1:], TARGET, REF, stop_index=3, stop_position=detour[-1],
                 termination="success_stop")
    assert one(longer, "SPL_shortest") == pytest.approx(math.dist((0, 0, 0), TARGET) / flown)
    assert one(longer, "SPL") == pytest.approx(80 / flown)


def test_far_stop_then_entering_the_window_is_not_a_success():
    path = [(0, 0, 5), (40, 0, 5), (90, 0, 5)]
    r = rec(path, path[1:], TARGET, REF, stop_index=0, stop_position=(40, 0, 5), termination="no_progress")
    assert one(r, "SR") == 0 and one(r, "OSR") == 1 and one(r, "stopped_early") == 1
    assert one(r, "SPL") == 0


def test_collision_is_a_failure_even_next_to_the_target():
    path = [(0, 0, 5), (50, 0, 5)]
    r = rec(path, path[1:], TARGET, REF, collision=True, termination="collision")
    assert one(r, "SR") == 0 and one(r, "collision") == 1 and one(r, "OSR") == 0
    near = rec([(0, 0, 5), (95, 0, 5)], [(95, 0, 5)], TARGET, REF, stop_index=0, stop_position=(95, 0, 5),
               collision=True, termination="collision")
    assert one(near, "SR") == 0 and one(near, "OSR") == 1 and one(near, "SPL") == 0


def test_timeout_that_passed_the_target():
    path = [(0, 0, 5), (50, 0, 5), (100, 0, 8), (150, 0, 5), (200, 0, 5)]
    r = rec(path, path[1:], TARGET, REF, termination="max_steps")
    assert one(r, "SR") == 0 and one(r, "OSR") == 1 and one(r, "SPL") == 0
    assert one(r, "NE") == pytest.approx(math.hypot(100, 5))
    # OSR counts commanded waypoints only: a dense path through the target with waypoints 30 m away is not
    dense = np.stack([np.linspace(0, 200, 41), np.zeros(41), np.full(41, 5.0)], axis=1)
    r2 = rec(dense, [(70, 0, 5), (130, 0, 5)], TARGET, REF, termination="max_steps")
    assert one(r2, "OSR") == 0


def test_spl_clipped_when_flown_shorter_than_allowance_and_guarded():
    path = [(0, 0, 5), (90, 0, 5)]  # 90 m < L = 200 - 20
    r = rec(path, path[1:], TARGET, REF, ref_len=200.0, stop_index=0, stop_position=path[-1],
            termination="success_stop")
    assert one(r, "SPL") == 1.0
    short = rec(path, path[1:], TARGET, REF, ref_len=15.0, stop_index=0, stop_position=path[-1],
                termination="success_stop")
    assert one(short, "SPL") == 0.0  # L <= 0: no division, no NaN
    start_only = rec([(0, 0, 0)], np.zeros((0, 3)), TARGET, REF, termination="no_progress", decisions=0)
    assert one(start_only, "path_length") == 0 and one(start_only, "tokens_per_decision") == 0
    assert not M.per_episode([start_only], ["tokens_per_decision"])["tokens_per_decision"][1][0]


# ---- registry and bootstrap ---------------------------------------------------------------------------

def test_unknown_metric_lists_valid_names():
    with pytest.raises(KeyError, match="SR"):
        M.compute_metrics(RECORDS[:3], names=("SR", "nope"))


def test_bad_record_rejected():
    with pytest.raises(ValueError, match="termination"):
        rec([(0, 0, 0)], np.zeros((0, 3)), TARGET, REF, termination="far_stop")


def test_bootstrap_contains_mean_narrows_and_is_deterministic():
    small, large = random_records(40, seed=3), random_records(1500, seed=4)
    a = M.compute_metrics(small, names=("SR", "NE"), bootstrap=500, seed=0)["all"]
    b = M.compute_metrics(large, names=("SR", "NE"), bootstrap=500, seed=0)["all"]
    for res in (a, b):
        for name in ("SR", "NE"):
            lo, hi = res[f"{name}_ci"]
            assert lo <= res[name] <= hi
    for name in ("SR", "NE"):
        assert np.diff(b[f"{name}_ci"])[0] < np.diff(a[f"{name}_ci"])[0]
    assert M.compute_metrics(small, bootstrap=300, seed=7) == M.compute_metrics(small, bootstrap=300, seed=7)
    assert M.compute_metrics(small, bootstrap=300, seed=7) != M.compute_metrics(small, bootstrap=300, seed=8)
    shuffled = [small[i] for i in np.random.default_rng(5).permutation(len(small))]
    assert M.compute_metrics(shuffled, bootstrap=300, seed=7) == M.compute_metrics(small, bootstrap=300, seed=7)


def test_masked_metric_mean_and_count():
    res = M.compute_metrics(RECORDS, names=("stop_distance",), bootstrap=100)["all"]
    ds = [d for _, d in map(reference, RECORDS) if d is not None]
    assert res["stop_distance_n"] == len(ds) and res["stop_distance"] == pytest.approx(np.mean(ds))
    lo, hi = res["stop_distance_ci"]
    assert lo <= res["stop_distance"] <= hi
