"""The baseline detector's culled ray tests (`detector.object_views`, what `detect_baseline` runs) against the
brute-force reference (`detector.object_view`: every ray against every geom), field by field and bit for bit:
on real episodes' geoms from random camera poses near their objects, and on hand-built scenes that need the
pass loop (more candidates than a chunk), ties between geoms, and degenerate rays."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SHIPPED_COMPILE

from ttsjax.evaluation import protocol
from ttsjax.evaluation.env import Environment
from ttsjax.evaluation.settings import EvalConfig
from ttsjax.sim import collision, depth, detector
from ttsjax.sim.detector import DetectorObjects, DetectorParams
from ttsjax.sim.quadrotor import QuadParams
from ttsjax.world import episodes
from ttsjax.world.scene import Geoms

VIEWS = jnp.array(detector.STOP_VIEWS)
FIELDS = ("visible", "box_w", "box_h", "kept", "centre_depth", "prob")


def _reference(geoms, owner, objs, cam_pos, cam_mat, peak, params, stop_range):
    """(N, V) ObjectView from `object_view` per object and view (brute force)."""
    def per_object(i, pts, pv, size, centre, pk):
        return jax.vmap(lambda c, m, dn: detector.object_view(geoms, owner, i, pts, pv, size, centre, c, m, dn, pk,
                                                              params, stop_range))(cam_pos, cam_mat, VIEWS == 4)
    return jax.vmap(per_object)(jnp.arange(objs.points.shape[0]), objs.points, objs.points_valid, objs.size,
                                objs.centre, peak)


def _pair(point_chunk=detector.POINT_CHUNK, centre_chunk=detector.CENTRE_CHUNK):
    """jitted (culled, reference) over a batch of (geoms, owner, objs, pos, yaw)."""
    def one(culled, geoms, owner, objs, pos, yaw):
        cam_pos, cam_mat = depth.camera_frames(pos, yaw)
        peak = jnp.linspace(0.9, 0.3, objs.points.shape[0])
        args = (geoms, owner, objs, cam_pos[VIEWS], cam_mat[VIEWS])
        if culled:
            return detector.object_views(*args, VIEWS == 4, peak, DetectorParams(), 18.0, point_chunk, centre_chunk)
        return _reference(*args, peak, DetectorParams(), 18.0)
    # compiled as users' programs are (the suite's XLA_FLAGS turn LLVM's optimizations off, tests/conftest.py:
    # there the two programs round the centre depth differently in the last bit)
    return tuple(jax.jit(jax.vmap(lambda *a, c=c: one(c, *a)), compiler_options=SHIPPED_COMPILE) for c in (True, False))


def _assert_same(culled, ref):
    for f in FIELDS:
        a, b = np.asarray(getattr(culled, f)), np.asarray(getattr(ref, f))
        assert np.array_equal(a, b), (f, np.argwhere(a != b)[:5])


@pytest.fixture(scope="module")
def real_batch():
    """24 ts episodes as the loop loads them (baseline protocol), and their detector objects."""
    eps = episodes.load_split("ts")[:24]
    cfg = EvalConfig(batch_size=24, engine="rigid", **protocol.PROTOCOLS["baseline"]["config"])
    env = Environment(cfg, QuadParams(), proposer=None)
    pads = env.pads(eps)
    arrays = [env.load(e, i, pads) for i, e in enumerate(eps)]
    batch = jax.tree.map(lambda *a: jnp.asarray(np.stack(a)), *arrays)
    return batch, jax.vmap(env._objects)(batch)


def test_culled_views_equal_the_brute_force_on_real_episodes(real_batch):
    batch, objs = real_batch
    b = batch.owner.shape[0]
    rng = np.random.default_rng(7)
    fast, ref = _pair()
    small_fast, _ = _pair(point_chunk=2, centre_chunk=1)      # many passes per group: the pass loop
    seen = hidden = 0
    for _ in range(6):
        # a camera 1-60 m from a random object (target or distractor), 1-40 m up, looking about at it
        which = rng.integers(0, objs.centre.shape[1], b)
        centre = np.asarray(objs.centre)[np.arange(b), which]
        ang, r = rng.uniform(0, 2 * np.pi, b), rng.uniform(1, 60, b)
        pos = centre + np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros(b)], 1)
        pos[:, 2] = rng.uniform(1, 40, b)
        yaw = np.arctan2(centre[:, 1] - pos[:, 1], centre[:, 0] - pos[:, 0]) + rng.normal(0, 0.6, b)
        args = (batch.geoms, batch.owner, objs, jnp.asarray(pos, jnp.float32), jnp.asarray(yaw, jnp.float32))
        expected = ref(*args)
        _assert_same(fast(*args), expected)
        _assert_same(small_fast(*args), expected)
        v = np.asarray(expected.visible)
        seen += int((v > 0).sum())
        hidden += int(((v > 0) & (v < 1)).sum())
    assert seen > 100 and hidden > 10      # the poses exercise visibility and occlusion, not only empty views


def _boxes(centres, halves, owner):
    n = len(centres)
    g = Geoms(type=np.full(n, 6, np.int32), pos=np.asarray(centres, float), quat=np.tile([1.0, 0, 0, 0], (n, 1)),
              size=np.asarray(halves, float).reshape(n, 3), rgba=np.ones((n, 4)), category=np.zeros(n, np.int32))
    return g, list(owner)


def _objs(points, centres):
    points = np.asarray(points, np.float32)
    n = points.shape[0]
    return DetectorObjects(points=jnp.asarray(points), points_valid=jnp.ones(points.shape[:2], bool),
                           size=jnp.ones((n, 2), jnp.float32), centre=jnp.asarray(centres, jnp.float32),
                           present=jnp.ones(n, bool), similarity=jnp.ones(n, jnp.float32))


def test_ties_overflow_and_degenerate_rays_match_the_reference():
    # a row of 40 thin slabs between the camera and the target (more candidates than any chunk), two
    # coincident boxes (a tie: the lower index, a distractor's, must win over the target's), a box around
    # the camera (rays start inside it), and a sample point at the camera position (a zero-length ray)
    slabs = ([(2.0 + 0.5 * i, 0.0, 5.0) for i in range(40)], [(0.01, 3.0, 3.0)] * 40, [-1] * 40)
    tie = ([(30.0, 10.0, 5.0), (30.0, 10.0, 5.0)], [(0.5, 0.5, 0.5)] * 2, [1, 0])
    target = ([(30.0, 0.0, 5.0)], [(0.5, 0.5, 0.5)], [0])
    shell = ([(0.0, 0.0, 5.0)], [(0.3, 0.3, 0.3)], [-1])
    parts = [_boxes(*p) for p in (slabs, tie, target, shell)]
    geoms = collision.to_device_geoms(Geoms.concatenate([p[0] for p in parts]), 64)
    owner = jnp.asarray(sum((p[1] for p in parts), []) + [-1] * (64 - 44), jnp.int32)
    objs = _objs([[(30.0, 0.0, 5.0), (30.0, 10.0, 5.0), (0.0, 0.0, 5.0)],
                  [(30.0, 10.0, 5.0), (30.0, 10.2, 5.0), (30.0, 0.0, 5.0)]], [(30.0, 0.0, 5.0), (30.0, 10.0, 5.0)])
    for chunks in ((detector.POINT_CHUNK, detector.CENTRE_CHUNK), (1, 1)):
        fast, ref = _pair(*chunks)
        for pos, yaw in (((0.0, 0.0, 5.0), 0.0), ((0.0, 0.0, 5.0), 0.3), ((1.0, 0.5, 5.2), 0.1),
                         ((35.0, 5.0, 20.0), 3.5)):
            args = (jax.tree.map(lambda a: a[None], geoms), owner[None], jax.tree.map(lambda a: a[None], objs),
                    jnp.asarray([pos], jnp.float32), jnp.asarray([yaw], jnp.float32))
            _assert_same(fast(*args), ref(*args))


def test_detect_baseline_culled_and_unculled_agree_on_the_verdict(real_batch):
    batch, objs = real_batch
    rng = np.random.default_rng(3)
    b = batch.owner.shape[0]
    centre = np.asarray(objs.centre)[:, 0]
    pos = centre + np.column_stack([rng.uniform(-15, 15, (b, 2)), rng.uniform(2, 12, b)])
    pos[:, 2] = rng.uniform(2, 12, b)
    yaw = np.arctan2(centre[:, 1] - pos[:, 1], centre[:, 0] - pos[:, 0])

    def run(culled):
        def one(key, g, o, ob, p, y):
            cam_pos, cam_mat = depth.camera_frames(p, y)
            return detector.detect_baseline(key, g, o, ob, cam_pos, cam_mat, jnp.float32(0.9), jnp.float32(0.9),
                                            DetectorParams(), 18.0, culled=culled)
        fn = jax.jit(jax.vmap(one), compiler_options=SHIPPED_COMPILE)
        return fn(jax.random.split(jax.random.PRNGKey(0), b), batch.geoms, batch.owner, objs,
                  jnp.asarray(pos, jnp.float32), jnp.asarray(yaw, jnp.float32))

    a, r = run(True), run(False)
    for f in ("target_stop", "distractor_stop", "source"):
        assert np.array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(r, f))), f
    _assert_same(a.views, r.views)
    assert np.asarray(r.views.prob).max() > 0.1     # some object is seen at all
