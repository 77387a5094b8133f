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


def test_demos_shapes_and_labels(data):
    n = 4 * 7
    assert data["depth"].shape == (n, 5, 16, 16) and data["instruction"].shape == (n, 64)
    for k in ("position", "bearing", "label"):
        assert data[k].shape == (n, 3)
    assert np.isfinite(data["depth"].astype(np.float32)).all() and (data["depth"] > 0).all()
    assert list(data["kind"][:7]) == [0, 1, 1, 1, 2, 2, 2]
    assert data["is_val"].sum() == 7                      # one of the four episodes held out, all its poses
    from ttsjax.world import episodes
    eps = episodes.load_split("train")
    for i in range(n):
        ep = eps[data["episode"][i]]
        wp = demos.expert_waypoint(np.asarray(ep.reference_path, float), data["position"][i].astype(float))
        want = frames.world_to_body(wp - data["position"][i], data["yaw"][i], xp=np)
        np.testing.assert_allclose(data["label"][i], want, atol=1e-3)
    np.testing.assert_allclose(data["position"][0], eps[0].start_pos, atol=1e-5)
    np.testing.assert_array_equal(data["instruction"][0], text.encode(eps[0].instruction))
    # deterministic from the seed
    again = demos.build_demos(demos.DemoConfig(n_episodes=1, n_on=3, n_off=3, chunk_episodes=4), log=None)
    np.testing.assert_array_equal(again["label"], data["label"][:7])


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
