"""Learned navigators: demonstrations, the CMA policy, its training and checkpoint, the CMA proposer."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsjax.policy.learned import cma, demos, train
from ttsjax.policy.learned.proposer import CMAProposer
from ttsjax.policy.proposers import EpisodeInfo, Observation
from ttsjax.sim import depth as depth_lib
from ttsjax.sim import frames
from ttsjax.world import text

SMALL = dict(dim=32, heads=2, hidden=64, cnn_channels=(8, 16, 16), components=3)


@pytest.fixture(scope="module")
def data():
    return demos.build_demos(demos.DemoConfig(n_episodes=4, n_on=3, n_off=3, chunk_episodes=4, val_fraction=0.25),
                             log=None)


@pytest.fixture(scope="module")
def model_cfg():
    return cma.CMAConfig(vocab_size=len(text.vocabulary()), **SMALL)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory, model_cfg):
    d = tmp_path_factory.mktemp("cma")
    train.save_checkpoint(d, model_cfg, cma.init_params(model_cfg, jax.random.PRNGKey(1)))
    return d


def test_frames_and_expert_label_by_hand():
    path = np.array([[0.0, 0, 10], [10, 0, 10], [10, 10, 10]])
    # nearest point to (3, 1, 10) is arc 3; 8 m further is arc 11 = (10, 1, 10)
    np.testing.assert_allclose(demos.expert_waypoint(path, np.array([3.0, 1, 10])), [10, 1, 10], atol=1e-9)
    np.testing.assert_allclose(demos.expert_waypoint(path, np.array([9.0, 9, 10])), [10, 10, 10])  # clipped
    # body frame: x forward, y left, z up. Facing +y (yaw 90 deg): world +y is forward, world -x is left.
    b = frames.world_to_body(np.array([7.0, 1, 2]), math.pi / 2, xp=np)
    np.testing.assert_allclose(b, [1, -7, 2], atol=1e-9)
    np.testing.assert_allclose(frames.body_to_world(b, math.pi / 2, xp=np), [7, 1, 2], atol=1e-9)
    assert demos.path_heading(np.array([[0.0, 0, 5], [0, 0, 14], [0, 9, 14]]), 1.0, 0.0) == pytest.approx(math.pi / 2)


def _label_by_walk(path, point, ahead=8.0):
    """Independent transcription of the label rule: project `point` onto each segment, take the nearest
    projection (the first on ties), then walk `ahead` metres of arc length further (stop at the last point)."""
    path = [np.asarray(q, float) for q in path]
    best_d, best_s, run = math.inf, 0.0, 0.0
    for a, b in zip(path[:-1], path[1:]):
        ln = float(np.linalg.norm(b - a))
        t = 0.0 if ln == 0 else min(1.0, max(0.0, float(np.dot(point - a, b - a)) / ln ** 2))
        d = float(np.linalg.norm(a + t * (b - a) - point))
        if d < best_d:
            best_d, best_s = d, run + t * ln
        run += ln
    goal, run = best_s + ahead, 0.0
    for a, b in zip(path[:-1], path[1:]):
        ln = float(np.linalg.norm(b - a))
        if ln > 0 and run + ln >= goal:
            return a + (goal - run) / ln * (b - a)
        run += ln
    return path[-1]


def _down_clearance(depth16):
    """The down view's (index 4) minimum depth over the central half of each axis (rows/cols 4..11 of 16),
    NaN -> 0 m, clipped to [0, 100] m: the baseline's central-RoI minimum, in plain NumPy."""
    d = np.nan_to_num(np.asarray(depth16, np.float64)[4, 4:12, 4:12], nan=0.0)
    return float(np.clip(d, 0.0, 100.0).min())


def test_demos_shapes_and_labels(data):
    n = 4 * 7
    assert data["depth"].shape == (n, 5, 16, 16) and data["instruction"].shape == (n, 64)
    for k in ("position", "bearing", "label", "prev_position"):
        assert data[k].shape == (n, 3)
    assert np.isfinite(data["depth"].astype(np.float32)).all() and (data["depth"] > 0).all()
    assert list(data["kind"][:7]) == [0, 1, 1, 1, 2, 2, 2]
    assert data["is_val"].sum() == 7                      # one of the four episodes held out, all its poses
    from ttsjax.world import episodes
    eps = episodes.load_split("train")
    for i in range(n):
        ep = eps[data["episode"][i]]
        pos = data["position"][i].astype(float)
        wp = _label_by_walk(ep.reference_path, pos)
        c, s = math.cos(data["yaw"][i]), math.sin(data["yaw"][i])
        v = wp - pos
        np.testing.assert_allclose(data["label"][i], [c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]], atol=1e-3)
    np.testing.assert_allclose(data["position"][0], eps[0].start_pos, atol=1e-5)
    np.testing.assert_array_equal(data["instruction"][0], text.encode(eps[0].instruction))
    # deterministic from the seed
    again = demos.build_demos(demos.DemoConfig(n_episodes=1, n_on=3, n_off=3, chunk_episodes=4), log=None)
    np.testing.assert_array_equal(again["label"], data["label"][:7])
    np.testing.assert_array_equal(again["hint"], data["hint"][:7])


def test_demo_hints_are_the_baselines_l1(data):
    """Each demo hint (level "L1", computed in JAX as the evaluator does) equals the host NumPy rule
    `assistant.gt_hint` on the frames [prev x5, pose] (6 frames: frame -6 is the previous position), the dense
    reference and the down view's central minimum depth taken from the stored depth; decision 0 -> take off."""
    from ttsjax.sim import assistant
    from ttsjax.world import episodes
    eps = episodes.load_split("train")
    kind, n_dec = data["kind"], data["n_decisions"]
    np.testing.assert_array_equal(n_dec, (kind != 0).astype(int))
    start = kind == 0
    np.testing.assert_array_equal(data["prev_position"][start], data["position"][start])
    assert (data["hint"][start] == assistant.HINT_TAKEOFF).all()
    # prev_mode "heading" (the default): the last move is 5-10 m along the pose's yaw, N(0, 1 m) noise per axis
    move = (data["position"] - data["prev_position"])[~start].astype(float)
    yaw = data["yaw"][~start].astype(float)
    along = move[:, 0] * np.cos(yaw) + move[:, 1] * np.sin(yaw)
    across = -move[:, 0] * np.sin(yaw) + move[:, 1] * np.cos(yaw)
    assert (along > 5.0 - 4.0).all() and (along < 10.0 + 4.0).all() and (np.abs(across) < 4.0).all()
    assert 5.0 < along.mean() < 10.0
    checked = 0
    for i in np.flatnonzero(~start):
        ep = eps[data["episode"][i]]
        clearance = _down_clearance(data["depth"][i])
        if abs(clearance - assistant.GT_DOWN_CLEARANCE) < 0.02:   # float16 storage could flip the 7 m test
            continue
        frames_ = np.stack([data["prev_position"][i]] * 5 + [data["position"][i]]).astype(float)
        want = assistant.gt_hint(frames_, assistant.densify(ep.reference_path), clearance)
        assert assistant.HINTS[data["hint"][i]] == want, (i, want)
        checked += 1
    assert checked >= 20
    assert len(set(data["hint"][~start].tolist())) >= 3     # not a vacuous check: several hints occur
    assert not np.array_equal(data["hint"], data["hint_lookahead"])   # the legacy hint is a different rule


def test_previous_positions_by_hand():
    """The previous decision's position, noise off: "heading" d m behind along the yaw (height: the path's climb
    over d), "path" d m of arc back on the path plus u times the pose's offset; the start keeps its position."""
    from types import SimpleNamespace
    ep = SimpleNamespace(reference_path=np.array([[0.0, 0, 10], [30, 0, 10], [30, 0, 40]]))
    pos = np.array([[0.0, 0, 10], [20, 0, 10], [22, 3, 9], [30, 0, 25]])      # start, on, off, on (climbing)
    base = np.array([[0.0, 0, 10], [20, 0, 10], [20, 0, 10], [30, 0, 25]])
    arc = np.array([0.0, 20.0, 20.0, 45.0])
    yaw = np.array([0.0, math.pi / 2, 0.0, math.pi])
    kind = np.array([0, 1, 2, 1])
    for mode in ("heading", "path"):
        cfg = demos.DemoConfig(prev_noise=0.0, prev_mode=mode)
        prev, prev_base, n_dec = demos.previous_positions(ep, 7, cfg, pos, base, yaw, kind, arc)
        np.testing.assert_array_equal(n_dec, [0, 1, 1, 1])
        np.testing.assert_array_equal(prev[0], pos[0])
        rng = np.random.default_rng([0, 7, 1])                 # the documented stream: d, u, 2 noise draws
        for k in (1, 2, 3):
            d, u = rng.uniform(5.0, 10.0), rng.uniform()
            rng.normal(0.0, 0.0, 2)
            # arc 20 - d lies on the first (level) segment; arc 45 - d on the vertical one (x 30, z 10 + 15 - d)
            back = np.array([arc[k] - d, 0.0, 10.0]) if k < 3 else np.array([30.0, 0.0, 25.0 - d])
            if mode == "heading":
                step = np.array([d * math.cos(yaw[k]), d * math.sin(yaw[k]), base[k][2] - back[2]])
                np.testing.assert_allclose(prev[k], pos[k] - step, atol=1e-9)
                np.testing.assert_allclose(prev_base[k], base[k] - step, atol=1e-9)
            else:
                np.testing.assert_allclose(prev_base[k], back, atol=1e-9)
                np.testing.assert_allclose(prev[k], back + u * (pos[k] - base[k]), atol=1e-9)
    with pytest.raises(ValueError, match="prev_mode"):
        demos.previous_positions(ep, 7, demos.DemoConfig(prev_mode="nope"), pos, base, yaw, kind, arc)


def test_label_check_by_hand():
    # train: hint 3 -> labels (1,0,0), (3,0,0) (mean (2,0,0)); hint 5 -> (0,2,0), (0,4,0) (mean (0,3,0))
    # val: hint 3 with label (2,1,0) (lookup error 1), hint 5 with (0,3,2) (error 2); constant = (1, 1.5, 0)
    label = np.array([[1, 0, 0], [3, 0, 0], [0, 2, 0], [0, 4, 0], [2, 1, 0], [0, 3, 2]], np.float32)
    hint = np.array([3, 3, 5, 5, 3, 5])
    d = {"label": label, "hint": hint, "hint_lookahead": np.array([1, 1, 1, 1, 1, 1]),
         "is_val": np.array([0, 0, 0, 0, 1, 1], bool)}
    r = train.label_check(d)
    assert r["lookup[hint]"]["err_m"] == pytest.approx(1.5)
    assert r["lookup[hint]"]["dir_err_deg"] == pytest.approx(math.degrees(math.atan(0.5)) / 2)
    sse_const = (1 + 0.25) + (1 + 2.25 + 4)
    assert r["lookup[hint]"]["r2"] == pytest.approx(1 - 5 / sse_const)
    assert r["constant"]["err_m"] == pytest.approx((math.sqrt(1.25) + math.sqrt(7.25)) / 2)
    # one hint value everywhere: the lookup is the constant
    assert r["lookup[hint_lookahead]"]["err_m"] == pytest.approx(r["constant"]["err_m"])
    assert r["lookup[hint_lookahead]"]["r2"] == pytest.approx(0.0, abs=1e-12)


def test_demos_refuse_eval_splits():
    with pytest.raises(ValueError, match="train"):
        demos.build_demos(demos.DemoConfig(n_episodes=1), split="ts")


def test_training_steps_lower_the_loss(data, model_cfg):
    tcfg = train.TrainConfig(steps=12, batch_size=16, lr=3e-3, warmup=2)
    opt, step, evaluate = train.make_fns(model_cfg, tcfg)
    inputs = {k: jnp.asarray(v[:16]) for k, v in train.model_inputs(data).items()}
    params = cma.init_params(model_cfg, jax.random.PRNGKey(0))
    state = opt.init(params)
    key = jax.random.PRNGKey(3)
    losses = []
    for _ in range(12):
        params, state, loss = step(params, state, inputs, key)      # same batch and key: a fixed objective
        losses.append(float(loss))
    assert losses[-1] < losses[0] - 0.5, losses


def test_checkpoint_round_trip(tmp_path, data, model_cfg):
    params = cma.init_params(model_cfg, jax.random.PRNGKey(5))
    train.save_checkpoint(tmp_path, model_cfg, params)
    cfg2, params2 = train.load_checkpoint(tmp_path)
    assert cfg2 == model_cfg
    x = train.model_inputs(data)
    args = (x["depth"][:3], x["instruction"][:3], x["hint"][:3], x["bearing_body"][:3], x["altitude"][:3],
            np.zeros((3, 3), np.float32), np.zeros(3, np.int32))
    a = cma.CMAPolicy(model_cfg).apply({"params": params}, *args)
    b = cma.CMAPolicy(cfg2).apply({"params": params2}, *args)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(train.CheckpointMissing, match="experiments/train_cma.py") as e:
        CMAProposer(checkpoint_dir=str(tmp_path / "nope"))
    assert str(tmp_path / "nope") in str(e.value)
    with pytest.raises(train.CheckpointMissing, match="train_cma"):
        train.load_checkpoint(tmp_path / "nope")


def _obs(data, i):
    pos = jnp.asarray(data["position"][i])
    yaw = jnp.asarray(data["yaw"][i])
    cam_pos, cam_mat = depth_lib.camera_frames(pos, yaw)
    return Observation(position=pos, yaw=yaw, depth=jnp.asarray(data["depth"][i], jnp.float32), cam_pos=cam_pos,
                       cam_mat=cam_mat, fovy=jnp.float32(90.0), step=jnp.int32(0),
                       hint=jnp.int32(data["hint"][i]), bearing=jnp.asarray(data["bearing"][i]),
                       instruction=jnp.asarray(data["instruction"][i], jnp.int32))


def _runner(prop, info):
    @jax.jit
    def run(keys, obs, params):
        c, t = jax.vmap(lambda k, o: prop.propose(k, o, info, params))(keys, obs)
        r, t2 = jax.vmap(lambda k, o, cc: prop.refine(k, o, info, params, cc, 1))(keys, obs, c)
        return c, t, r, t2
    return run


def test_proposer_jit_vmap_greedy_and_sampling(data, ckpt):
    info = EpisodeInfo(target=jnp.zeros(3), distractors=jnp.zeros((4, 3)), distractor_valid=jnp.zeros(4, bool))
    obs = jax.tree.map(lambda *a: jnp.stack(a), *[_obs(data, i) for i in range(4)])
    for greedy in (False, True):
        prop = CMAProposer(checkpoint_dir=str(ckpt), greedy=greedy)
        params = prop.default_params()

        run = _runner(prop, info)
        keys = jax.random.split(jax.random.PRNGKey(0), 4)
        c, t, r, t2 = run(keys, obs, params)
        assert c.shape == (4, 3) and r.shape == (4, 3) and t.shape == (4,) and t.dtype == jnp.int32
        assert np.isfinite(np.asarray(c)).all() and np.isfinite(np.asarray(r)).all()
        assert (np.asarray(t) == 0).all() and (np.asarray(t2) == 0).all()
        step = np.linalg.norm(np.asarray(c - obs.position), axis=-1)
        assert (step <= prop.step_max + 1e-3).all()
        c2, _, r2, _ = run(jax.random.split(jax.random.PRNGKey(9), 4), obs, params)
        if greedy:
            np.testing.assert_array_equal(np.asarray(c), np.asarray(c2))
            np.testing.assert_array_equal(np.asarray(r), np.asarray(r2))
        else:
            assert not np.allclose(np.asarray(c), np.asarray(c2))
