"""The views the stuck rules render after a flight are carried in the loop state and reused by the next observe
(`Environment.carry_views`): they must be the very views a fresh render of that pose gives, a slot that starts
(or is refilled) must render its own, and a loop run must not change with the carry on or off."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa

from ttsjax.evaluation import loop as EV
from ttsjax.evaluation import protocol
from ttsjax.world import episodes

BASELINE = protocol.PROTOCOLS["baseline"]["config"]


def _batch(ev, eps):
    pads = ev.env.pads(eps)
    items = [ev.env.load(e, i, pads) for i, e in enumerate(eps)]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.asarray(np.stack(a)), *xs)  # noqa: E731
    return stack(items), stack([ev.env.init(it, 0, i) for i, it in enumerate(items)])


def test_carried_views_are_a_fresh_render_of_the_pose():
    # the ci episodes, a few decisions: every carried slot's views equal observe's own render, bit for bit.
    # (The rigid engine: an MJX step compiles for minutes cold. Its attitudes are not level, which is where
    # XLA's rounding of the heading by context showed; the ci run under MJX is compared with the code before
    # the carry instead: bit-identical.)
    eps = episodes.load_split("ci_ts") + episodes.load_split("ci_uo")
    ev = EV.Evaluator(EV.EvalConfig(batch_size=len(eps), engine="rigid", resolution=16, **BASELINE))
    assert ev.env.carry_views
    batch, state = _batch(ev, eps)
    assert not np.any(np.asarray(state.depth_ok))                      # nothing carried at the start
    observe = jax.jit(ev.env.observe)
    fresh = observe(batch, state)
    stacked, slots = EV.stack_params([ev.default_params()]), np.zeros(len(eps), np.int32)
    carried_total = 0
    for _ in range(4):
        state = ev.step(batch, state, stacked, slots)[0]
        carried = np.asarray(state.active & state.depth_ok)
        carried_total += int(carried.sum())
        reuse = np.asarray(observe(batch, state).depth)
        fresh = np.asarray(observe(batch, state.replace(depth_ok=jnp.zeros_like(state.depth_ok))).depth)
        live = np.asarray(state.active)
        assert np.array_equal(reuse[live], fresh[live])
        assert np.array_equal(np.asarray(state.depth)[carried], fresh[carried])
    assert carried_total > 20


def test_the_loop_gives_the_same_records_with_and_without_the_carry():
    # 6 episodes through 2 slots: refills put new episodes into slots whose state carried views
    eps = episodes.load_split("ci_ts")[:6]
    cfg = EV.EvalConfig(batch_size=2, engine="rigid", resolution=8, max_decisions=12, **BASELINE)
    runs = []
    for carry in (True, False):
        ev = EV.Evaluator(cfg, share=False)   # its own environment, changed below
        ev.env.carry_views = carry          # before the step is traced: the state then has no carried fields
        records, table = _run_all(ev, eps)
        runs.append(([dataclasses.asdict(r) for r in records], table))
    (rec_a, tab_a), (rec_b, tab_b) = runs
    assert len(rec_a) == len(eps)
    for a, b in zip(rec_a, rec_b):
        for k in a:
            x, y = np.asarray(a[k]), np.asarray(b[k])
            assert np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"), k
    assert tab_a.equals(tab_b)


def _run_all(ev, eps):
    """Every episode through the evaluator's slots: (records in episode order, decisions table)."""
    records, tables = [], []
    for recs, table in ev.run(eps, ev.default_params()):
        records += recs
        tables.append(table)
    order = {e.episode_id: i for i, e in enumerate(eps)}
    records.sort(key=lambda r: order[r.episode_id])
    table = pa.concat_tables(tables)
    return records, table.sort_by([("episode_id", "ascending"), ("step", "ascending")])
