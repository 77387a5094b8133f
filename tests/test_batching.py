"""Continuous batching (`ttsjax.evaluation.batching`): the staged episodes are `env.load`'s arrays, the jitted
init / refill / tail gather are exact, and `batch_slots`' bookkeeping (which item is in which slot, which rows
belong to which episode, the finishing order, the flush chunks, the tail's batch sizes) matches a plain-Python
transcription of the baseline loop, run with a scripted step whose episodes end after known numbers of
decisions. Then the real loop: the tail's smaller batches, a host proposer, and the MuJoCo depth backend
(whose scene table is indexed by slot) give the outcomes of runs without refills or without a tail."""

import dataclasses
from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa
import pytest

from ttsjax.evaluation import batching
from ttsjax.evaluation import loop as EV
from ttsjax.evaluation.env import Environment, StepLog
from ttsjax.policy import registry
from ttsjax.sim.quadrotor import QuadParams
from ttsjax.world import episodes

SMALL = dict(proposer="surrogate", p_max=2, s_max=1, engine="rigid", resolution=8, max_decisions=6,
             decision_time=3.0)
POSITION_BOUND_M = 1e-3   # docs/results.md: a batch shape changes positions by float rounding only


def same_tree(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
        for x, y in zip(la, lb))


@pytest.fixture(scope="module")
def eps():
    return episodes.load_split("ci_ts") + episodes.load_split("ci_uo")


@pytest.fixture(scope="module")
def env():
    config = EV.EvalConfig(**SMALL, batch_size=4)
    return Environment(config, QuadParams(), registry.make_proposer("surrogate"))


# ---- the pieces -----------------------------------------------------------------------------------------

def test_tail_sizes_and_refill_buckets():
    assert batching.tail_sizes(256, "shrink") == (256, 128, 64, 32, 16)
    assert batching.tail_sizes(100, "shrink") == (100, 50, 25)
    assert batching.tail_sizes(64, "shrink") == (64, 32, 16)
    assert batching.tail_sizes(24, "shrink") == (24,)          # the default run (24 episodes): no tail
    assert batching.tail_sizes(256, "full") == (256,)
    with pytest.raises(ValueError, match="tail mode"):
        batching.tail_sizes(8, "half")
    with pytest.raises(ValueError, match="tail mode"):
        EV.EvalConfig(tail="half")
    assert [batching.refill_bucket(n, 256) for n in (0, 1, 2, 3, 5, 16, 17, 64, 65, 256)] == [
        2, 2, 2, 4, 8, 16, 32, 64, 128, 256]
    assert batching.refill_bucket(20, 24) == 24


def test_the_tail_option_is_one_of_the_settings_modes():
    from ttsjax.evaluation.options import OPTIONS
    from ttsjax.evaluation.settings import TAIL_MODES

    assert OPTIONS["tail"].choices == TAIL_MODES and OPTIONS["tail"].default is None
    # unset, the tail compacts with flight chunks (MJX's default, 32) and keeps the full batch without them
    assert (EV.EvalConfig().flight_chunk, EV.EvalConfig().tail) == (32, "compact")
    assert (EV.EvalConfig(engine="rigid").flight_chunk, EV.EvalConfig(engine="rigid").tail) == (0, "full")
    assert EV.EvalConfig(flight_chunk=0).tail == "full" and EV.EvalConfig(flight_chunk=8).tail == "compact"
    assert EV.EvalConfig(flight_chunk=0, tail="shrink").tail == "shrink"


def test_a_staged_episode_is_env_load_without_the_slot(env, eps):
    pads = env.pads(eps)
    for slot, ep in [(0, eps[0]), (3, eps[-1])]:
        staged = batching.stage_episode(env, ep, pads)
        assert all(isinstance(x, np.ndarray) for x in jax.tree.leaves(staged))
        assert same_tree(staged.replace(host_id=np.int32(slot)), jax.device_get(env.load(ep, slot, pads)))


def test_the_staged_start_state_has_the_bits_of_the_eager_hover():
    """Staging builds the episode on the host in NumPy, except its start state: `env.hover_host` (one jitted call)
    must give every split's start poses the bits of `UAVState.hover`'s eager XLA ops. NumPy's float32 cos and
    sin would not: they differ in the last bit for about one start yaw in five (checked here too, so that this
    test still tells the two apart)."""
    from ttsjax.evaluation import env as env_lib
    from ttsjax.sim import flight

    numpy_differs = 0
    for split in ("ts", "uo", "um"):
        for ep in episodes.load_split(split):
            pos, yaw = np.asarray(ep.start_pos, np.float32), np.float32(ep.start_yaw)
            eager = jax.device_get(flight.UAVState.hover(pos, yaw))
            staged = env_lib.hover_host(pos, yaw)
            assert isinstance(staged.qpos, np.ndarray) and same_tree(staged, eager), ep.episode_id
            half = yaw / np.float32(2)
            numpy_differs += np.cos(half) != eager.qpos[3] or np.sin(half) != eager.qpos[6]
    assert numpy_differs > 100


@pytest.mark.parametrize("seed", [0, 7, 2**31 + 5, 2**32 - 1])
def test_jitted_init_equals_the_eager_init(env, eps, seed):
    pads = env.pads(eps)
    rows = [batching.stage_episode(env, e, pads) for e in eps[:3]]
    rng = np.array([0, 5, 1000], np.int32)
    got = jax.device_get(batching.Programs(env).init(batching.stack(rows), rng, seed))
    want = batching.stack([jax.device_get(env.init(jax.tree.map(jnp.asarray, r), seed, int(i)))
                           for r, i in zip(rows, rng)])
    assert same_tree(got, want)


def test_refill_scatters_rows_and_fresh_states_into_the_given_slots_only(env, eps):
    pads = env.pads(eps)
    programs = batching.Programs(env)
    rows = [batching.stage_episode(env, e, pads) for e in eps[:6]]
    batch = batching.stack(rows[:4])
    state = programs.init(batch, np.arange(4, dtype=np.int32), 3)
    state = state.replace(step=state.step + 9)                       # mark the old states
    before_eps, before_state = jax.device_get((batch, state))
    # slots 2 and 0 take episodes 4 and 5 (streams 40, 50); the third row is padding (index 4 = B: dropped)
    slots = np.array([2, 0, 4, 4], np.int32)
    new = batching.stack([rows[4], rows[5], rows[5], rows[5]])
    rng = np.array([40, 50, 0, 0], np.int32)
    eps_out, state_out = jax.device_get(programs.refill(jax.device_put(batch), state, slots, new, rng, seed=3))
    for slot, src, stream in [(2, 4, 40), (0, 5, 50)]:
        assert same_tree(jax.tree.map(lambda a, s=slot: a[s], eps_out), rows[src])
        want = jax.device_get(env.init(jax.tree.map(jnp.asarray, rows[src]), 3, stream))
        assert same_tree(jax.tree.map(lambda a, s=slot: a[s], state_out), want)
    row = lambda tree, s: jax.tree.map(lambda a: a[s], tree)  # noqa: E731
    for slot in (1, 3):
        assert same_tree(row(eps_out, slot), row(before_eps, slot))
        assert same_tree(row(state_out, slot), row(before_state, slot))
    cleared = jax.device_get(programs.clear(jax.device_put(before_eps), np.array([False, True, False, True])))
    assert cleared.real.tolist() == [True, False, True, False]


def test_the_log_ring_keeps_the_rows_of_live_episodes_while_it_grows():
    ring = batching.LogRing(width=3, capacity=4)
    written = {}
    for t in range(23):
        log = {"x": np.arange(3, dtype=np.float32) + 10 * t, "y": np.full((3, 2), t, np.int64)}
        if t >= 15:                                  # a batch of 2 after a tail move
            log = {k: v[:2] for k, v in log.items()}
        ring.write(t, log, oldest=0 if t < 12 else 5)   # the oldest live episode started at 0, then at 5
        written[t] = log
        keep = range(0 if t < 12 else 5, t + 1)
        t_idx = np.array([list(keep)])
        s_idx = np.ones_like(t_idx)
        got = ring.gather(t_idx, s_idx)
        assert got["x"][0].tolist() == [written[u]["x"][1] for u in keep]
        assert got["y"][0].tolist() == [written[u]["y"][1].tolist() for u in keep]
    assert ring.capacity >= 18


# ---- batch_slots against a plain-Python transcription of the baseline loop, with a scripted step -----------

def reference_loop(items, lengths, b_full, flush_every, sizes):
    """The baseline's continuous batching, written plainly: slots take queue items in order (lowest slot
    first); an item ends after lengths[j] decisions; once the queue is empty the live items move, in slot
    order, into the smallest of `sizes` that holds them. Returns (finishing order, flush chunks, decisions
    per batch size, on_decision calls)."""
    queue = deque(range(len(items)))
    slots = [queue.popleft() if queue else None for _ in range(b_full)]
    age = dict.fromkeys(range(len(items)), 0)
    order, chunks, per_size, calls, pending, t = [], [], {}, [], [], 0
    while any(j is not None for j in slots):
        per_size[len(slots)] = per_size.get(len(slots), 0) + 1
        for j in slots:
            if j is not None:
                age[j] += 1
        for s, j in enumerate(slots):
            if j is not None and age[j] >= lengths[j]:
                order.append(j)
                pending.append(j)
                slots[s] = queue.popleft() if queue else None
        live = [j for j in slots if j is not None]
        if not queue and live:
            target = min(x for x in sizes if x >= len(live))
            if target < len(slots):
                slots = live + [None] * (target - len(live))
        t += 1
        calls.append((t, len(live), len(order)))
        if len(pending) >= flush_every or (pending and not live):
            chunks.append(pending)
            pending = []
    return order, chunks, per_size, calls


def scripted_step(lengths):
    """A stand-in for the decision step: an episode ends (max_steps) after lengths[item] decisions; the log
    carries (item, decision index in the episode, slot configuration) and the slot's target."""

    def step(eps, state, slot_config, slot_items):
        ids = np.asarray(slot_items)
        length = jnp.asarray([lengths[j] if j >= 0 else 1 for j in ids])
        n = state.step + state.active.astype(jnp.int32)
        ended = state.active & (n >= length)
        new = state.replace(step=n, active=state.active & ~ended,
                            termination=jnp.where(ended, 3, state.termination))
        tag = jnp.stack([jnp.asarray(ids, jnp.float32), state.step.astype(jnp.float32),
                         jnp.asarray(slot_config, jnp.float32)], -1)
        return new, StepLog(active=state.active, position=tag, decision=None, end_position=eps.target,
                            stop=jnp.zeros(len(ids), bool))

    return step


@pytest.mark.parametrize("b_full, tail, tail_min, flush_every, n_items", [
    (4, "full", 16, 3, 11),
    (4, "shrink", 1, 3, 11),      # sizes 4, 2, 1
    (8, "shrink", 2, 4, 13),      # sizes 8, 4, 2
    (8, "shrink", 2, 50, 5),      # fewer items than slots: padding slots, one flush at the end
    (8, "compact", 2, 4, 13),     # sizes 8, 4, 2 in chunks of 2: the order and the decisions of "full"
    (8, "compact", 2, 4, 8),      # the move swaps slots that then end together (lengths set below)
])
def test_batch_slots_matches_the_plain_loop(monkeypatch, eps, b_full, tail, tail_min, flush_every, n_items):
    monkeypatch.setattr(batching, "TAIL_MIN", tail_min)
    config = EV.EvalConfig(**SMALL, batch_size=b_full, flight_chunk=2 if tail == "compact" else 0)
    env = Environment(config, QuadParams(), registry.make_proposer("surrogate"))
    rs = np.random.default_rng(b_full + n_items)
    items = [(int(rs.integers(len(eps))), int(rs.integers(3)), 100 + j) for j in range(n_items)]
    lengths = [int(x) for x in rs.integers(1, 9, n_items)]
    lengths[1] = 45                                   # outlives the log ring's first capacity (32)
    if tail == "compact" and n_items == 8:
        # after decision 1 slots 1, 2, 5, 6 live (lanes 1, 0, 1, 0) move to 1, 0, 3, 2 of a batch of 4; 1 and 2,
        # then 5 and 6, end together: reported in the order of their slots before the move
        lengths = [1, 3, 3, 1, 1, 5, 5, 1]
    calls = []
    stats = {}
    chunks = list(batching.batch_slots(env, batching.Programs(env), scripted_step(lengths), eps, items, 0,
                                       env.pads(eps), tail=tail, flush_every=flush_every,
                                       on_decision=lambda *a: calls.append(a), stats=stats))
    order, want_chunks, per_size, want_calls = reference_loop(
        items, lengths, b_full, flush_every, batching.tail_sizes(b_full, "full" if tail == "compact" else tail))
    assert [[f.item for f in c] for c in chunks] == want_chunks
    assert [f.item for c in chunks for f in c] == order
    assert calls == want_calls
    assert stats["decisions"] == len(want_calls)
    if tail == "compact":                             # the moves change the batch sizes only
        assert sum(stats["batch_sizes"].values()) == len(want_calls) and len(stats["batch_sizes"]) > 1
    else:
        assert stats["batch_sizes"] == per_size
    if tail == "shrink":
        assert len(per_size) > 1                      # the tail did move to a smaller batch
    for f in (f for c in chunks for f in c):
        k, c, _ = items[f.item]
        tag = np.asarray(f.logs.position)
        assert tag[:, 0].tolist() == [f.item] * lengths[f.item]           # its own rows, all of them,
        assert tag[:, 1].tolist() == list(range(lengths[f.item]))         # in order, from a fresh state,
        assert tag[:, 2].tolist() == [c] * lengths[f.item]                # with its configuration,
        np.testing.assert_array_equal(f.logs.end_position,                # in its episode
                                      np.broadcast_to(np.float32(eps[k].target_position), (lengths[f.item], 3)))
        assert int(f.final.termination) == 3 and int(f.final.step) == lengths[f.item]
        assert f.final.uav is None and f.final.key is None               # the slice, not the whole state


# ---- the real loop ----------------------------------------------------------------------------------------

def outcomes(ev, eps, params=None):
    recs, tables = [], []
    for r, t in ev.run(eps, params or ev.default_params()):
        recs += r
        tables.append(t)
    table = pa.concat_tables(tables)
    chosen = {}
    for row in table.select(["episode_id", "step", "chosen"]).to_pylist():
        chosen.setdefault(row["episode_id"], []).append((row["step"], row["chosen"]))
    return {r.episode_id: ((r.termination, r.collision, r.decisions, r.stop_index, tuple(sorted(chosen[r.episode_id]))),
                           r.path) for r in recs}, [r.episode_id for r in recs]


def assert_same_outcomes(a, b):
    assert sorted(a) == sorted(b)
    assert {k: v[0] for k, v in a.items()} == {k: v[0] for k, v in b.items()}
    assert max(np.max(np.abs(a[k][1] - b[k][1])) for k in a) <= POSITION_BOUND_M


# The configurations of tests/test_evaluate.py, test_vlm_proposer.py and test_options_in_loop.py (same static
# settings and pads): in one test session their compiled programs are shared through the compilation cache.
EVALUATE = dict(proposer="surrogate", p_max=2, s_max=2, engine="rigid", resolution=8, max_decisions=12,
                decision_time=3.0)
HOST = dict(p_max=2, s_max=2, engine="rigid", resolution=8, max_decisions=3)
IN_LOOP = dict(proposer="surrogate", p_max=3, s_max=1, engine="rigid", resolution=8, max_decisions=4,
               decision_time=3.0)


def test_the_shrinking_tail_keeps_outcomes_and_order(monkeypatch):
    monkeypatch.setattr(batching, "TAIL_MIN", 1)
    monkeypatch.setattr(batching, "TAIL_FACTOR", 4)              # batch 4: sizes 4, 1 (1: test_batch_invariance's)
    eps = episodes.load_split("ci_ts")
    full = EV.Evaluator(EV.EvalConfig(**EVALUATE, batch_size=4))
    shrink = EV.Evaluator(EV.EvalConfig(**EVALUATE, batch_size=4, tail="shrink"))
    a, order_a = outcomes(full, eps)
    b, order_b = outcomes(shrink, eps)
    assert_same_outcomes(a, b)
    assert order_a == order_b                                   # episodes end, and are reported, in one order
    assert set(shrink.stats["batch_sizes"]) == {4, 1} and set(full.stats["batch_sizes"]) == {4}
    assert full.stats["decisions"] == shrink.stats["decisions"]


class ScriptedHost:
    """A host proposer whose candidates depend on the episode id and the position it is asked about (a wrong
    episode in a slot changes them): n candidates 4 + i metres away, mostly upwards (clear of obstacles), a
    little towards the instruction's bearing turned by an angle of the id; straight down for the ids in `down`
    (they crash at once)."""

    name, jax_native = "scripted", False

    def __init__(self, down=()):
        self.calls, self.down, self.seen = 0, set(down), []

    def _cands(self, obs, n):
        turn = np.array([(sum(map(ord, i)) % 7) * 0.2 for i in obs["episode_id"]])
        c, s = np.cos(turn), np.sin(turn)
        bx, by = obs["bearing"][:, 0], obs["bearing"][:, 1]
        d = np.stack([0.3 * (c * bx - s * by), 0.3 * (s * bx + c * by), np.ones_like(bx)], -1)
        d[[i in self.down for i in obs["episode_id"]]] = (0.0, 0.0, -1.0)
        steps = 4.0 + np.arange(n)
        return (obs["position"][:, None] + steps[None, :, None] * d[:, None]).astype(np.float32)

    def propose_batch(self, obs, n):
        self.calls += 1
        self.seen.append((list(obs["episode_id"]), np.array(obs["position"])))
        return self._cands(obs, n), np.ones((len(obs["episode_id"]), n), np.int32)

    def refine_batch(self, obs, cands, r):
        return cands, np.ones(cands.shape[:2], np.int32)


def test_a_host_proposer_sees_each_slot_s_episode_through_refills_and_the_tail(monkeypatch):
    """Every (episode id, position) the host proposer is shown is that episode's position at that decision
    (its record's path), through refills and the tail's move to a smaller batch."""
    monkeypatch.setattr(batching, "TAIL_MIN", 1)
    monkeypatch.setattr(batching, "TAIL_FACTOR", 2)              # batch 2: sizes 2, 1 (the default factor)
    few = episodes.load_split("ci_ts")[:4]
    host = ScriptedHost(down=[few[0].episode_id])               # ends first: the others end at different times
    ev = EV.Evaluator(EV.EvalConfig(**HOST, batch_size=2, tail="shrink"), host_proposer=host)
    recs = [r for rs, _ in ev.run(few, ev.default_params()) for r in rs]
    assert host.calls == ev.stats["decisions"] > 0 and set(ev.stats["batch_sizes"]) == {2, 1}
    shown = {}
    for ids, pos in host.seen:
        assert len(ids) == len(pos) and sum(i != "" for i in ids) >= 1
        for i, p in zip(ids, pos):
            if i:
                shown.setdefault(i, []).append(p)
    assert sorted(shown) == sorted(e.episode_id for e in few)
    for r in recs:
        np.testing.assert_array_equal(np.array(shown[r.episode_id]), r.path[: r.decisions].astype(np.float32))
    assert {r.episode_id: r.termination for r in recs}[few[0].episode_id] == "collision"
    assert len({r.decisions for r in recs}) > 1


def test_the_mujoco_depth_backend_follows_the_slot_through_refills():
    few = episodes.load_split("ci_ts")[:4]
    at_once, _ = outcomes(EV.Evaluator(EV.EvalConfig(**IN_LOOP, batch_size=4, depth_backend="mujoco")), few)
    refilled, _ = outcomes(EV.Evaluator(EV.EvalConfig(**IN_LOOP, batch_size=2, depth_backend="mujoco")), few)
    assert_same_outcomes(at_once, refilled)


# ---- the background writer of a run's parts ------------------------------------------------------------------

class SlowWriter:
    """A RunWriter stand-in: append sleeps, then records the part (and its thread); fails on part `fail`."""

    def __init__(self, delay=0.05, fail=None):
        self.delay, self.fail, self.parts, self.threads = delay, fail, [], []

    def append(self, records, table):
        import threading
        import time

        time.sleep(self.delay)
        if self.fail is not None and table == self.fail:
            raise OSError(f"disk full at part {table}")
        self.parts.append(table)
        self.threads.append(threading.current_thread().name)


def test_parts_are_written_in_order_off_the_caller_s_thread_and_reported_in_it():
    import threading

    w, reports = SlowWriter(), []
    parts = batching.PartWriter(w, lambda n: reports.append((n, threading.current_thread().name)))
    for k in range(4):
        parts.put(["r"] * (k + 1), k)
    assert len(w.parts) < 4                       # put did not wait for the writes
    parts.finish()
    parts.close()
    assert w.parts == [0, 1, 2, 3] and all(t.startswith("ttsjax-writer") for t in w.threads)
    assert reports == [(k + 1, threading.current_thread().name) for k in range(4)]


def test_a_report_that_interrupts_stops_the_later_parts():
    w = SlowWriter()

    def interrupt(n):
        raise KeyboardInterrupt

    parts = batching.PartWriter(w, interrupt)
    parts.put(["r"], 0)
    parts.put(["r"], 1)                           # waits while part 0 is written
    with pytest.raises(KeyboardInterrupt):
        parts.finish()
    assert parts.stopped
    parts.put(["r"], 2)
    parts.close()
    assert w.parts == [0]                         # as a synchronous loop: part 1 was never produced


def test_a_failed_append_is_raised_in_the_caller_and_stops_the_writing():
    w, reports = SlowWriter(fail=1), []
    parts = batching.PartWriter(w, reports.append)
    for k in range(3):
        parts.put(["r"], k)
    with pytest.raises(OSError, match="part 1"):
        parts.finish()
    parts.close()
    assert w.parts == [0] and reports == [1]


def test_close_waits_for_the_part_being_written():
    w = SlowWriter(delay=0.3)
    parts = batching.PartWriter(w)
    parts.put(["r"], 0)
    parts.close()                                 # e.g. after an error elsewhere: the lock outlives the write
    assert w.parts == [0]


@pytest.mark.parametrize("engine", ["rigid", pytest.param("mjx", marks=pytest.mark.slow)])
def test_the_compacting_tail_gives_the_full_tail_s_numbers(monkeypatch, engine):
    """tail "compact" (flights in chunks, each episode kept in its lane within its chunk as the batch shrinks)
    against tail "full" at the same flight chunk: every record and decision row equal, bit for bit, in one order,
    while the tail really ran at a smaller size. 16 episodes through 4 slots, chunks of 2: sizes 4 and 2. (MJX,
    the engine it is for, under `-m slow`: its compiles cost a minute; at Table-1 size its metrics equal those
    of "full" to the last digit, results/bench/table1_mjx_compact32_2026-12-22_warm*.json.)"""
    monkeypatch.setattr(batching, "TAIL_MIN", 1)
    eps = episodes.load_split("ci_ts") + episodes.load_split("ci_uo")
    cfg = dict(EVALUATE, engine=engine, batch_size=4, flight_chunk=2)
    runs = {}
    for tail in ("full", "compact"):
        ev = EV.Evaluator(EV.EvalConfig(**cfg, tail=tail))
        recs, tables = [], []
        for r, t in ev.run(eps, ev.default_params()):
            recs += r
            tables.append(t)
        runs[tail] = ([dataclasses.asdict(r) for r in recs], pa.concat_tables(tables), ev.stats)
    (rec_a, tab_a, st_a), (rec_b, tab_b, st_b) = runs["full"], runs["compact"]
    assert [r["episode_id"] for r in rec_a] == [r["episode_id"] for r in rec_b]
    for a, b in zip(rec_a, rec_b):
        for k in a:
            x, y = np.asarray(a[k]), np.asarray(b[k])
            assert np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"), (a["episode_id"], k)
    assert tab_a.equals(tab_b)
    assert set(st_a["batch_sizes"]) == {4} and set(st_b["batch_sizes"]) == {4, 2}, st_b["batch_sizes"]
    assert st_a["decisions"] == st_b["decisions"]


def test_the_tail_sizes_compile_in_the_background_once_the_first_decision_is_reported(monkeypatch):
    """prewarm: the smaller tail sizes are called (compiled) on the background thread, and only after the first
    decision was reported (its trace holds the GIL for seconds: it had delayed the first report by 0.75 s)."""
    import threading

    monkeypatch.setattr(batching, "TAIL_MIN", 1)
    eps = episodes.load_split("ci_ts") + episodes.load_split("ci_uo")
    ev = EV.Evaluator(EV.EvalConfig(**dict(EVALUATE, batch_size=4, flight_chunk=2, tail="compact")))
    reported, calls, inner = [], [], ev.step

    def step(eps_, state, stacked, slot_config):
        calls.append((threading.current_thread().name, len(slot_config), len(reported)))
        return inner(eps_, state, stacked, slot_config)

    ev.step = step
    for _ in ev.run(eps, ev.default_params(), on_decision=lambda *a: reported.append(a)):
        pass
    background = [c for c in calls if c[0].startswith("ttsjax-tail-compile")]
    assert [c[1] for c in background] == [2], calls                  # the one smaller size, once
    assert background[0][2] >= 1, calls                               # after the first report
    assert calls[0] == (threading.main_thread().name, 4, 0)


def test_compact_moves_keep_each_live_slot_s_lane():
    live = np.zeros(16, bool)
    live[[1, 5, 6, 12]] = True                            # chunks of 4: lanes 1, 1, 2, 0
    index = batching.compact_index(live, 4, (16, 8, 4))
    assert len(index) == 8                                # lane 1 holds two: two chunks
    assert sorted(index[live[index]]) == [1, 5, 6, 12]
    assert all(p % 4 == s % 4 for p, s in enumerate(index) if live[s])
    assert len(set(index.tolist())) == 8 and not live[index].sum() > 4
    assert batching.compact_index(live, 4, (16,)) is None                 # no smaller size
    assert batching.compact_index(np.ones(16, bool), 4, (16, 8, 4)) is None
    assert batching.tail_sizes(256, "compact", chunk=32) == (256, 128, 64, 32)
    assert batching.tail_sizes(256, "compact", multiple=2, chunk=32) == (256, 128, 64)
    assert batching.tail_sizes(24, "compact", chunk=32) == (24,)
    with pytest.raises(ValueError, match="needs flight_chunk > 0"):
        EV.EvalConfig(tail="compact", flight_chunk=0)
