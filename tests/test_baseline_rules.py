"""The baseline's termination rules behind the new EvalConfig options, and the failure causes.

1. `no_progress_rule="monotone"` against a plain-Python transcription of TravelUAV's
   `target_distance_increasing_for_10frames` on random distance sequences, through `Environment._finish_one`.
2. The stuck rules (`stuck`, `stuck_tiny_diff`) on hand-built depth views, their termination, and the depth
   views `act` renders for them (hover: "distance"; level flight over flat ground: "tiny diff").
3. The early-end rule (`early_end`) with the "baseline" detector on a hand-built scene.
4. Failure causes on hand-built records (precedence, sums to 100 %), the new codes in stored records, the
   options' validation, and the default run's metric names.
"""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from ttsjax.evaluation import loop as EV
from ttsjax.evaluation import metrics as M
from ttsjax.evaluation import protocol, settings
from ttsjax.evaluation import results as R
from ttsjax.evaluation.env import STUCK_TINY_DIFF, EpisodeArrays
from ttsjax.sim import collision, flight
from ttsjax.sim.detector import DetectorParams
from ttsjax.sweep.summary import cause_keys
from ttsjax.world.scene import Geoms

# the legacy rules, each test turning on the baseline rule it checks (the default config has them all on)
BASE = dict(proposer="straight", p_max=1, s_max=1, engine="rigid", resolution=8, batch_size=1, max_decisions=30,
            max_distractors=1, **protocol.PROTOCOLS["legacy"]["config"])
TARGET = np.array([10.0, 0.0, 4.0])        # a 1 m box
DISTRACTOR = np.array([10.0, 50.0, 4.0])   # a look-alike 50 m from the target
CODE = {t: i for i, t in enumerate(EV.TERMINATIONS)}
SURE = DetectorParams(px50=1e-3)           # the baseline detector's size factor ~1: a visible object fires


def _box(centre):
    return Geoms(type=np.array([6], np.int32), pos=np.asarray([centre], float), quat=np.array([[1.0, 0, 0, 0]]),
                 size=np.array([[0.5, 0.5, 0.5]]), rgba=np.ones((1, 4)), category=np.zeros(1, np.int32))


def _episode():
    """Target and distractor boxes, with the object facts the baseline detector reads (one sample point each,
    the box centre; size 1 m x 1 m; the distractor is a same-type look-alike, similarity 1)."""
    pts = lambda c: jnp.asarray(np.repeat(np.asarray(c, np.float32)[None], 12, 0))  # noqa: E731
    valid = jnp.asarray(np.arange(12) < 1)
    return EpisodeArrays(
        geoms=collision.to_device_geoms(Geoms.concatenate([_box(TARGET), _box(DISTRACTOR)]), 8),
        owner=jnp.asarray([0, 1] + [-1] * 6, jnp.int32), target=jnp.asarray(TARGET, jnp.float32),
        distractors=jnp.asarray([DISTRACTOR], jnp.float32), distractor_valid=jnp.ones(1, bool),
        ref_path=jnp.asarray([TARGET - 100, TARGET], jnp.float32), ref_valid=jnp.ones(2, bool),
        bearing=jnp.asarray([1.0, 0.0, 0.0]), start=flight.UAVState.hover(TARGET - 100, 0.0), host_id=jnp.int32(0),
        instruction=jnp.zeros(8, jnp.int32), real=jnp.bool_(True),
        target_points=pts(TARGET), target_points_valid=valid, target_size=jnp.ones(2, jnp.float32),
        distractor_points=pts(DISTRACTOR)[None], distractor_points_valid=valid[None],
        distractor_size=jnp.ones((1, 2), jnp.float32), distractor_similarity=jnp.ones(1, jnp.float32),
        target_unseen=jnp.bool_(False), stream=jnp.int32(0))


class World:
    """One config's environment and a jitted `_finish_one` on the hand-built episode."""

    def __init__(self, **options):
        ev = EV.Evaluator(EV.EvalConfig(**{**BASE, **options}))
        self.env = ev.env
        self.ep = _episode()
        self.params = ev.default_params().replace(detector=SURE)

        @jax.jit
        def finish(state, result, positions, hit, waypoint, params, views):
            decision = types.SimpleNamespace(tokens=jnp.int32(7), waypoint=waypoint)
            return self.env._finish_one(jax.random.PRNGKey(0), self.ep, state, decision, result, positions, hit,
                                        params, views)

        self.finish = finish

    def start(self, position, yaw=0.0):
        return self.env.init(self.ep.replace(start=flight.UAVState.hover(np.asarray(position, float), yaw)), 0, 0)

    def fly(self, state, end, yaw=0.0, hit=-1, detect=0.0, false_stop=0.0, waypoint=None, views=None):
        """One decision flying straight to `end` (commanded waypoint `waypoint`, default `end`)."""
        n = self.env.n_steps
        positions = np.linspace(np.asarray(state.uav.position), np.asarray(end, float), n + 1).astype(np.float32)
        final = flight.UAVState.hover(positions[-1], yaw)
        result = flight.FlightResult(qpos=final.qpos, qvel=jnp.ones(6), positions=jnp.asarray(positions[1:]),
                                     ctrl=jnp.zeros((n, 4)), reached_step=jnp.int32(0))
        p = self.params.replace(detect_prob=jnp.float32(detect), false_stop_prob=jnp.float32(false_stop))
        wp = jnp.asarray(end if waypoint is None else waypoint, jnp.float32)
        new, _, stop = self.finish(state, result, jnp.asarray(positions), jnp.int32(hit), wp, p, views)
        assert stop.dtype == jnp.bool_ and new.collision.dtype == jnp.bool_        # not an int from ~False
        return new, bool(stop)


@pytest.fixture(scope="module")
def monotone():
    return World(no_progress_rule="monotone")


# ---- 1. the monotone no-progress rule --------------------------------------------------------------------

def increasing_for_10frames(values):
    """A plain transcription of the baseline's rule: at least 10 values, and none of the last 10 is smaller
    than the one before it."""
    if len(values) < 10:
        return False
    last = values[-10:]
    for i in range(1, 10):
        if last[i] < last[i - 1]:
            return False
    return True


def _fly_distances(world, distances):
    """Fly along -x from the target so that decision k ends distances[k] m from it (distances[0]: the start);
    returns the decision at which the episode ended (0 = still running) and the final state."""
    s = world.start(TARGET - [distances[0], 0, 0], np.pi)
    for k, d in enumerate(distances[1:], start=1):
        s, _ = world.fly(s, TARGET - [d, 0, 0], yaw=np.pi)
        if int(s.termination) != EV.TERM_RUNNING:
            return k, s
    return 0, s


def test_monotone_rule_matches_the_baselines_on_random_sequences(monotone):
    rng = np.random.default_rng(0)
    fired = 0
    for trial in range(24):
        # integer distances (exact in float32): a random walk with ties and long non-decreasing runs
        steps = rng.choice([-1.0, 0.0, 0.0, 1.0, 1.0, 2.0], size=20) if trial % 2 else rng.choice([-1.0, 1.0], 20)
        distances = list(40.0 + np.concatenate([[0.0], np.cumsum(steps)]))
        expected = next((k for k in range(1, len(distances)) if increasing_for_10frames(distances[:k + 1])), 0)
        got, s = _fly_distances(monotone, distances)
        assert got == expected, (trial, distances)
        if expected:
            fired += 1
            assert int(s.termination) == CODE["no_progress"] and not bool(s.collision)
    assert 4 <= fired <= 20           # both outcomes occur


def test_monotone_rule_hand_cases(monotone):
    # hovering: the start distance and 9 equal ones -> fires at decision 9 (10 values), not before
    assert _fly_distances(monotone, [30.0] * 12)[0] == 9
    # one decrease at decision 5 restarts the count: fires at decision 5 + 9 = 14
    assert _fly_distances(monotone, [30.0] * 5 + [29.0] + [29.0] * 10)[0] == 14
    # a decrease every 9th value keeps it alive
    seq = [30.0 + (k % 9) - (k // 9) * 20 for k in range(18)]
    assert _fly_distances(monotone, [60 + v for v in seq])[0] == 0


def test_a_stop_in_the_decision_the_monotone_rule_fires_is_ignored(monotone):
    s = monotone.start(TARGET - [15.0, 0, 1.0], 0.0)            # the target 15 m ahead, in view
    for _ in range(8):
        s, _ = monotone.fly(s, TARGET - [15.0, 0, 1.0])
    stopped_before, stop_before = monotone.fly(s, TARGET - [15.0, 0, 1.0], detect=1.0)   # decision 9 fires
    assert not stop_before and int(stopped_before.termination) == CODE["no_progress"]
    assert int(stopped_before.stop_index) == -1
    # one decision earlier the same detection is a success
    s = monotone.start(TARGET - [15.0, 0, 1.0], 0.0)
    for _ in range(7):
        s, _ = monotone.fly(s, TARGET - [15.0, 0, 1.0])
    s, stop = monotone.fly(s, TARGET - [15.0, 0, 1.0], detect=1.0)
    assert stop and int(s.termination) == CODE["success_stop"]


# ---- 2. the stuck rules ------------------------------------------------------------------------------------

@struct.dataclass
class _Decision:
    waypoint: jax.Array
    tokens: jax.Array


@pytest.fixture(scope="module")
def stuck_world():
    return World(stuck=True, stuck_tiny_diff=True)


def _views(fill=50.0, res=10):
    return np.full((5, res, res), fill, np.float32)


def test_stuck_rules_on_hand_built_views(stuck_world):
    rules = stuck_world.env.stuck_rules
    only_stuck = EV.Evaluator(EV.EvalConfig(**{**BASE, "stuck": True})).env.stuck_rules
    a, b = jnp.zeros(3), jnp.asarray([1.0, 0.0, 0.0])             # moved 1 m
    before = _views(20.0)
    after = _views(40.0)
    assert not bool(rules(a, b, (before, after)))
    # "close": more than 10 % of one view's 100 pixels at <= 1/2.55 m (0.392 m)
    for n, value, expected in [(11, 0.39, True), (9, 0.39, False), (11, 0.40, False), (10, 0.2, False)]:
        v = after.copy()
        v[2].flat[:n] = value
        assert bool(rules(a, b, (before, v))) == expected, (n, value)
        assert bool(only_stuck(a, b, (None, v))) == expected, (n, value)
    # "distance": moved less than 0.1 m
    assert bool(rules(a, jnp.asarray([0.05, 0.0, 0.0]), (before, after)))
    assert not bool(rules(a, jnp.asarray([0.0, 0.15, 0.0]), (before, after)))
    # "tiny diff": mean |change| of the down view (view 4) below 3/2.55 = 1.176 m; the other views do not count
    for change, expected in [(1.0, True), (1.3, False)]:
        assert bool(rules(a, b, (before, before + change))) == expected, change
        assert not bool(only_stuck(a, b, (None, before + change)))      # off without stuck_tiny_diff
    front_only = before.copy()
    front_only[0] += 30.0
    assert bool(rules(a, b, (before, front_only)))                     # the down view did not change
    down_only = before.copy()
    down_only[4] += 30.0
    assert not bool(rules(a, b, (before, down_only)))
    assert STUCK_TINY_DIFF == pytest.approx(3 / 2.55)


def test_stuck_ends_the_episode_as_a_collision_and_the_stop_does_not_count(stuck_world):
    w = stuck_world
    s0 = w.start(TARGET - [12.0, 0, 1.0], 0.0)                 # the target 12 m ahead, in view
    end = TARGET - [10.0, 0, 1.0]
    close = _views(40.0)
    close[0].flat[:20] = 0.1
    s, stop = w.fly(s0, end, detect=1.0, views=(_views(20.0), close))
    assert not stop and int(s.termination) == CODE["stuck"] and bool(s.collision) and not bool(s.active)
    assert int(s.stop_index) == -1
    # the same decision with clear views: a success
    s, stop = w.fly(s0, end, detect=1.0, views=(_views(20.0), _views(40.0)))
    assert stop and int(s.termination) == CODE["success_stop"]
    # a real collision takes precedence over stuck
    s, _ = w.fly(s0, end, hit=1, views=(_views(20.0), close))
    assert int(s.termination) == CODE["collision"]


def test_act_renders_the_views_the_stuck_rules_read(stuck_world):
    """Through `act`: slot 0 hovers (moved 0 m: "distance"); slot 1 flies 2 m level at 5 m over the empty
    flat ground (its down view does not change: "tiny diff", the rule's known false positive); both end stuck."""
    env = stuck_world.env
    eps = jax.tree.map(lambda *a: jnp.stack(a), stuck_world.ep, stuck_world.ep)
    starts = [np.array([-200.0, -200.0, 5.0]), np.array([-200.0, 200.0, 5.0])]
    state = jax.tree.map(lambda *a: jnp.stack(a), *[stuck_world.start(p, 0.0) for p in starts])
    params = jax.tree.map(lambda *a: jnp.stack(a), stuck_world.params, stuck_world.params)
    obs = jax.jit(env.observe)(eps, state)
    waypoint = jnp.asarray([starts[0], starts[1] + [2.0, 0.0, 0.0]], jnp.float32)
    decision = _Decision(waypoint=waypoint, tokens=jnp.zeros(2, jnp.int32))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    new, end, _ = jax.jit(env.act)(keys, eps, state, obs, decision, params)
    assert np.linalg.norm(np.asarray(end[1]) - starts[1]) > 1.0           # slot 1 did fly
    assert np.asarray(new.termination).tolist() == [CODE["stuck"], CODE["stuck"]]
    assert np.asarray(new.collision).tolist() == [True, True]
    assert 4.9 < float(np.min(np.asarray(obs.depth[1, 4]))) < 5.5       # flat ground 5 m below


# ---- 3. the early-end rule ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def early():
    return World(detector="baseline", early_end=True)


def test_after_a_far_stop_an_oracle_success_and_a_stop_end_the_episode(early):
    # a false stop at the distractor 10 m ahead, 50 m from the target: the episode flies on
    s = early.start(DISTRACTOR - [20.0, 0, 1.0], 0.0)
    s, stop = early.fly(s, DISTRACTOR - [10.0, 0, 1.0], false_stop=1.0)
    assert stop and int(s.termination) == EV.TERM_RUNNING and int(s.stop_index) == 0
    assert int(s.stop_source) == 1 and not bool(s.oracle)
    # then near the target (an oracle success) a stop on it: "stopped_far", not a success
    s, stop = early.fly(s, TARGET - [10.0, 0, 1.0], detect=1.0)
    assert stop and int(s.termination) == CODE["stopped_far"] and bool(s.oracle) and not bool(s.active)
    assert int(s.stop_index) == 0 and int(s.stop_source) == 1                     # the first stop stays


def test_a_far_stop_after_an_oracle_success_ends_at_once_and_a_first_near_stop_succeeds(early):
    s = early.start(TARGET - [20.0, 0, 1.0], 0.0)
    s, stop = early.fly(s, TARGET - [10.0, 0, 1.0])              # within 20 m, no detection: oracle only
    assert not stop and bool(s.oracle) and int(s.termination) == EV.TERM_RUNNING
    s, stop = early.fly(s, DISTRACTOR - [10.0, 0, 1.0], false_stop=1.0)
    assert stop and int(s.termination) == CODE["stopped_far"]
    # far stop without any oracle success: flies on; a first stop within 20 m is a success (source: target)
    s = early.start(TARGET - [20.0, 0, 1.0], 0.0)
    s, stop = early.fly(s, TARGET - [10.0, 0, 1.0], detect=1.0)
    assert stop and int(s.termination) == CODE["success_stop"] and int(s.stop_source) == 0


def test_without_early_end_the_same_flight_flies_on(monotone):
    s = monotone.start(DISTRACTOR - [20.0, 0, 1.0], 0.0)
    s, stop = monotone.fly(s, DISTRACTOR - [10.0, 0, 1.0], false_stop=1.0)      # the oracle detector
    s, stop = monotone.fly(s, TARGET - [10.0, 0, 1.0], detect=1.0)
    assert stop and int(s.termination) == EV.TERM_RUNNING


# ---- 4. causes, records, options ------------------------------------------------------------------------------

GOAL = np.array([100.0, 0.0, 0.0])


def _rec(name, waypoints, stop=None, termination="max_steps", collision=False, split="ts"):
    wp = np.asarray(waypoints, float).reshape(-1, 3)
    path = np.vstack([[0.0, 0.0, 0.0], wp])
    return M.EpisodeRecord(
        episode_id=name, split=split, difficulty="easy", target=GOAL, reference_path=[[0, 0, 0], GOAL],
        reference_length=100.0, path=path, waypoints=wp, stop_index=-1 if stop is None else 0,
        stop_position=np.full(3, np.nan) if stop is None else stop, collision=collision, termination=termination,
        tokens=0, decisions=len(wp))


NEAR, FAR = [90.0, 0.0, 0.0], [40.0, 0.0, 0.0]       # 10 m and 60 m from the goal
CASES = [
    ("success", _rec("a", [FAR, NEAR], stop=NEAR, termination="success_stop")),
    # a far first stop beats an oracle success without a stop and the way it ended
    ("false_stop", _rec("b", [FAR, NEAR], stop=FAR, termination="max_steps")),
    ("false_stop", _rec("c", [FAR, NEAR], stop=FAR, termination="stopped_far", split="uo")),
    ("false_stop", _rec("d", [FAR], stop=FAR, termination="collision", collision=True)),
    # an oracle success never stopped, then a crash: the missed stop comes first
    ("missed_stop", _rec("e", [NEAR, FAR], termination="collision", collision=True, split="uo")),
    ("missed_stop", _rec("f", [NEAR], termination="no_progress")),
    ("collision", _rec("g", [FAR], termination="collision", collision=True)),
    ("stuck", _rec("h", [FAR], termination="stuck", collision=True, split="uo")),
    ("no_progress", _rec("i", [FAR], termination="no_progress")),
    ("max_steps", _rec("j", [FAR], termination="max_steps", split="uo")),
]


def test_primary_causes_of_hand_built_records():
    records = [r for _, r in CASES]
    cause = M.primary_cause(M.stack_records(records))
    assert [M.CAUSES[int(c)] for c in cause] == [c for c, _ in CASES]


def test_cause_rates_sum_to_100_in_every_group():
    records = [r for _, r in CASES]
    names = settings.metric_names(settings.EvalConfig(early_end=True))
    assert set(M.BASELINE_RULE_METRICS) <= set(names)
    metrics = M.compute_metrics(records, names, bootstrap=0)
    assert metrics["all"]["cause_false_stop"] == pytest.approx(30.0)
    assert metrics["all"]["cause_missed_stop"] == pytest.approx(20.0)
    assert metrics["all"]["term_stuck"] == pytest.approx(10.0)
    assert metrics["all"]["term_stopped_far"] == pytest.approx(10.0)
    for group, m in metrics.items():
        assert sum(m[f"cause_{c}"] for c in M.CAUSES) == pytest.approx(100.0), group
    assert metrics["uo"]["cause_stuck"] == pytest.approx(25.0)          # 1 of the 4 "uo" episodes
    assert cause_keys({"cfg": metrics}) == [f"cause_{c}" for c in M.CAUSES]
    assert cause_keys({"cfg": M.compute_metrics(records, bootstrap=0)}) == []


def test_new_termination_codes_round_trip_through_the_results_table():
    records = [r for _, r in CASES]
    back = R.records_from_table(R.episodes_table(records))
    assert [r.termination for r in back] == [r.termination for r in records]
    assert M.TERMINATIONS[:4] == ("success_stop", "collision", "no_progress", "max_steps")   # old codes keep indices
    assert (settings.T_STUCK, settings.T_STOPPED_FAR) == (4, 5)


def test_the_legacy_config_reports_the_old_metrics_and_the_default_the_causes():
    legacy = settings.EvalConfig(**protocol.PROTOCOLS["legacy"]["config"])
    assert settings.metric_names(legacy) == M.DEFAULT_METRICS == (
        "SR", "OSR", "NE", "SPL", "NE_target", "SPL_shortest", "collision", "stopped_early", "term_success_stop",
        "term_collision", "term_no_progress", "term_max_steps", "tokens", "decisions")
    assert (legacy.detector, legacy.no_progress_rule, legacy.stuck, legacy.stuck_tiny_diff, legacy.early_end) == (
        "oracle", "window", False, False, False) and not legacy.baseline_rules
    c = settings.EvalConfig()
    assert (c.detector, c.no_progress_rule, c.stuck, c.stuck_tiny_diff, c.early_end) == (
        "baseline", "monotone", True, False, True) and c.baseline_rules
    assert set(M.BASELINE_RULE_METRICS) <= set(settings.metric_names(c))
    for name, preset in protocol.PROTOCOLS.items():     # every preset names the same rules, all of EvalConfig's
        rules = lambda p: set(p["config"]) - set(protocol.BATCHING)  # noqa: E731  (batching: floats, not rules)
        assert rules(preset) == rules(protocol.PROTOCOLS["baseline"]), name
        settings.EvalConfig(**preset["config"])
    assert {k: getattr(c, k) for k in protocol.PROTOCOLS["baseline"]["config"]} == \
        protocol.PROTOCOLS["baseline"]["config"]      # the default config is the baseline protocol
    assert tuple(protocol.PROTOCOLS["baseline"]["params"].values()) == settings.STOP_DEFAULTS["baseline"]


@pytest.mark.parametrize("kwargs, words", [
    (dict(detector="dino"), ["detector", "'oracle'", "'baseline'"]),
    (dict(no_progress_rule="strict"), ["no_progress_rule", "'window'", "'monotone'"]),
    (dict(stuck="yes"), ["stuck", "True or False"]),
    (dict(stuck=False, stuck_tiny_diff=True), ["stuck_tiny_diff", "stuck=True"]),
])
def test_options_are_validated_with_the_valid_values(kwargs, words):
    with pytest.raises(ValueError) as e:
        settings.EvalConfig(**kwargs)
    assert all(w in str(e.value) for w in words), str(e.value)
