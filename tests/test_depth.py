"""Depth: camera conventions, the JAX caster and the MuJoCo host backend against mujoco.mj_ray (C)."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ttsjax.sim import collision as C
from ttsjax.sim import depth as D
from ttsjax.world import scene as scene_lib

RES = 10


@pytest.fixture(scope="module")
def scene():
    g = C.random_geoms(0, 150, extent=100)
    m, d = D.build_host_model(g)
    return g, m, d


def _mj_ray_depth(m, d, pos, yaw, res=RES):
    gid = np.zeros(1, np.int32)
    rays = D.world_rays(np.asarray(pos, float), float(yaw), res, xp=np).reshape(-1, 3)
    t = np.array([mujoco.mj_ray(m, d, np.asarray(pos, float), r, None, 1, -1, gid) for r in rays])
    return np.where(t < 0, 100.0, np.minimum(t, 100.0)).reshape(5, res, res)


def _poses(g):
    """Open-air poses, poses inside geoms of every type, and poses right next to cylinders."""
    rng = np.random.default_rng(5)
    poses = [(np.array([*rng.uniform(-50, 50, 2), rng.uniform(1, 25)]), rng.uniform(-np.pi, np.pi))
             for _ in range(4)]
    for t in (2, 3, 5, 6):
        j = int(np.flatnonzero(g.type == t)[0])
        poses.append((g.pos[j] + 0.1, 0.3))  # inside
    for j in np.flatnonzero(g.type == 5)[:3]:
        offset = np.array([g.size[j, 0] + g.size[j, 1] + 2.0, 0.3, 0.2])
        poses.append((g.pos[j] + offset, math.pi))  # 2 m off the cylinder, the front view facing it
    return poses


def test_camera_conventions():
    pos, mat = D.camera_frames(jnp.array([1.0, 2.0, 3.0]), 0.5)
    mat = np.asarray(mat)
    heading = np.array([math.cos(0.5), math.sin(0.5), 0])
    np.testing.assert_allclose(np.asarray(pos), np.tile([1, 2, 3], (5, 1)))
    for v, look in enumerate([heading, [-heading[1], heading[0], 0], [heading[1], -heading[0], 0], -heading,
                              [0, 0, -1]]):
        np.testing.assert_allclose(-mat[v][:, 2], look, atol=1e-6)  # looks along camera -z
        np.testing.assert_allclose(mat[v].T @ mat[v], np.eye(3), atol=1e-6)
        assert np.linalg.det(mat[v]) > 0
    np.testing.assert_allclose(mat[4][:, 1], heading, atol=1e-6)  # down view: image up = heading
    np.testing.assert_allclose(mat[0][:, 1], [0, 0, 1], atol=1e-6)  # levelled
    dirs = D.pixel_directions(4)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1, atol=1e-12)
    assert dirs[0, 0, 0] < 0 and dirs[0, 0, 1] > 0  # top-left pixel: left and up
    k = D.camera_intrinsics(4)
    uvw = (k @ np.stack([dirs[..., 0], -dirs[..., 1], -dirs[..., 2]], -1).reshape(-1, 3).T).T
    uv = uvw[:, :2] / uvw[:, 2:]
    jj, ii = np.meshgrid(np.arange(4) + 0.5, np.arange(4) + 0.5)
    np.testing.assert_allclose(uv, np.column_stack([jj.ravel(), ii.ravel()]), atol=1e-9)


def test_backends_match_mj_ray(scene):
    g, m, d = scene
    dg = C.to_device_geoms(g, pad_to=160)
    jax_fn = jax.jit(D.make_depth_fn("jax", RES, chunk=8))
    host = D.DepthHost(RES, threads=2)
    host.register(7, g)
    mj_fn = jax.jit(D.make_depth_fn("mujoco", RES, host=host))
    hits_cyl = 0
    for pos, yaw in _poses(g):
        ref = _mj_ray_depth(m, d, pos, yaw)
        got = np.asarray(jax_fn(dg, jnp.asarray(pos, jnp.float32), yaw))
        assert np.abs(got - ref).max() <= 1e-3, (pos, yaw, np.abs(got - ref).max())
        got_host = np.asarray(mj_fn(7, pos, yaw))
        assert np.abs(got_host - ref).max() <= 1e-3
        np.testing.assert_allclose(D.render_depth_host(m, d, pos, yaw, RES), ref, atol=1e-3)
        gid = np.zeros(1, np.int32)
        fwd = D.world_rays(pos, yaw, RES, xp=np)[0, RES * RES // 2 + RES // 2]
        mujoco.mj_ray(m, d, pos, fwd, None, 1, -1, gid)
        hits_cyl += int(gid[0] > 0 and g.type[gid[0] - 1] == 5)
    assert hits_cyl >= 2  # the cylinder poses really look at cylinders
    host.close()


def test_culling_changes_no_pixel(scene):
    g = scene[0]
    dg = C.stack_device_geoms([g] * 12, pad_to=170)
    rng = np.random.default_rng(9)
    pos = jnp.asarray(np.column_stack([rng.uniform(-50, 50, (12, 2)), rng.uniform(0.5, 30, 12)]), jnp.float32)
    yaw = jnp.asarray(rng.uniform(-np.pi, np.pi, 12), jnp.float32)
    culled = jax.jit(jax.vmap(D.make_depth_fn("jax", 16, chunk=4, slots=2)))(dg, pos, yaw)
    view_only = jax.jit(jax.vmap(D.make_depth_fn("jax", 16, chunk=8, tiles=1)))(dg, pos, yaw)
    full = jax.jit(jax.vmap(D.make_depth_fn("jax", 16, cull=False)))(dg, pos, yaw)
    assert np.abs(np.asarray(culled) - np.asarray(full)).max() <= 1e-6
    assert np.abs(np.asarray(view_only) - np.asarray(full)).max() <= 1e-6
    # lax.map (no vmap) compiles a different program: culled vs unculled again bitwise-close, and within
    # float32 rounding (a few ulp at 100 m) of the vmapped result
    mapped = jax.jit(D.map_episodes(D.make_depth_fn("jax", 16, chunk=4, slots=2), batch_size=1))(dg, pos, yaw)
    mapped_full = jax.jit(D.map_episodes(D.make_depth_fn("jax", 16, cull=False)))(dg, pos, yaw)
    assert np.abs(np.asarray(mapped) - np.asarray(mapped_full)).max() <= 1e-6
    assert np.abs(np.asarray(mapped) - np.asarray(full)).max() <= 1e-4
    assert 0.05 < float((culled < 100).mean()) < 0.95


def test_mujoco_backend_one_host_call_per_batch(scene, monkeypatch):
    g = scene[0]
    host = D.DepthHost(RES, threads=2)
    for i in range(4):
        host.register(i, g.select(slice(0, 100 + 10 * i)))
    calls = []
    render = host.render
    monkeypatch.setattr(host, "render", lambda *a: calls.append(1) or render(*a))
    fn = jax.jit(jax.vmap(D.make_depth_fn("mujoco", RES, host=host)))
    pos = jnp.array([[0.0, 0, 10], [5, 5, 20], [-20, 3, 4], [10, -10, 30]])
    out = fn(jnp.arange(4), pos, jnp.zeros(4))
    assert out.shape == (4, 5, RES, RES) and len(calls) == 1
    for i in range(4):
        m, d = D.build_host_model(g.select(slice(0, 100 + 10 * i)))
        np.testing.assert_allclose(np.asarray(out[i]), D.render_depth_host(m, d, pos[i], 0.0, RES), atol=1e-6)
    with pytest.raises(Exception, match="never registered"):
        host.render(np.array([99]), np.zeros((1, 3)), np.zeros(1))
    host.close()


def test_ground_only_and_unknown_backend():
    empty = C.to_device_geoms(scene_lib.Geoms.empty(), pad_to=4)
    depth = np.asarray(D.make_depth_fn("jax", 8)(empty, jnp.array([0.0, 0, 10]), 0.0))
    np.testing.assert_allclose(depth[4].min(), 10 / np.abs(D.pixel_directions(8)[..., 2]).max(), rtol=1e-5)
    assert depth[0, 0].max() == 100  # top rows of the front view see the sky
    with pytest.raises(ValueError, match="valid"):
        D.make_depth_fn("optix")


def test_no_geoms_at_all():
    none = C.to_device_geoms(scene_lib.Geoms.empty())
    depth = np.asarray(D.make_depth_fn("jax", 4)(none, jnp.array([0.0, 0, 10]), 0.0))
    assert depth.shape == (5, 4, 4) and depth[4].max() < 100
    traj = jnp.array([[0.0, 0, 2], [0, 0, 1], [0, 0, 0.2]])
    assert int(C.first_collision(none, traj, 0.4)) == 2
