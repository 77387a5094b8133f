"""Metrics against references that do not share code with `ttsjax.evaluation.metrics`: the bootstrap interval
against the normal approximation of a known Bernoulli sample, the masked mean against NumPy, and closed-loop
episodes (collisions, no progress, step limits, false stops, successes with SPL < 1) replayed through a plain
transcription of the termination rules and the baseline's metric definitions."""

import dataclasses
import math

import numpy as np
import pytest

from ttsjax.evaluation import loop as EV
from ttsjax.evaluation import metrics as M
from ttsjax.evaluation import protocol
from ttsjax.evaluation import results as R
from ttsjax.world import episodes


def test_bootstrap_interval_is_the_95_percent_one():
    """n = 400 Bernoulli values with exactly 120 ones: the normal approximation of the 95 % interval of the
    mean is p +- 1.96 sqrt(p (1 - p) / n) = 30 % +- 4.49 %; a percentile bootstrap agrees within a few
    percent of the width (a 68 % interval would be half as wide, a 99 % one 1.3 times)."""
    n, ones = 400, 120
    v = np.zeros(n)
    v[np.random.default_rng(0).permutation(n)[:ones]] = 1.0
    out = M.aggregate({"SR": (v, np.ones(n, bool))}, np.arange(n), "all", bootstrap=4000, seed=3)
    p = ones / n
    half = 100 * 1.96 * np.sqrt(p * (1 - p) / n)
    lo, hi = out["SR_ci"]
    assert out["SR"] == pytest.approx(100 * p)
    assert hi - lo == pytest.approx(2 * half, rel=0.08)
    assert lo == pytest.approx(100 * p - half, abs=0.6) and hi == pytest.approx(100 * p + half, abs=0.6)


def test_masked_mean_and_counts_follow_the_validity_mask():
    rng = np.random.default_rng(1)
    v, ok = rng.normal(size=50), rng.random(50) < 0.6
    v_bad = np.where(ok, v, 1e6)                          # values outside the mask must not count
    out = M.aggregate({"tokens_per_decision": (v_bad, ok)}, np.arange(50), "all", bootstrap=200, seed=0)
    assert out["tokens_per_decision"] == pytest.approx(v[ok].mean())
    assert out["tokens_per_decision_n"] == int(ok.sum()) and out["n"] == 50
    lo, hi = out["tokens_per_decision_ci"]
    assert lo < v[ok].mean() < hi < 10


# ---- closed loop against a plain replay -------------------------------------------------------------------

WINDOW = 3


def replay(record, stops, start_distance, max_decisions):
    """The termination rules written out for one logged episode: (termination, stop_index, decisions).
    stops[k]: the detector stopped at decision k. The UAV's distance to the target is logged once per decision."""
    dist = [start_distance] + [float(np.linalg.norm(p - record.target)) for p in record.path[1:]]
    first_stop = -1
    for k in range(1, len(dist)):
        step = k                                     # decisions taken so far
        if record.collision and k == len(dist) - 1:
            return "collision", first_stop, step
        if stops[k - 1] and first_stop < 0:
            first_stop = k - 1
            if np.linalg.norm(record.path[k] - record.target) <= 20.0:
                return "success_stop", first_stop, step
        if step >= WINDOW and dist[k] >= dist[k - WINDOW]:
            return "no_progress", first_stop, step
        if step >= max_decisions:
            return "max_steps", first_stop, step
    raise AssertionError(f"{record.episode_id}: the log ends while the episode is running")


def plain_metrics(r):
    """success, oracle success, NE, SPL of one record (the baseline's definitions, NumPy only)."""
    success = r.stop_index >= 0 and np.linalg.norm(r.stop_position - r.target) <= 20.0 and not r.collision
    oracle = success or bool(np.any(np.linalg.norm(r.waypoints - r.target, axis=1) <= 20.0))
    ne = np.linalg.norm(r.path[-1] - r.reference_path[-1])
    flown = np.sum(np.linalg.norm(np.diff(r.path, axis=0), axis=1))
    L = r.reference_length - 20.0
    spl = max(0.0, L / max(L, flown)) if success and L > 0 else 0.0
    return success, oracle, ne, spl


def with_lures(ep):
    """The episode with its look-alikes moved onto the ground 4, 8, 12, 16 m ahead of the start (in view)."""
    ahead = np.array([math.cos(ep.start_yaw), math.sin(ep.start_yaw)])
    lures = [dataclasses.replace(ep.distractors[0], pos=np.array([*(np.asarray(ep.start_pos)[:2] + d * ahead), 0.0]))
             for d in (4.0, 8.0, 12.0, 16.0)]
    return dataclasses.replace(ep, distractors=lures)


@pytest.fixture(scope="module")
def mixed_run():
    """ci_ts and ci_uo (a quarter of them with look-alikes in view at the start) under settings that give
    collisions, no progress, step limits and false stops: a false stop is taken whenever a look-alike is
    seen, targets are recognised half the time, a short window and step limit."""
    cfg = EV.EvalConfig(proposer="surrogate", p_max=2, s_max=1, engine="rigid", resolution=8, batch_size=8,
                        decision_time=3.0, max_decisions=8, no_progress_window=WINDOW,
                        **protocol.PROTOCOLS["legacy"]["config"])   # the rules the replay transcribes
    ev = EV.Evaluator(cfg)
    eps = episodes.load_split("ci_ts") + episodes.load_split("ci_uo")
    eps = [with_lures(e) if i % 4 == 1 else e for i, e in enumerate(eps)]
    params = ev.default_params().replace(false_stop_prob=np.float32(1.0), detect_prob=np.float32(0.5))
    recs, table = [], []
    for r, t in ev.run(eps, params):
        recs += r
        table.append(t)
    return cfg, eps, recs, table


def test_closed_loop_endings_match_a_plain_replay_of_the_rules(mixed_run):
    cfg, eps, recs, tables = mixed_run
    stops = {}
    for t in tables:
        for row in t.select(["episode_id", "step", "stop"]).to_pylist():
            stops.setdefault(row["episode_id"], {})[row["step"]] = row["stop"]
    start = {e.episode_id: float(np.linalg.norm(np.asarray(e.start_pos) - e.target_position)) for e in eps}
    seen = set()
    for r in recs:
        s = [stops[r.episode_id][k] for k in range(r.decisions)]
        assert replay(r, s, start[r.episode_id], cfg.max_decisions) == (r.termination, r.stop_index, r.decisions)
        seen.add(r.termination)
    assert {"no_progress", "max_steps", "collision"} <= seen, seen
    # a false stop (far from the target) happened, and the episode flew on after it
    assert any(r.stop_index >= 0 and np.linalg.norm(r.stop_position - r.target) > 20.0
               and r.decisions > r.stop_index + 1 for r in recs)


def test_closed_loop_metrics_match_the_plain_definitions(mixed_run):
    _, _, recs, _ = mixed_run
    table = R.episodes_table(recs).to_pylist()
    for r, row in zip(recs, table):
        success, oracle, ne, spl = plain_metrics(r)
        assert (row["success"], row["oracle_success"]) == (success, oracle), r.episode_id
        assert row["ne"] == pytest.approx(ne, abs=1e-6) and row["spl"] == pytest.approx(spl, abs=1e-9)
    stored = M.compute_metrics(recs, bootstrap=0)["all"]
    plain = np.array([plain_metrics(r) for r in recs], float)
    assert stored["SR"] == pytest.approx(100 * plain[:, 0].mean())
    assert stored["OSR"] == pytest.approx(100 * plain[:, 1].mean())
    assert stored["NE"] == pytest.approx(plain[:, 2].mean(), abs=1e-6)
    assert stored["SPL"] == pytest.approx(100 * plain[:, 3].mean())
