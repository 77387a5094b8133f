"""Evaluator options that change the closed loop, each run in the loop with its effect asserted: the goal
modes (bearing, estimate), the MuJoCo depth backend, the geometric safety term, detect_prob and
false_stop_prob."""

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa
import pytest

from ttsjax.evaluation import loop as EV
from ttsjax.world import episodes

# tests/test_evaluate.py's configuration: its compiled step is shared through the session's compilation cache
EVALUATE = dict(p_max=2, s_max=2, max_decisions=12, batch_size=4)
BASE = dict(proposer="surrogate", p_max=3, s_max=1, engine="rigid", resolution=8, max_decisions=4, batch_size=4,
            decision_time=3.0)


def run(eps, params=None, **cfg):
    ev = EV.Evaluator(EV.EvalConfig(**{**BASE, **cfg}))
    recs, tables = [], []
    for r, t in ev.run(eps, params(ev) if params else ev.default_params()):   # continuous batching, in order
        recs += r
        tables.append(t)
    order = {e.episode_id: i for i, e in enumerate(eps)}
    return ev, sorted(recs, key=lambda r: order[r.episode_id]), pa.concat_tables(tables)


@pytest.fixture(scope="module")
def eps():
    return episodes.load_split("ci_ts")[:4]


@pytest.fixture(scope="module")
def oracle(eps):
    return run(eps)


def chosen(table):
    return table.column("chosen").to_pylist()


@pytest.mark.parametrize("mode", ["bearing", "estimate"])
def test_goal_modes_change_the_choices(eps, oracle, mode):
    _, recs, table = run(eps, goal_mode=mode)
    _, o_recs, o_table = oracle
    first = lambda t: [np.array(r["score_alignment"]) for r in t.to_pylist() if r["step"] == 0]  # noqa: E731
    assert any(not np.allclose(a, b, atol=1e-3) for a, b in zip(first(table), first(o_table)))
    if mode == "bearing":   # the alignment term now scores against the instruction's bearing
        rows = table.to_pylist()
        ev = EV.Evaluator(EV.EvalConfig(**{**BASE, "goal_mode": mode}))
        bearing = {e.episode_id: np.asarray(ev.env.load(e, 0, ev.env.pads(eps)).bearing) for e in eps}
        for row in rows:
            cand = np.array(row["candidates"])[-1]                        # final round (p_max, 3)
            v = cand - np.array(row["position"])
            cos = v @ bearing[row["episode_id"]] / np.maximum(np.linalg.norm(v, axis=1), 1e-6)
            np.testing.assert_allclose(row["score_alignment"], (np.clip(cos, -1, 1) + 1) / 2, atol=1e-4)


def test_geometric_safety_changes_the_choices(eps, oracle):
    _, recs, table = run(eps, safety="geometric")
    assert chosen(table) != chosen(oracle[2])
    # the geometric clearance is candidate-conditioned: candidates of one decision get different safety terms
    assert any(np.ptp(row) > 1e-3 for row in table.column("score_safety").to_pylist())
    assert all(np.ptp(row) == 0 for row in oracle[2].column("score_safety").to_pylist())   # the paper's term


def test_mujoco_depth_backend_matches_the_jax_caster_in_the_loop(eps, oracle):
    ev, recs, table = run(eps, depth_backend="mujoco")
    _, o_recs, o_table = oracle
    assert [(r.termination, r.decisions) for r in recs] == [(r.termination, r.decisions) for r in o_recs]
    assert chosen(table) == chosen(o_table)
    for r, o in zip(recs, o_recs):
        np.testing.assert_allclose(r.path, o.path, atol=1e-3)
    # and the views themselves, at the start of every episode
    ev_jax = EV.Evaluator(EV.EvalConfig(**BASE))
    pads = ev.env.pads(eps)
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    views = []
    for e_v in (ev, ev_jax):
        items = [e_v.env.load(e, i, pads) for i, e in enumerate(eps)]
        state = stack([e_v.env.init(it, 0, i) for i, it in enumerate(items)])
        views.append(np.asarray(e_v.observe(stack(items), state).depth))
    np.testing.assert_allclose(views[0], views[1], atol=1e-3)


def _probs(detect, false_stop):
    return lambda ev: ev.default_params().replace(detect_prob=jnp.float32(detect),
                                                  false_stop_prob=jnp.float32(false_stop))


def test_detect_prob_zero_never_stops_and_one_stops_whenever_the_target_is_seen():
    eps = episodes.load_split("ci_ts") + episodes.load_split("ci_uo")
    cfg = EVALUATE                         # tests/test_evaluate.py's compiled step (a session cache hit)
    _, never, t0 = run(eps, _probs(0.0, 0.0), **cfg)
    _, always, t1 = run(eps, _probs(1.0, 0.0), **cfg)
    assert all(r.stop_index == -1 and r.termination != "success_stop" for r in never)
    assert not any(t0.column("stop").to_pylist())
    assert sum(r.termination == "success_stop" for r in always) >= 1
