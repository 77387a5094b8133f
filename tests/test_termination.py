"""An episode table with known answers: each way an episode ends, hand-built, checked field by field.

1. The termination rules (`Environment._finish_one`, the pure per-episode end of `act`) on hand-built flights
   in a hand-built world: a collision at a known physics step, a success stop, a false stop far from the
   target, no progress, the step limit, their precedence, absorbing terminal states.
2. The metric kernels and the stored episode columns on hand-built records, one per termination (a success
   with SPL < 1 included), against values worked out by hand in the comments.
3. The closed loop: an episode that flies away from its target ends "no_progress" after exactly
   `no_progress_window` decisions.
"""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsjax.evaluation import loop as EV
from ttsjax.evaluation import metrics as M
from ttsjax.evaluation import protocol
from ttsjax.evaluation import results as R
from ttsjax.evaluation.env import EpisodeArrays, LoopState
from ttsjax.sim import collision, flight
from ttsjax.world import episodes
from ttsjax.world.scene import Geoms

WINDOW, MAX_DECISIONS = 3, 5
LEGACY = protocol.PROTOCOLS["legacy"]["config"]   # the rules these hand-built cases test (docs/protocol.md)
CONFIG = EV.EvalConfig(proposer="straight", p_max=1, s_max=1, engine="rigid", resolution=8, batch_size=1,
                       no_progress_window=WINDOW, max_decisions=MAX_DECISIONS, max_distractors=1, **LEGACY)
TARGET = np.array([10.0, 0.0, 4.0])        # a 1 m box; seen from (0, 0, 5) facing +x (see test_detector_assistant)
DISTRACTOR = np.array([10.0, 50.0, 4.0])   # a look-alike 50 m away from the target
FAR = np.array([-100.0, 0.0, 5.0])         # nothing in view (facing away from both)
T_SUCCESS, T_COLLISION, T_NO_PROGRESS, T_MAX_STEPS = (EV.TERMINATIONS.index(t) for t in
                                                      ("success_stop", "collision", "no_progress", "max_steps"))


def _box(centre):
    return Geoms(type=np.array([6], np.int32), pos=np.asarray([centre], float), quat=np.array([[1.0, 0, 0, 0]]),
                 size=np.array([[0.5, 0.5, 0.5]]), rgba=np.ones((1, 4)), category=np.zeros(1, np.int32))


@pytest.fixture(scope="module")
def world():
    ev = EV.Evaluator(CONFIG)
    env = ev.env
    ep = EpisodeArrays(
        geoms=collision.to_device_geoms(Geoms.concatenate([_box(TARGET), _box(DISTRACTOR)]), 8),
        owner=jnp.asarray([0, 1] + [-1] * 6, jnp.int32), target=jnp.asarray(TARGET, jnp.float32),
        distractors=jnp.asarray([DISTRACTOR], jnp.float32), distractor_valid=jnp.ones(1, bool),
        ref_path=jnp.asarray([FAR, TARGET], jnp.float32), ref_valid=jnp.ones(2, bool),
        bearing=jnp.asarray([1.0, 0.0, 0.0]), start=flight.UAVState.hover(FAR, np.pi), host_id=jnp.int32(0),
        instruction=jnp.zeros(8, jnp.int32), real=jnp.bool_(True))

    @jax.jit
    def finish(ep, state, result, positions, hit, params):
        decision = types.SimpleNamespace(tokens=jnp.int32(7))
        return env._finish_one(jax.random.PRNGKey(0), ep, state, decision, result, positions, hit, params)

    return env, ep, finish, ev.default_params()


def fly(world, state, end, yaw=0.0, hit=-1, detect=0.0, false_stop=0.0):
    """One decision whose flight goes in a straight line from the current position to `end` over the
    decision's physics steps (`hit`: the first colliding step, -1 none). Returns (state, end position, stop)."""
    env, ep, finish, params = world
    n = env.n_steps
    start = np.asarray(state.uav.position)
    positions = np.linspace(start, np.asarray(end, float), n + 1).astype(np.float32)   # (n + 1, 3), start first
    final = flight.UAVState.hover(positions[-1], yaw)
    result = flight.FlightResult(qpos=final.qpos, qvel=jnp.ones(6), positions=jnp.asarray(positions[1:]),
                                 ctrl=jnp.zeros((n, 4)), reached_step=jnp.int32(0))
    p = params.replace(detect_prob=jnp.float32(detect), false_stop_prob=jnp.float32(false_stop))
    new, end_pos, stop = finish(ep, state, result, jnp.asarray(positions), jnp.int32(hit), p)
    return new, np.asarray(end_pos), bool(stop)


def start(world, position=FAR, yaw=np.pi) -> LoopState:
    env, ep, _, _ = world
    return env.init(ep.replace(start=flight.UAVState.hover(position, yaw)), 0, 0)


def test_a_collision_leaves_the_uav_at_its_first_colliding_step(world):
    env = world[0]
    s0 = start(world, (0.0, 0.0, 5.0), 0.0)
    k = 2                                        # the collision is at physics step 2 of n
    s, end, stop = fly(world, s0, (4.0, 0.0, 5.0), hit=k, detect=1.0)
    expected = np.array([0.0, 0.0, 5.0]) + k / env.n_steps * np.array([4.0, 0.0, 0.0])
    np.testing.assert_allclose(end, expected, atol=1e-5)
    np.testing.assert_allclose(np.asarray(s.uav.position), expected, atol=1e-5)
    assert np.all(np.asarray(s.uav.qvel) == 0.0)                 # stopped dead
    # a visible target does not turn a collision into a stop or a success (collision takes precedence)
    assert (int(s.termination), bool(s.collision), bool(s.active), stop, int(s.stop_index)) == (
        T_COLLISION, True, False, False, -1)
    assert int(s.step) == 1 and int(s.tokens) == 7


def test_a_seen_target_within_20m_ends_in_success(world):
    s0 = start(world, (-5.0, 0.0, 5.0), 0.0)
    s, end, stop = fly(world, s0, (0.0, 0.0, 5.0), detect=1.0)      # 10 m from the target, facing it
    assert stop and int(s.termination) == T_SUCCESS and not bool(s.active)
    assert int(s.stop_index) == 0 and not bool(s.collision)
    np.testing.assert_allclose(np.asarray(s.stop_position), [0.0, 0.0, 5.0], atol=1e-5)
    # the same flight with the detector missing (probability 0) flies on
    s, _, stop = fly(world, s0, (0.0, 0.0, 5.0), detect=0.0)
    assert not stop and int(s.termination) == EV.TERM_RUNNING and bool(s.active) and int(s.stop_index) == -1


def test_a_false_stop_far_away_marks_the_episode_and_forbids_success(world):
    s = start(world, (-10.0, 50.0, 5.0), 0.0)
    s, _, stop = fly(world, s, (0.0, 50.0, 5.0), false_stop=1.0)    # the distractor 10 m ahead
    assert stop and int(s.stop_index) == 0 and bool(s.active) and int(s.termination) == EV.TERM_RUNNING
    np.testing.assert_allclose(np.asarray(s.stop_position), [0.0, 50.0, 5.0], atol=1e-5)
    # seen with false_stop_prob 0: no stop
    s_no, _, stop_no = fly(world, start(world, (-10.0, 50.0, 5.0), 0.0), (0.0, 50.0, 5.0), false_stop=0.0)
    assert not stop_no and int(s_no.stop_index) == -1
    # later, a real stop at the target is not a success: the first stop was the far one
    s, _, stop = fly(world, s, (0.0, 0.0, 5.0), detect=1.0)
    assert stop and int(s.stop_index) == 0 and int(s.termination) == EV.TERM_RUNNING and int(s.step) == 2


def test_no_progress_fires_when_the_distance_is_not_below_the_one_a_window_ago(world):
    s = start(world)                                             # 110.0 m from the target
    d0 = float(np.linalg.norm(FAR - TARGET))
    # decisions 1, 2: 5 m closer each; decision 3: back out to d0 + 1 m, so d3 >= d0 (3 decisions ago)
    for k, x in enumerate([-95.0, -90.0]):
        s, _, _ = fly(world, s, (x, 0.0, 5.0), yaw=np.pi)
        assert int(s.termination) == EV.TERM_RUNNING, k
    s, _, _ = fly(world, s, (-101.0, 0.0, 5.0), yaw=np.pi)
    assert float(np.linalg.norm(np.array([-101.0, 0, 5]) - TARGET)) >= d0
    assert int(s.termination) == T_NO_PROGRESS and int(s.step) == WINDOW and not bool(s.active)


def test_hovering_in_place_is_no_progress(world):
    s = start(world)
    for _ in range(WINDOW):
        s, _, _ = fly(world, s, FAR, yaw=np.pi)              # the distance stays exactly the same
    assert int(s.termination) == T_NO_PROGRESS and int(s.step) == WINDOW


def test_progress_within_the_window_keeps_flying_until_the_step_limit(world):
    s = start(world)
    xs = [-95.0, -90.0, -92.0, -85.0, -80.0]      # decision 3 backs off 2 m but is still closer than decision 0
    for k, x in enumerate(xs, start=1):
        s, _, _ = fly(world, s, (x, 0.0, 5.0), yaw=np.pi)
        if k < MAX_DECISIONS:
            assert int(s.termination) == EV.TERM_RUNNING, k
    assert int(s.termination) == T_MAX_STEPS and int(s.step) == MAX_DECISIONS


def test_no_progress_takes_precedence_over_the_step_limit_and_terminal_states_absorb(world):
    s = start(world)
    for x in [-95.0, -90.0, -89.0, -88.0]:
        s, _, _ = fly(world, s, (x, 0.0, 5.0), yaw=np.pi)
    s, _, _ = fly(world, s, (-95.0, 0.0, 5.0), yaw=np.pi)     # decision 5: d5 >= d2 and the step limit
    assert int(s.termination) == T_NO_PROGRESS and int(s.step) == MAX_DECISIONS
    frozen, _, _ = fly(world, s, (0.0, 0.0, 5.0), detect=1.0, hit=1)   # ignored: the episode has ended
    for a, b in zip(jax.tree.leaves(frozen), jax.tree.leaves(s)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# ---- metrics on hand-built records ------------------------------------------------------------------------

GOAL = np.array([100.0, 0.0, 0.0])
REF = np.array([[0.0, 0.0, 0.0], [50.0, 0.0, 0.0], [95.0, 0.0, 0.0]])       # ends 5 m short of the target


def _record(name, path, stop_index=-1, collision=False, termination="max_steps"):
    path = np.asarray(path, float)
    return M.EpisodeRecord(
        episode_id=name, split="ci_ts", difficulty="easy", target=GOAL, reference_path=REF, reference_length=95.0,
        path=path, waypoints=path[1:], stop_index=stop_index,
        stop_position=path[stop_index + 1] if stop_index >= 0 else np.full(3, np.nan), collision=collision,
        termination=termination, tokens=10 * (len(path) - 1), decisions=len(path) - 1)


TABLE = [
    # name, record, success, oracle_success, stopped_early, ne, spl
    # success at decision 2, 14.14 m from the goal after flying 50 + 60 + 30 = 140 m; L = 95 - 20 = 75 m,
    # SPL = 75 / 140; NE to the reference end (95, 0, 0): sqrt(5^2 + 10^2)
    ("success", _record("success", [[0, 0, 0], [30, 40, 0], [90, 40, 0], [90, 10, 0]], 2,
                        termination="success_stop"), True, True, False, np.sqrt(125.0), 75.0 / 140.0),
    # a collision 15 m short of the goal: oracle success (waypoint within 20 m), never a success
    ("collision", _record("collision", [[0, 0, 0], [50, 0, 0], [85, 0, 0]], collision=True,
                          termination="collision"), False, True, False, 10.0, 0.0),
    # flew away: 125 m from the reference end, nothing near
    ("no_progress", _record("no_progress", [[0, 0, 0], [-10, 0, 0], [-20, 0, 0], [-30, 0, 0]],
                            termination="no_progress"), False, False, False, 125.0, 0.0),
    ("max_steps", _record("max_steps", [[0, 0, 0], [10, 0, 0], [20, 0, 0]]), False, False, False, 75.0, 0.0),
    # a false stop 90 m away at decision 0, then reaching 10 m from the goal: stopped early, no success
    ("false_stop", _record("false_stop", [[0, 0, 0], [10, 0, 0], [90, 0, 0]], 0), False, True, True, 5.0, 0.0),
]


def test_metric_kernels_and_stored_columns_match_the_hand_values():
    records = [row[1] for row in TABLE]
    pe = M.per_episode(records, ("SR", "OSR", "stopped_early", "NE", "SPL", "decisions", "collision",
                                 "path_length", "SPL_shortest"))
    table = R.episodes_table(records).to_pylist()
    for i, (name, rec, success, oracle, early, ne, spl) in enumerate(TABLE):
        assert bool(pe["SR"][0][i]) == success, name
        assert bool(pe["OSR"][0][i]) == oracle, name
        assert bool(pe["stopped_early"][0][i]) == early, name
        assert pe["NE"][0][i] == pytest.approx(ne, abs=1e-9), name
        assert pe["SPL"][0][i] == pytest.approx(spl, abs=1e-9), name
        row = table[i]
        assert (row["success"], row["oracle_success"], row["stopped_early"], row["collision"],
                row["termination"], row["decisions"], row["stop_index"]) == (
            success, oracle, early, rec.collision, rec.termination, len(rec.path) - 1, rec.stop_index), name
        assert row["ne"] == pytest.approx(ne, abs=1e-9) and row["spl"] == pytest.approx(spl, abs=1e-9), name
    assert pe["path_length"][0][0] == pytest.approx(140.0)
    assert pe["SPL_shortest"][0][0] == pytest.approx(100.0 / 140.0)      # straight line start -> goal 100 m
    metrics = M.compute_metrics(records, bootstrap=0)["all"]
    assert metrics["SR"] == pytest.approx(20.0) and metrics["OSR"] == pytest.approx(60.0)
    assert metrics["SPL"] == pytest.approx(100 * 75.0 / 140.0 / 5)
    assert metrics["NE"] == pytest.approx((np.sqrt(125.0) + 10 + 125 + 75 + 5) / 5)
    assert metrics["collision"] == pytest.approx(20.0) and metrics["stopped_early"] == pytest.approx(20.0)
    for t in EV.TERMINATIONS[:4]:      # the default metrics' codes (the baseline rules': test_baseline_rules)
        assert metrics[f"term_{t}"] == pytest.approx(100 * sum(r.termination == t for r in records) / 5), t
    assert metrics["decisions"] == pytest.approx((3 + 2 + 3 + 2 + 2) / 5)


def test_a_success_is_an_oracle_success_even_with_no_waypoint_near():
    rec = _record("s", [[0, 0, 0], [85, 0, 0]], 0, termination="success_stop")
    rec = M.EpisodeRecord(**{**rec.__dict__, "waypoints": np.array([[60.0, 0.0, 0.0]])})   # commanded 40 m off
    pe = M.per_episode([rec], ("SR", "OSR"))
    assert pe["SR"][0][0] == 1.0 and pe["OSR"][0][0] == 1.0


def test_a_collision_after_a_near_stop_is_not_a_success():
    rec = _record("c", [[0, 0, 0], [85, 0, 0]], 0, collision=True, termination="collision")
    assert M.per_episode([rec], ("SR",))["SR"][0][0] == 0.0


# ---- closed loop ----------------------------------------------------------------------------------------

def test_flying_away_from_the_target_ends_no_progress_after_the_window():
    """`straight` with a negative step flies directly away from the target: the distance grows every decision,
    so the episode ends "no_progress" at decision `no_progress_window`, well before the step limit."""
    cfg = EV.EvalConfig(proposer="straight", p_max=1, s_max=1, engine="rigid", resolution=8, batch_size=2,
                        decision_time=2.0, max_decisions=12, no_progress_window=WINDOW, **LEGACY)
    ev = EV.Evaluator(cfg)
    params = ev.default_params()
    params = params.replace(proposer=params.proposer.replace(step_max=jnp.float32(-4.0)))
    eps = episodes.load_split("ci_ts")[:2]
    recs, _ = ev.run_batch(eps, params)
    for r in recs:
        d = np.linalg.norm(r.path - r.target, axis=-1)
        assert np.all(np.diff(d) > 0), r.episode_id                      # really flying away
        assert (r.termination, r.decisions, r.collision, r.stop_index) == ("no_progress", WINDOW, False, -1)
