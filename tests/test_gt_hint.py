"""The baseline's L1 hint and L2 trigger ("L1" / "L2", `ttsjax.sim.assistant`) against an independent
transcription of TravelUAV's `Assist` (written here in plain Python, in AirSim's NED frame), hand-built cases,
the L2 deque rule, and a tiny closed loop.

The transcription converts this project's z-up frame (x, y, z) to NED (x, -y, -z) explicitly and then follows
`find_shortest_pos` / `get_assist_notice_with_gt` / `depth_detection` / `get_assist_notice` line by line."""

import collections
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsjax.evaluation import loop as EV
from ttsjax.evaluation.settings import stack_params, take_params
from ttsjax.sim import assistant as A
from ttsjax.sim import depth as depth_lib
from ttsjax.sim import detector
from ttsjax.sim.assistant import HINT_NONE, HINTS
from ttsjax.world import episodes

# ---- the independent transcription (pure Python, NED) ----------------------------------------------------


def to_ned(p):
    return [float(p[0]), -float(p[1]), -float(p[2])]


def ref_find_shortest_pos(cur_pos, traj):
    x, y = cur_pos[0], cur_pos[1]
    shortest, true_index = 99999, -1
    for i in range(len(traj)):
        pos = traj[i]
        d = math.sqrt((pos[0] - x) ** 2 + (pos[1] - y) ** 2)
        if d < shortest:
            shortest, true_index = d, i
    shortest = 99999
    for i in range(min(true_index, len(traj) - 1), len(traj)):
        pos = traj[i]
        d = math.sqrt((pos[0] - x) ** 2 + (pos[1] - y) ** 2)
        if (d < shortest and d > 3) or i == len(traj) - 1:
            return pos
    return None


def np_argmax(xs):
    """np.argmax on a short list: the first NaN if any, else the first maximum."""
    for i, v in enumerate(xs):
        if v != v:
            return i
    best = 0
    for i in range(1, len(xs)):
        if xs[i] > xs[best]:
            best = i
    return best


def ref_turn(pre_vec, cur_vec):
    p, c = pre_vec[0:2], cur_vec[0:2]
    dot = p[0] * c[0] + p[1] * c[1]
    v = dot / (math.sqrt(p[0] ** 2 + p[1] ** 2) + 1e-6) / (math.sqrt(c[0] ** 2 + c[1] ** 2) + 1e-6)
    angle = math.acos(v) * 180 / math.pi if -1.0 <= v <= 1.0 else float("nan")
    if angle > 20:
        cross = p[0] * c[1] - p[1] * c[0]
        return "right" if int(cross) > 0 else "left"
    return "cruise"


def ref_notice(frames_zup, ref_zup, down_depth):
    """`get_assist_notice_with_gt` for one episode with help given, in NED."""
    ep = [to_ned(f) for f in frames_zup]
    traj = [to_ned(r) for r in ref_zup]
    if len(ep) < 6:
        return "take off"
    pre_pos, cur_pos = ep[-6], ep[-1]
    shortest_pos = ref_find_shortest_pos(cur_pos, traj)
    pre_vec = [cur_pos[k] - pre_pos[k] for k in range(3)]
    cur_vec = [shortest_pos[k] - cur_pos[k] for k in range(3)]
    n = math.sqrt(sum(v * v for v in cur_vec))
    axis_ratio = [abs(v) / n for v in cur_vec] if n > 0 else [float("nan")] * 3
    last_pos = traj[-1]
    distance_to_end = math.sqrt((cur_pos[0] - last_pos[0]) ** 2 + (cur_pos[1] - last_pos[1]) ** 2)
    state = "cruise"
    if np_argmax(axis_ratio) == 2 or cur_vec[2] < 0 or distance_to_end < 10:
        if cur_vec[2] < -3:
            state = "take off"
        elif cur_vec[2] < 0:
            state = "take off" if down_depth < 7 else ref_turn(pre_vec, cur_vec)
        elif cur_vec[2] > 7 or distance_to_end < 10:
            state = "landing"
        else:
            state = ref_turn(pre_vec, cur_vec)
    else:
        state = ref_turn(pre_vec, cur_vec)
    return state


def ref_helps(detections):
    """`get_assist_notice`'s help per decision (always_help False) for one episode's judge_helps results."""
    dq, out = collections.deque(maxlen=9), []
    for det in detections:
        forced = not all([h for h in dq])
        helped = forced or det
        dq.append(helped)
        out.append(helped)
    return out


def ref_depth_detection(depth):
    """(K, H, W) views front, left, right, rear, down -> help from the central half (rows/cols H/4..3H/4)."""
    names = ["frontcamera", "leftcamera", "rightcamera", "rearcamera", "downcamera"]
    k, h, w = depth.shape
    helped = False
    for cid, name in enumerate(names):
        img = depth[cid][h // 4:3 * h // 4, w // 4:3 * w // 4]
        m = min(min(row) for row in img.tolist())
        if "down" in name and m < 7:
            helped = True
        elif ("left" in name or "right" in name) and m < 7:
            helped = True
        elif "front" in name and m < 10:
            helped = True
    return helped


# ---- random cases ----------------------------------------------------------------------------------------
P_PAD = 16


def _random_case(rng, kind):
    """(frames (F, 3), reference path (P, 3), down clearance), float32 values; `kind` forces an edge case."""
    n_pts = int(rng.integers(1, 12))
    steps = rng.normal(size=(n_pts - 1, 3)) * rng.choice([1.0, 5.0, 20.0, 60.0], size=(n_pts - 1, 1))
    steps[:, 2] *= rng.choice([0.0, 0.3, 1.0])
    if n_pts > 1 and rng.random() < 0.2:
        steps[rng.integers(0, n_pts - 1), :2] = 0.0                  # a pure vertical leg
    if n_pts > 2 and rng.random() < 0.1:
        steps[rng.integers(0, n_pts - 1)] = 0.0                      # a duplicated point (a tie)
    path = np.cumsum(np.concatenate([rng.uniform(-50, 50, (1, 3)), steps]), axis=0)
    anchor = path[rng.integers(0, n_pts)]
    cur = anchor + rng.normal(size=3) * rng.choice([0.5, 3.0, 15.0])
    if kind == "end":                     # nearest point = the last point, distance_to_end < 10
        cur = path[-1] + np.r_[rng.normal(size=2) * 3.0, rng.normal() * 8.0]
    elif kind == "vertical":              # pure climb / descent to the last point
        cur = path[-1] + np.r_[0.0, 0.0, rng.choice([-1, 1]) * rng.uniform(0.5, 15.0)]
    elif kind == "on_end":                # exactly on the last point: cur_vec = 0
        cur = path[-1].copy()
    move = rng.normal(size=3) * rng.choice([0.3, 2.0, 6.0])
    if kind == "hover":
        move = np.zeros(3)
    elif kind == "tiny":                  # |cross| < 1 with a large angle
        move = np.r_[rng.normal(size=2) * 0.03, 0.0]
    elif kind == "reverse":               # the target straight behind (anti-parallel): float32 rounds the
        d = rng.normal(size=2)            # cosine below -1 in ~7 % of these (the JAX version must clip)
        d /= np.linalg.norm(d)
        cur = np.r_[0.0, 0.0, cur[2]]
        path = np.array([np.r_[-d * rng.uniform(1, 200), cur[2]]])
        move = np.r_[d * rng.uniform(1, 50), 0.0]
    pre = cur - move
    n_dec = 0 if kind == "start" else int(rng.integers(1, 8))
    frames = np.concatenate([rng.normal(size=(5 * n_dec + 1, 3)) * 50.0])
    frames[-1] = cur
    if n_dec:
        frames[-6] = pre
    down = float(rng.choice([rng.uniform(0, 7), rng.uniform(7, 30), 7.0]))
    f32 = lambda a: np.asarray(a, np.float32).astype(np.float64)  # noqa: E731
    return f32(frames), f32(path), float(np.float32(down)), n_dec


@pytest.fixture(scope="module")
def cases():
    rng = np.random.default_rng(1234)
    kinds = ["plain"] * 10 + ["end", "vertical", "on_end", "hover", "tiny", "reverse", "start"]
    return [_random_case(rng, kinds[i % len(kinds)]) for i in range(2600)]


@pytest.fixture(scope="module")
def gt_batch():
    def one(position, prev, n_dec, path, valid, down):
        return A.gt_hint_index(position, prev, n_dec, path, valid, down)
    return jax.jit(jax.vmap(one))


def _jax_hints(gt_batch, cases):
    pos, prev, ndec, paths, valid, down = [], [], [], [], [], []
    for frames, path, d, n_dec in cases:
        pos.append(frames[-1])
        prev.append(frames[-6] if len(frames) >= 6 else frames[-1] + 100.0)   # unused at n_dec = 0
        ndec.append(n_dec)
        pad = np.full((P_PAD, 3), -1234.0)                                      # padding must be ignored
        pad[:len(path)] = path
        paths.append(pad)
        valid.append(np.arange(P_PAD) < len(path))
        down.append(d)
    f = lambda a: jnp.asarray(np.array(a), jnp.float32)  # noqa: E731
    out = gt_batch(f(pos), f(prev), jnp.asarray(ndec, jnp.int32), f(paths), jnp.asarray(np.array(valid)), f(down))
    return [HINTS[i] for i in np.asarray(out)]


def _cross_ned(frames, path):
    """The NED cross product of the horizontal last move and target direction (a right turn: > 0)."""
    pre, cur = to_ned(frames[-6]), to_ned(frames[-1])
    target = ref_find_shortest_pos(cur, [to_ned(r) for r in path])
    p, c = [cur[k] - pre[k] for k in range(2)], [target[k] - cur[k] for k in range(2)]
    return p[0] * c[1] - p[1] * c[0]


def test_gt_hint_and_jax_version_match_the_transcription_on_random_cases(cases, gt_batch):
    want = [ref_notice(fr.tolist(), p.tolist(), d) for fr, p, d, _ in cases]
    got_np = [A.gt_hint(fr, p, d) for fr, p, d, _ in cases]
    got_jax = _jax_hints(gt_batch, cases)
    bad_np = [i for i in range(len(cases)) if got_np[i] != want[i]]
    bad_jax = [i for i in range(len(cases)) if got_jax[i] != want[i]]
    assert not bad_np, [(i, got_np[i], want[i]) for i in bad_np[:5]]
    assert not bad_jax, [(i, got_jax[i], want[i]) for i in bad_jax[:5]]
    counts = collections.Counter(want)
    assert all(counts[h] >= 50 for h in ("take off", "landing", "left", "right", "cruise")), counts
    # the quirks are exercised: hovering -> "left"; a tiny move -> |cross| < 1 -> "left" (right turns included)
    kinds = ["plain"] * 10 + ["end", "vertical", "on_end", "hover", "tiny", "reverse", "start"]
    by_kind = collections.defaultdict(collections.Counter)
    for i, w in enumerate(want):
        by_kind[kinds[i % len(kinds)]][w] += 1
    assert by_kind["hover"]["left"] > 20 and by_kind["hover"]["right"] == 0, by_kind["hover"]
    assert sum(w == "left" and 0 < _cross_ned(fr, p) < 1 for (fr, p, _, n), w in zip(cases, want) if n) >= 20
    assert by_kind["start"] == {"take off": by_kind["start"].total()}
    assert by_kind["reverse"]["left"] > 20, by_kind["reverse"]
    assert by_kind["on_end"]["landing"] > 0 and by_kind["vertical"]["take off"] > 0


# ---- hand-built cases with known answers (z-up: facing +x, left is +y, right is -y) -----------------------


def _frames(pre, cur, n_dec=2):
    f = np.zeros((5 * n_dec + 1, 3))
    if n_dec:
        f[-6] = pre
    f[-1] = cur
    return f


def _both(pre, cur, path, down=50.0, n_dec=2):
    """(gt_hint, gt_hint_index) for a UAV that moved pre -> cur in the last decision."""
    got = A.gt_hint(_frames(pre, cur, n_dec), path, down)
    path = jnp.asarray(path, jnp.float32)
    idx = A.gt_hint_index(jnp.asarray(cur, jnp.float32), jnp.asarray(pre, jnp.float32), n_dec, path,
                          jnp.ones(path.shape[0], bool), jnp.float32(down))
    return got, HINTS[int(idx)]


FLY_X = ((0.0, 0.0, 10.0), (10.0, 0.0, 10.0))          # the last move: 10 m along +x, level


@pytest.mark.parametrize("path, down, want", [
    ([[0, 0, 10], [10, 0, 10], [20, -10, 10]], 50.0, "right"),                 # the path turns to -y: right
    ([[0, 0, 10], [10, 0, 10], [20, 10, 10]], 50.0, "left"),
    ([[0, 0, 10], [10, 0, 10], [40, 2, 10]], 50.0, "cruise"),                  # 3.8 degrees off: ahead
    ([[0, 0, 10], [10, 0, 10], [15, 0, 30], [100, 0, 30]], 50.0, "take off"),  # 20 m up, 5 ahead: vertical
    ([[0, 0, 10], [10, 0, 10], [30, 0, 12], [100, 0, 12]], 5.0, "take off"),   # 2 m up, ground close below
    ([[0, 0, 10], [10, 0, 10], [30, 0, 12], [100, 0, 12]], 50.0, "cruise"),    # 2 m up, clear: the turn rule
    ([[0, 0, 10], [10, 0, 10], [30, 30, 12], [100, 0, 12]], 50.0, "left"),     # ... toward +y
    ([[0, 0, 10], [10, 0, 10], [15, 0, 2], [100, 0, 2]], 50.0, "landing"),     # 8 m down, 5 ahead: vertical
    ([[0, 0, 10], [10, 0, 10], [14, 0, 5], [100, 0, 5]], 50.0, "cruise"),      # 5 m down: the turn rule
    ([[0, 0, 10], [10, 0, 10], [18, 0, 2], [100, 0, 2]], 50.0, "cruise"),      # 8 down, 8 ahead: a tie, x wins
    ([[0, 0, 10], [10, 0, 10], [16, 0, 10]], 50.0, "landing"),                 # 6 m from the end, level
    ([[0, 0, 10], [10, 0, 10], [16, 0, 12]], 50.0, "cruise"),                  # near the end but 2 m up, clear
])
def test_hand_built_hints(path, down, want):
    assert _both(*FLY_X, path, down) == (want, want)


def test_hand_built_quirks():
    path = [[0, 0, 10], [10, 0, 10], [20, -10, 10]]                  # a right turn ahead
    assert _both((10, 0, 10), (10, 0, 10), path) == ("left", "left")             # hovering: angle 90, cross 0
    assert _both((9.95, 0, 10), (10, 0, 10), path) == ("left", "left")           # cross_NED 0.5 -> int 0
    assert _both((9.8, 0, 10), (10, 0, 10), path) == ("right", "right")          # cross_NED 2.0 -> int 2
    assert _both(*FLY_X, path, n_dec=0) == ("take off", "take off")              # fewer than 6 frames
    assert A.gt_hint(np.zeros((5, 3)), path, 50.0) == "take off"
    # the target point: from the nearest point on, the first farther than 3 m horizontally (a point 2 m ahead
    # is skipped, so a path that turns right after it reads "right")
    assert _both(*FLY_X, [[10, 0, 10], [12, 0, 10], [20, -10, 10]]) == ("right", "right")
    # padding points of a padded path are not "the last point"
    idx = A.gt_hint_index(jnp.asarray([10.0, 0, 10]), jnp.asarray([0.0, 0, 10]), 2,
                          jnp.asarray([[10, 0, 10], [16, 0, 10], [500, 0, 10]], jnp.float32),
                          jnp.asarray([True, True, False]), jnp.float32(50.0))
    assert HINTS[int(idx)] == "landing"                                         # 6 m from the (valid) end
    # the straight-behind target: float64 reads 180 degrees -> a turn, cross 0 -> "left" (JAX clips, agrees)
    assert _both((0, 0, 10), (10, 0, 10), [[-20, 0, 10]]) == ("left", "left")
    assert _both((-31.959169387817383, -23.328601837158203, 10), (0, 0, 10),    # float32 cosine -1.0000001
                 [[-39.28239822387695, -28.674196243286133, 10.0]]) == ("left", "left")
    # a pure climb to the last point right above (distance_to_end 0): take off; 2 m below it, clear below:
    # the turn rule with cur_vec horizontally 0 -> angle 90 -> "left"
    assert _both((0, 0, 10), (10, 0, 10), [[10, 0, 30]]) == ("take off", "take off")
    assert _both((0, 0, 10), (10, 0, 10), [[10, 0, 12]]) == ("left", "left")
    assert _both((0, 0, 10), (10, 0, 10), [[10, 0, 12]], down=3.0) == ("take off", "take off")
    assert _both((0, 0, 10), (10, 0, 10), [[10, 0, 5]]) == ("landing", "landing")


def test_baseline_frames_and_levels():
    f = A.baseline_frames([[0, 0, 0], [5, 0, 0], [5, 5, 0]])
    assert f.shape == (11, 3)
    np.testing.assert_allclose(f[-1], [5, 5, 0])
    np.testing.assert_allclose(f[-6], [5, 0, 0])
    np.testing.assert_allclose(f[0], [0, 0, 0])
    assert {"L1", "L2", "L3", "none", "L1_lookahead", "L2_lookahead"} == set(A.LEVELS)
    assert A.LEVEL_RULES["L1"] == "gt" and A.LEVEL_RULES["L1_lookahead"] == "ahead"
    assert EV.EvalConfig().assistant == "L1"                                   # the baseline's hint by default
    EV.EvalConfig(assistant="L2")                                              # a valid level
    with pytest.raises(ValueError, match="prev_position"):
        A.stage_hint("L1", jnp.zeros(3), 0.0, 1, jnp.zeros((2, 3)), jnp.ones(2, bool), jnp.ones((5, 8, 8)))


# ---- L2 ---------------------------------------------------------------------------------------------------


def _l2_sequence(detections):
    hist, out = A.initial_help_history(), []
    for det in detections:
        helped = bool(A.l2_help(jnp.full((5, 8, 8), 50.0), jnp.bool_(det), hist))
        hist = A.push_help(hist, helped)
        out.append(helped)
    return out


def test_l2_deque_rule_is_the_code_literal():
    # nothing near, no target: the start is not helped (empty deque), then the unhelped decision forces help
    # for the next 9, then one unhelped again: helped except at decisions 0, 10, 20
    got = _l2_sequence([False] * 25)
    assert got == [i % 10 != 0 for i in range(25)]
    assert got == ref_helps([False] * 25)
    # a detection at the start: helped, then unhelped at 1 (nothing forces it), forced at 2..10, unhelped at 11
    seq = [True] + [False] * 12
    assert _l2_sequence(seq) == [True] * 1 + [False] + [True] * 9 + [False, True]
    rng = np.random.default_rng(7)
    for _ in range(20):
        seq = list(rng.random(30) < rng.uniform(0.05, 0.6))
        assert _l2_sequence(seq) == ref_helps(seq)


@pytest.mark.parametrize("view, value, helped", [
    (0, 9.9, True), (0, 10.0, False), (1, 6.9, True), (1, 7.0, False), (2, 6.9, True), (2, 7.1, False),
    (3, 0.5, False), (4, 6.9, True), (4, 7.0, False)])
def test_l2_depth_thresholds_per_view(view, value, helped):
    d = np.full((5, 8, 8), 50.0, np.float32)
    d[view, 3, 4] = value                      # inside the central half
    d[(view + 1) % 5, 0, 0] = 0.1              # outside the central half of another view: never counts
    assert ref_depth_detection(d) == helped
    got = bool(A.l2_help(jnp.asarray(d), jnp.bool_(False), A.initial_help_history()))
    assert got == helped
    assert bool(A.l2_help(jnp.asarray(d), jnp.bool_(True), A.initial_help_history()))      # target seen
    forced = A.initial_help_history().at[3].set(False)
    assert bool(A.l2_help(jnp.asarray(d), jnp.bool_(False), forced))
    hint = A.stage_hint("L2", jnp.asarray([10.0, 0, 10]), 0.0, 2, jnp.asarray([[10, 0, 10], [30, 0, 10.0]]),
                        jnp.ones(2, bool), jnp.asarray(d), prev_position=jnp.asarray([0.0, 0, 10]),
                        help_history=A.initial_help_history(), target_detected=jnp.bool_(False))
    assert HINTS[int(hint)] == ("cruise" if helped else "none")


# ---- the closed loop ---------------------------------------------------------------------------------------


def _closed_loop(level, n_decisions=6):
    cfg = EV.EvalConfig(proposer="fixed", p_max=1, s_max=1, engine="rigid", resolution=8, batch_size=2,
                        max_decisions=n_decisions, assistant=level, decision_time=3.0)
    ev = EV.Evaluator(cfg)
    env = ev.env
    eps_host = episodes.load_split("ci_ts")[:2]
    pads = env.pads(eps_host)
    slots = [env.load(e, i, pads) for i, e in enumerate(eps_host)]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    eps = stack(slots)
    state = stack([env.init(s, 0, i) for i, s in enumerate(slots)])
    params = take_params(stack_params([ev.default_params()]), jnp.zeros(2, jnp.int32))

    @jax.jit
    def step(eps, state):          # Evaluator.step_batch, also returning the observation
        state, keys = env.split_keys(state)
        obs = env.observe(eps, state)
        decision = jax.vmap(env.decide)(keys[:, 1], eps, obs, params)
        new, _, _ = env.act(keys[:, 2], eps, state, obs, decision, params)
        return new, obs

    logs = []
    for _ in range(n_decisions):
        before = state
        state, obs = step(eps, state)
        logs.append(jax.device_get((before.active, before.target_detected, obs.position, obs.hint, obs.depth,
                                    obs.yaw)))
    return eps_host, logs, eps, cfg


def _down_clearance(depth):
    k, h, w = depth.shape
    return float(np.clip(np.nan_to_num(depth[4], nan=0.0), 0, 100)[h // 4:3 * h // 4, w // 4:3 * w // 4].min())


def test_l1_gt_in_the_closed_loop_equals_the_rule_on_the_logged_positions():
    eps_host, logs, _, _ = _closed_loop("L1")
    checked = set()
    for b, ep in enumerate(eps_host):
        positions = []
        for active, _, pos, hint, depth, _ in logs:
            if not active[b]:
                break
            positions.append(pos[b])
            frames = A.baseline_frames(positions)
            want = ref_notice(frames.tolist(), A.densify(ep.reference_path).tolist(), _down_clearance(depth[b]))
            assert HINTS[int(hint[b])] == want, (b, len(positions))
            assert A.gt_hint(frames, A.densify(ep.reference_path), _down_clearance(depth[b])) == want
            checked.add(want)
        assert len(positions) >= 2
    assert len(checked) >= 2, checked          # more than the first decision's "take off"


def test_l2_gt_in_the_closed_loop_follows_the_deque_rule():
    eps_host, logs, eps, cfg = _closed_loop("L2", n_decisions=5)

    @jax.jit
    def seen_from(ep, pos, yaw):      # the stop detector's target_seen at a pose (what act stores)
        cam_pos, cam_mat = depth_lib.camera_frames(pos, yaw)
        return detector.detect(ep.geoms, ep.owner, ep.target, ep.distractors, ep.distractor_valid, pos, cam_pos,
                               cam_mat, jnp.float32(90.0), cfg.resolution, cfg.stop_range)[0]

    for b, ep in enumerate(eps_host):
        detections, hints, positions = [], [], []
        one = jax.tree.map(lambda a, b=b: a[b], eps)
        for k, (active, seen, pos, hint, depth, yaw) in enumerate(logs):
            if not active[b]:
                break
            assert bool(seen[b]) == (k > 0 and bool(seen_from(one, jnp.asarray(pos[b]), jnp.asarray(yaw[b]))))
            detections.append(ref_depth_detection(np.clip(np.nan_to_num(depth[b], nan=0.0), 0, 100)) or bool(seen[b]))
            hints.append(int(hint[b]))
            positions.append(pos[b])
        helps = ref_helps(detections)
        assert [h != HINT_NONE for h in hints] == helps
        for k, h in enumerate(hints):
            if helps[k]:
                frames = A.baseline_frames(positions[:k + 1])
                assert HINTS[h] == ref_notice(frames.tolist(), A.densify(ep.reference_path).tolist(),
                                              _down_clearance(logs[k][4][b]))


def test_the_baseline_rules_read_the_reference_resampled_every_metre():
    path = np.array([[0.0, 0, 5], [10, 0, 5], [10, 2.5, 5], [10, 2.5, 5]])     # a 10 m leg, a 2.5 m leg, a repeat
    d = A.densify(path)
    np.testing.assert_allclose(d[0], path[0])
    np.testing.assert_allclose(d[-1], path[-1])
    assert len(d) == 1 + 10 + 3 + 1                         # ceil(10 / 1) + ceil(2.5 / 1) pieces, the repeat kept
    assert np.linalg.norm(np.diff(d, axis=0), axis=1).max() <= 1.0 + 1e-12
    for corner in path:                                      # corners are kept exactly
        assert np.min(np.linalg.norm(d - corner, axis=1)) < 1e-12
    np.testing.assert_allclose(A.level_reference("L1", path), d)
    np.testing.assert_allclose(A.level_reference("L1_lookahead", path), path)   # the look-ahead interpolates itself
