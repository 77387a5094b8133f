"""Collisions: device geoms, signed distance against MuJoCo C, exact culling in first_collision."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ttsjax.sim import collision as C
from ttsjax.world import scene as scene_lib

R = 0.4


@pytest.fixture(scope="module")
def scene():
    g = C.random_geoms(0, 80, extent=60)
    m = mujoco.MjModel.from_xml_string(C.mujoco_xml(g, R))
    return g, m, mujoco.MjData(m)


def test_to_device_geoms_pads_and_validates(scene):
    g = scene[0]
    dg = C.to_device_geoms(g, pad_to=100)
    dg.validate()
    assert dg.count == 100 and dg.type.dtype == jnp.int32
    assert bool(dg.valid[:80].all()) and not bool(dg.valid[80:].any())
    assert float(jnp.min(dg.pos[80:])) >= 1e5 and float(jnp.max(dg.radius[80:])) == 0
    np.testing.assert_allclose(np.asarray(dg.radius[:80]), g.bounding_radius(), rtol=1e-6)
    with pytest.raises(ValueError, match="pad_to"):
        C.to_device_geoms(g, pad_to=10)
    batch = C.stack_device_geoms([g, g.select(slice(0, 5))], pad_to=90)
    assert batch.pos.shape == (2, 90, 3) and int(batch.valid[1].sum()) == 5
    with pytest.raises(ValueError):
        C.stack_device_geoms([g], pad_to=50)


def test_hand_built_distances():
    g = scene_lib.Geoms(type=np.array([6, 2, 5, 3], np.int32),
                        pos=np.array([[0, 0, 5], [10, 0, 5], [20, 0, 5], [30, 0, 5.0]]),
                        quat=np.tile([1.0, 0, 0, 0], (4, 1)), size=np.array([[1, 2, 3], [1, 0, 0], [1, 2, 0],
                                                                           [1, 2, 0.0]]),
                        rgba=np.ones((4, 4)), category=np.zeros(4, np.int32))
    dg = C.to_device_geoms(g)
    sd = np.asarray(C.signed_distance(dg, jnp.array([0.0, 0, 10]), 0.5))
    np.testing.assert_allclose(sd[0], 10 - 8 - 0.5, atol=1e-6)
    sd = np.asarray(C.signed_distance(dg, jnp.array([0.0, 0, 5]), 0.5))
    np.testing.assert_allclose(sd[0], -1.5, atol=1e-6)  # inside: deepest face distance
    sd = np.asarray(C.signed_distance(dg, jnp.array([30.0, 0, 9]), 0.0))
    np.testing.assert_allclose(sd[3], 1.0, atol=1e-6)  # above the capsule's end sphere
    assert float(C.ground_distance(jnp.array([0.0, 0, 2]), 0.5)) == 1.5


def _uav_at(m, d, p):
    d.qpos[:3] = p
    mujoco.mj_kinematics(m, d)


def test_signed_distance_matches_mj_geomDistance(scene):
    g, m, d = scene
    uav = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "uav")
    dg = C.to_device_geoms(g, pad_to=96)
    rng = np.random.default_rng(1)
    sd_fn = jax.jit(C.signed_distance)
    errs, negative, types = [], 0, set()
    for _ in range(120):
        j = int(rng.integers(len(g)))
        p = g.pos[j] + rng.normal(size=3) * g.bounding_radius()[j] * 0.6  # near, often inside
        _uav_at(m, d, p)
        sd = np.asarray(sd_fn(dg, jnp.asarray(p, jnp.float32), R))
        ref = mujoco.mj_geomDistance(m, d, uav, j + 1, 100.0, None)  # geom 0 is the ground
        errs.append(abs(ref - sd[j]))
        negative += ref < 0
        types.add(int(g.type[j]))
    assert max(errs) <= 1e-4, max(errs)
    assert negative >= 20 and types == {2, 3, 5, 6}
    assert bool((sd_fn(dg, jnp.zeros(3), R)[80:] >= 1e8).all())


def test_collision_yes_no_matches_mj_collision(scene):
    g, m, d = scene
    dg = C.to_device_geoms(g)
    rng = np.random.default_rng(2)
    clear_fn = jax.jit(C.min_clearance)
    checked = collided = 0
    for _ in range(200):
        p = np.array([*rng.uniform(-30, 30, 2), rng.uniform(0.1, 15)])
        _uav_at(m, d, p)
        mujoco.mj_collision(m, d)
        c = float(clear_fn(dg, jnp.asarray(p, jnp.float32), R))
        if abs(c) < 1e-4:
            continue
        mj_hit = any(d.contact.dist[k] < 0 for k in range(d.ncon))
        assert mj_hit == (c < 0), (p, c)
        checked += 1
        collided += mj_hit
    assert checked > 150 and 10 < collided < checked - 10


def test_first_collision_culling_never_changes_result():
    g = C.random_geoms(4, 300, extent=300)
    dg = C.stack_device_geoms([g] * 64, pad_to=320)
    rng = np.random.default_rng(3)
    start = np.column_stack([rng.uniform(-150, 150, (64, 2)), rng.uniform(0.5, 20, 64)])
    vel = rng.normal(size=(64, 1, 3)) * 4
    t = np.linspace(0, 5, 50)[None, :, None]
    traj = jnp.asarray(start[:, None] + vel * t, jnp.float32)  # (64, 50, 3), some through the ground
    culled = jax.jit(jax.vmap(lambda g_, p: C.first_collision(g_, p, R, chunk=4)))(dg, traj)
    full = jax.jit(jax.vmap(lambda g_, p: C.first_collision_unculled(g_, p, R)))(dg, traj)
    np.testing.assert_array_equal(np.asarray(culled), np.asarray(full))
    assert 5 < int((culled >= 0).sum()) < 60  # both outcomes are exercised
    # the reference agrees with a per-step min_clearance loop
    clear = jax.vmap(jax.vmap(C.min_clearance, (None, 0, None)), (0, 0, None))(dg, traj, R)
    hit = np.asarray(clear) < 0
    expect = np.where(hit.any(1), hit.argmax(1), -1)
    np.testing.assert_array_equal(np.asarray(full), expect)
