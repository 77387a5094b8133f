"""The "baseline" stop detector (`ttsjax.sim.detector.detect_baseline`) and the object facts it reads, on
hand-built scenes whose answers are worked out by hand (pixels, the box-size rule, the depth at the box centre,
the visible fraction), and the object facts against independent brute-force computations.

Camera: the UAV at (0, 0, 5) facing +x unless said otherwise; the detector's f = R / 2 = 512 px."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsjax.evaluation import settings
from ttsjax.evaluation.env import episode_arrays
from ttsjax.sim import collision, depth, detector
from ttsjax.sim.detector import DetectorObjects, DetectorParams
from ttsjax.world import episodes, objects
from ttsjax.world.scene import Geoms

F = 512.0          # focal length in pixels at the default 1024 resolution, 90 degree view
EYE = (0.0, 0.0, 5.0)
PAD = 16           # geoms
_object_view = jax.jit(detector.object_view)          # compiled once per point count, not run op by op
_detect_baseline = jax.jit(detector.detect_baseline)


def _boxes(centres, halves):
    n = len(centres)
    return Geoms(type=np.full(n, 6, np.int32), pos=np.asarray(centres, float), quat=np.tile([1.0, 0, 0, 0], (n, 1)),
                 size=np.asarray(halves, float).reshape(n, 3), rgba=np.ones((n, 4)), category=np.zeros(n, np.int32))


def _scene(objs, occluders=()):
    """objs: list of (box centres, box halves) per object (owner 0, 1, ...); occluders: (centre, half) owner -1."""
    parts, owner = [], []
    for i, (centres, halves) in enumerate(objs):
        parts.append(_boxes(centres, halves))
        owner += [i] * len(centres)
    for c, h in occluders:
        parts.append(_boxes([c], [h]))
        owner.append(-1)
    geoms = collision.to_device_geoms(Geoms.concatenate(parts), PAD)
    return geoms, jnp.asarray(owner + [-1] * (PAD - len(owner)), jnp.int32)


def _view(geoms, owner, points, size, centre, position=EYE, yaw=0.0, view=0, peak=1.0, params=DetectorParams(),
          stop_range=18.0):
    """object_view of object 0 in view `view` (0 front, 4 down); every point valid."""
    cam_pos, cam_mat = depth.camera_frames(jnp.asarray(position, jnp.float32), jnp.float32(yaw))
    pts = jnp.asarray(points, jnp.float32)
    return jax.tree.map(float, _object_view(
        geoms, owner, 0, pts, jnp.ones(pts.shape[0], bool), jnp.asarray(size, jnp.float32),
        jnp.asarray(centre, jnp.float32), cam_pos[view], cam_mat[view], view == 4, jnp.float32(peak), params,
        stop_range))


def _size_factor(px, px50=16.0, scale=0.5):
    return 1.0 / (1.0 + math.exp(-(math.log(px) - math.log(px50)) / scale))


def test_an_object_at_a_known_distance_has_the_pinhole_box_and_probability():
    # a 1 m cube 10 m ahead: box 512 * 1 / 10 = 51.2 px square, centre depth 9.5 m (its front face)
    g, o = _scene([([(10.0, 0.0, 5.0)], [(0.5, 0.5, 0.5)])])
    v = _view(g, o, [(10.0, 0.0, 5.0)], (1.0, 1.0), (10.0, 0.0, 5.0), peak=0.6)
    assert v.box_w == pytest.approx(51.2, rel=1e-5) and v.box_h == pytest.approx(51.2, rel=1e-5)
    assert v.visible == 1.0 and v.kept == 1.0
    assert v.centre_depth == pytest.approx(9.5, abs=1e-4)
    # p = 0.6 * sigmoid(ln(51.2 / 16) / 0.5) * 1 = 0.6 * sigmoid(2.3263) = 0.6 * 0.9110
    assert v.prob == pytest.approx(0.6 * _size_factor(51.2), rel=1e-5)
    assert v.prob == pytest.approx(0.6 * 0.91102, rel=1e-4)
    # a wide, low object (4 m x 1 m) at 16 m: 128 x 32 px, the larger side counts
    v = _view(g, o, [(10.0, 0.0, 5.0)], (4.0, 1.0), (16.0, 0.0, 5.0))
    assert (v.box_w, v.box_h) == (pytest.approx(128.0, rel=1e-5), pytest.approx(32.0, rel=1e-5))
    assert v.prob == pytest.approx(_size_factor(128.0), rel=1e-5)
    # a tiny one (0.3 m at 16 m: 9.6 px) is weak: S(9.6) = 0.265
    v = _view(g, o, [(10.0, 0.0, 5.0)], (0.3, 0.3), (16.0, 0.0, 5.0))
    assert v.prob == pytest.approx(_size_factor(9.6), rel=1e-5) and v.prob < 0.3


def test_the_down_view_box_is_the_width_both_ways():
    # a 1 m cube on the ground right below a UAV at 10.5 m: camera distance to its centre 10 m
    g, o = _scene([([(0.0, 0.0, 0.5)], [(0.5, 0.5, 0.5)])])
    v = _view(g, o, [(0.0, 0.0, 0.5)], (2.0, 0.4), (0.0, 0.0, 0.5), position=(0.0, 0.0, 10.5), view=4)
    assert v.box_w == pytest.approx(F * 2.0 / 10.0, rel=1e-5) and v.box_h == pytest.approx(F * 2.0 / 10.0, rel=1e-5)
    assert v.centre_depth == pytest.approx(9.5, abs=1e-4) and v.prob > 0
    # the same object in the front view is out of sight: no box
    v = _view(g, o, [(0.0, 0.0, 0.5)], (2.0, 0.4), (0.0, 0.0, 0.5), position=(0.0, 0.0, 10.5), view=0)
    assert v.visible == 0.0 and v.kept == 0.0 and v.prob == 0.0


def test_the_box_size_rule_discards_an_object_too_close():
    g, o = _scene([([(3.0, 0.0, 5.0)], [(0.1, 0.1, 0.1)])])
    # 1 m x 1 m: height 512 / d > 0.5 * 1024 = 512 when d < 1 m; width 512 / d > 614.4 when d < 0.833 m
    near = _view(g, o, [(3.0, 0.0, 5.0)], (1.0, 1.0), (0.95, 0.0, 5.0))      # 539 px tall: discarded
    far = _view(g, o, [(3.0, 0.0, 5.0)], (1.0, 1.0), (1.05, 0.0, 5.0))       # 488 px: kept
    assert near.kept == 0.0 and near.prob == 0.0
    assert far.kept == 1.0 and far.prob > 0.9
    # a flat wide object (2 m x 0.2 m): only the width rule, 1024 / d > 614.4 when d < 1.667 m
    assert _view(g, o, [(3.0, 0.0, 5.0)], (2.0, 0.2), (1.6, 0.0, 5.0)).prob == 0.0
    assert _view(g, o, [(3.0, 0.0, 5.0)], (2.0, 0.2), (1.75, 0.0, 5.0)).prob > 0.9
    # looser limits keep it
    loose = DetectorParams(max_box_w=0.9, max_box_h=0.9)
    assert _view(g, o, [(3.0, 0.0, 5.0)], (1.0, 1.0), (0.95, 0.0, 5.0), params=loose).prob > 0.9


def test_an_occluder_at_the_box_centre_makes_a_far_stop():
    # three 1 m cubes in a row 30 m ahead (beyond the 18 m range) and a small post 10 m ahead that hides only
    # the middle one: the visible centroid is the middle one's centre, its ray meets the post at 9.8 m
    row = ([(30.0, -2.0, 5.0), (30.0, 0.0, 5.0), (30.0, 2.0, 5.0)], [(0.5, 0.5, 0.5)] * 3)
    pts = row[0]
    g, o = _scene([row], occluders=[((10.0, 0.0, 5.0), (0.2, 0.2, 0.2))])
    v = _view(g, o, pts, (5.0, 1.0), (30.0, 0.0, 5.0))
    assert v.visible == pytest.approx(2 / 3, rel=1e-6)
    assert v.centre_depth == pytest.approx(9.8, abs=1e-4)
    assert v.prob == pytest.approx(_size_factor(F * 5 / 30) * 2 / 3, rel=1e-5)        # a stop 30 m away
    # without the post the centre reads the object itself, 29.5 m: no stop
    g, o = _scene([row])
    v = _view(g, o, pts, (5.0, 1.0), (30.0, 0.0, 5.0))
    assert v.visible == 1.0 and v.centre_depth == pytest.approx(29.5, abs=1e-4) and v.prob == 0.0


def test_a_box_centre_on_the_background_misses():
    # two cubes 6 m apart, 10 m ahead, level with the camera: the centroid (10, 0, 5) is empty sky
    pair = ([(10.0, -3.0, 5.0), (10.0, 3.0, 5.0)], [(0.5, 0.5, 0.5)] * 2)
    g, o = _scene([pair])
    v = _view(g, o, pair[0], (7.0, 1.0), (10.0, 0.0, 5.0))
    assert v.visible == 1.0 and v.kept == 1.0
    assert v.centre_depth == pytest.approx(detector.NO_HIT_DEPTH) and v.prob == 0.0
    # a wall 40 m behind them: the centre reads 39.9 m, still >= 18 m
    g, o = _scene([pair], occluders=[((40.0, 0.0, 5.0), (0.1, 20.0, 20.0))])
    assert _view(g, o, pair[0], (7.0, 1.0), (10.0, 0.0, 5.0)).centre_depth == pytest.approx(39.9, abs=1e-3)
    # a third cube between them fills the centre: a stop
    trio = ([(10.0, -3.0, 5.0), (10.0, 0.0, 5.0), (10.0, 3.0, 5.0)], [(0.5, 0.5, 0.5)] * 3)
    g, o = _scene([trio])
    assert _view(g, o, trio[0], (7.0, 1.0), (10.0, 0.0, 5.0)).prob > 0


def test_a_wall_hiding_half_the_object_halves_the_probability():
    # four overlapping boxes across y in [-2.05, 2.05], 10 m ahead (overlapping: no seam for a ray to slip
    # through); a wall at x = 5 covering y <= 0 hides the rays to the two on the -y side (they cross x = 5 at
    # y = -0.75 and -0.25), not the others (y = 0.25, 0.75)
    cubes = ([(10.0, y, 5.0) for y in (-1.5, -0.5, 0.5, 1.5)], [(0.25, 0.55, 0.5)] * 4)
    wall = ((5.0, -2.5, 5.0), (0.1, 2.5, 5.0))
    full_scene, half_scene = _scene([cubes]), _scene([cubes], occluders=[wall])
    full = _view(*full_scene, cubes[0], (4.0, 1.0), (10.0, 0.0, 5.0))
    half = _view(*half_scene, cubes[0], (4.0, 1.0), (10.0, 0.0, 5.0))
    assert full.visible == 1.0 and half.visible == 0.5
    # the visible centroid (10, 1, 5) lies on a cube: its ray meets the face x = 9.75 at 9.75 * sqrt(1.01) m
    assert half.centre_depth == pytest.approx(9.75 * math.sqrt(1.01), abs=1e-4)
    assert half.prob == pytest.approx(0.5 * full.prob, rel=1e-5)
    squared = DetectorParams(vis_power=2.0)
    assert _view(*half_scene, cubes[0], (4.0, 1.0), (10.0, 0.0, 5.0), params=squared).prob == pytest.approx(
        0.25 * full.prob, rel=1e-5)


def _objects(n_distractors=2, target_at=(10.0, 0.0, 5.0), distractor_at=((10.0, 6.0, 5.0), (10.0, -6.0, 5.0)),
             similarity=(1.0, 0.5), present=(True, True)):
    centres = [target_at, *distractor_at[:n_distractors]]
    g, o = _scene([([c], [(0.5, 0.5, 0.5)]) for c in centres])
    n = len(centres)
    objs = DetectorObjects(
        points=jnp.asarray(centres, jnp.float32)[:, None].repeat(2, 1), points_valid=jnp.ones((n, 2), bool),
        size=jnp.ones((n, 2), jnp.float32), centre=jnp.asarray(centres, jnp.float32),
        present=jnp.asarray([True, *present[:n_distractors]]),
        similarity=jnp.asarray([1.0, *similarity[:n_distractors]], jnp.float32))
    return g, o, objs


def _detect(g, o, objs, key=0, yaw=0.0, detect_prob=1.0, false_stop_prob=1.0, params=DetectorParams()):
    cam_pos, cam_mat = depth.camera_frames(jnp.asarray(EYE, jnp.float32), jnp.float32(yaw))
    return _detect_baseline(jax.random.PRNGKey(key), g, o, objs, cam_pos, cam_mat, jnp.float32(detect_prob),
                            jnp.float32(false_stop_prob), params, 18.0)


def test_distractor_probability_scales_with_similarity_and_stops_are_attributed():
    g, o, objs = _objects(similarity=(1.0, 0.5))
    det = _detect(g, o, objs, detect_prob=0.6, false_stop_prob=0.2)
    prob = np.asarray(det.views.prob)                                     # (N, V): front, down
    s = _size_factor(F / math.hypot(10, 6))                              # the distractors are 11.66 m away
    assert prob[0, 0] == pytest.approx(0.6 * _size_factor(F / 10), rel=1e-5)
    assert prob[1, 0] == pytest.approx(0.2 * 1.0 ** 2 * s, rel=1e-5)
    assert prob[2, 0] == pytest.approx(0.2 * 0.5 ** 2 * s, rel=1e-5)     # sim_power 2
    assert np.all(prob[:, 1] == 0.0)                                     # nothing below: the down view sees none
    # certain detections (S ~ 1): the target wins the attribution; facing away from the target (it is then
    # behind, the distractors too) nothing fires; a distractor alone is attributed to it
    sure = DetectorParams(px50=1e-3)
    det = _detect(g, o, objs, params=sure)
    assert bool(det.target_stop) and int(det.source) == 0
    det = _detect(g, o, objs, yaw=np.pi, params=sure)
    assert not bool(det.target_stop) and not bool(det.distractor_stop) and int(det.source) == -1
    g, o, objs = _objects(target_at=(-10.0, 0.0, 5.0), distractor_at=((-10.0, 6.0, 5.0), (10.0, -6.0, 5.0)),
                          similarity=(1.0, 1.0))
    det = _detect(g, o, objs, params=sure)
    assert not bool(det.target_stop) and bool(det.distractor_stop) and int(det.source) == 2
    # a padding distractor (present False) never fires
    g, o, objs = _objects(target_at=(-10.0, 0.0, 5.0), distractor_at=((-10.0, 6.0, 5.0), (10.0, -6.0, 5.0)),
                          present=(True, False))
    det = _detect(g, o, objs, params=sure)
    assert not bool(det.distractor_stop) and int(det.source) == -1 and float(det.views.prob[2].max()) == 0.0


def test_both_views_draw_independently_per_decision_key():
    # a cube seen in both stop views (ahead and below a camera 6 m up at 5 m range): the stop rate over many
    # keys is 1 - (1 - p_front)(1 - p_down)
    g, o = _scene([([(4.0, 0.0, 0.5)], [(0.5, 0.5, 0.5)])])
    objs = DetectorObjects(points=jnp.asarray([[[4.0, 0.0, 0.5]]], jnp.float32), points_valid=jnp.ones((1, 1), bool),
                           size=jnp.ones((1, 2), jnp.float32), centre=jnp.asarray([[4.0, 0.0, 0.5]], jnp.float32),
                           present=jnp.ones(1, bool), similarity=jnp.ones(1, jnp.float32))
    pos = jnp.asarray([0.0, 0.0, 4.5], jnp.float32)
    cam_pos, cam_mat = depth.camera_frames(pos, jnp.float32(0.0))
    run = jax.jit(jax.vmap(lambda k: detector.detect_baseline(k, g, o, objs, cam_pos, cam_mat, jnp.float32(0.5),
                                                              jnp.float32(0.0), DetectorParams(), 18.0)))
    keys = jax.random.split(jax.random.PRNGKey(1), 20000)
    out = run(keys)
    p = np.asarray(out.views.prob[0])                          # the same for every key
    assert p[0, 0] > 0.2 and p[0, 1] > 0.2                     # seen in the front view and in the down view
    expected = 1 - (1 - p[0, 0]) * (1 - p[0, 1])
    rate = float(np.mean(np.asarray(out.target_stop)))
    assert abs(rate - expected) < 4 * math.sqrt(expected * (1 - expected) / 20000)
    assert abs(rate - max(p[0])) > 0.05                        # not one draw for both views
    again = run(keys)
    assert np.array_equal(np.asarray(again.target_stop), np.asarray(out.target_stop))   # keyed, reproducible


def test_detector_params_are_traced_with_documented_ranges():
    ranges = detector.detector_knob_ranges()
    assert set(ranges) == {"px50", "px_scale", "vis_power", "sim_power", "resolution", "max_box_w", "max_box_h"}
    assert ranges["max_box_w"] == {"low": 0.0, "low_open": True, "high": 1.0}
    p = DetectorParams()
    assert (p.max_box_w, p.max_box_h, p.resolution) == (0.6, 0.5, 1024.0)
    assert settings.EvalParams.__dataclass_fields__["detector"].default == DetectorParams()
    # traced: one compiled function serves two values
    g, o = _scene([([(10.0, 0.0, 5.0)], [(0.5, 0.5, 0.5)])])
    cam_pos, cam_mat = depth.camera_frames(jnp.asarray(EYE, jnp.float32), jnp.float32(0.0))
    pts = jnp.asarray([[10.0, 0.0, 5.0]], jnp.float32)
    f = jax.jit(lambda prm: detector.object_view(g, o, 0, pts, jnp.ones(1, bool), jnp.ones(2), pts[0], cam_pos[0],
                                                 cam_mat[0], False, 1.0, prm, 18.0).prob)
    assert float(f(DetectorParams(px50=16.0))) > float(f(DetectorParams(px50=64.0)))
    assert f._cache_size() == 1


# ---- object facts ---------------------------------------------------------------------------------------------

def test_sample_points_are_the_part_centres():
    for name in objects.CATALOGUE:
        pts, valid = objects.sample_points(name, (3.0, -2.0, 0.0), 0.7)
        geoms = objects.object_geoms(name, (3.0, -2.0, 0.0), 0.7)
        n = len(geoms)
        assert pts.shape == (objects.SAMPLE_POINTS, 3) and valid.tolist() == [True] * n + [False] * (12 - n)
        np.testing.assert_allclose(pts[:n], geoms.pos, atol=1e-5)


def _brute_footprint_diameter(name):
    """The footprint from the object's geoms themselves (their world poses from `object_geoms`' quaternions):
    box corners, cylinder rims, the horizontal great circles of spheres and of a capsule's end spheres (144
    angles each), then the largest distance between two of those points."""
    from ttsjax.world.scene import quat_to_mat

    g = objects.object_geoms(name, (0.0, 0.0, 0.0), 0.0)
    ang = np.linspace(0, 2 * np.pi, 144, endpoint=False)
    ring = np.column_stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)])
    pts = []
    for t, pos, size, m in zip(g.type, g.pos, g.size, quat_to_mat(g.quat)):
        if t == 6:                                           # box
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * size
            pts.append(corners @ m.T + pos)
        elif t == 2:                                         # sphere
            pts.append(pos + size[0] * ring)
        elif t == 5:                                         # cylinder: its two rims
            for z in (-size[1], size[1]):
                local = np.column_stack([size[0] * np.cos(ang), size[0] * np.sin(ang), np.full_like(ang, z)])
                pts.append(local @ m.T + pos)
        else:                                                # capsule: its end spheres
            for z in (-size[1], size[1]):
                pts.append(pos + m @ np.array([0.0, 0.0, z]) + size[0] * ring)
    p = np.concatenate(pts)[:, :2]
    return float(np.linalg.norm(p[:, None] - p[None], axis=-1).max())


def test_object_size_matches_hand_values_and_a_brute_force_footprint():
    assert objects.object_size("red_car") == (pytest.approx(math.hypot(4.2, 1.8), abs=1e-4), 1.5)
    assert objects.object_size("purple_ball") == (1.5, 1.5)
    assert objects.object_size("red_fire_hydrant") == (pytest.approx(0.56), 1.0)   # the lying capsule's ends
    assert objects.object_size("yellow_taxi")[1] == objects.get_type("yellow_taxi").height
    for name in objects.CATALOGUE:
        w = objects.object_size(name)[0]
        brute = _brute_footprint_diameter(name)
        assert w == pytest.approx(brute, abs=5e-4), (name, w, brute)   # 144 angles: within 2e-4 m


def test_similarity_formula_on_hand_cases():
    sim = objects.similarity
    assert sim("red_car", "red_car") == 1.0
    assert sim("red_car", "white_car") == pytest.approx(0.7)            # same shape
    assert sim("red_car", "yellow_taxi") == pytest.approx(0.7)          # a taxi is a car
    assert sim("blue_trash_bin", "blue_barrel") == pytest.approx(0.65)   # colour + shape class
    assert sim("red_trash_bin", "blue_barrel") == pytest.approx(0.35)    # shape class only
    assert sim("red_car", "red_mailbox") == pytest.approx(0.3)           # colour only
    assert sim("red_car", "white_sheep") == 0.0
    names = list(objects.CATALOGUE)
    for a in names:
        for b in names:
            s = sim(a, b)
            assert 0.0 <= s <= 1.0 and s == sim(b, a) and (s == 1.0) == (a == b)
    assert set(objects.shape_class(n) for n in names) <= set(objects.SHAPE_CLASSES)


def test_episode_arrays_carry_the_object_facts():
    ep = next(e for e in episodes.load_split("ci_um") if e.distractors)
    cfg = settings.EvalConfig(max_distractors=4)
    arr = episode_arrays(ep, 0, cfg, 2048)
    tp, tv = objects.sample_points(ep.target.type, ep.target.pos, ep.target.yaw)
    np.testing.assert_allclose(np.asarray(arr.target_points), tp)
    assert np.array_equal(np.asarray(arr.target_points_valid), tv)
    np.testing.assert_allclose(np.asarray(arr.target_size), objects.object_size(ep.target.type), rtol=1e-6)
    d = len(ep.distractors[:4])
    assert arr.distractor_points.shape == (4, objects.SAMPLE_POINTS, 3)
    for i, dist in enumerate(ep.distractors[:4]):
        np.testing.assert_allclose(np.asarray(arr.distractor_points[i]),
                                   objects.sample_points(dist.type, dist.pos, dist.yaw)[0])
        assert float(arr.distractor_similarity[i]) == pytest.approx(objects.similarity(ep.target.type, dist.type))
        np.testing.assert_allclose(np.asarray(arr.distractor_size[i]), objects.object_size(dist.type), rtol=1e-6)
    assert not np.any(np.asarray(arr.distractor_points_valid[d:]))
    assert bool(arr.target_unseen) == (objects.get_type(ep.target.type).split == "unseen")
    unseen = [e for e in episodes.load_split("ci_uo") if objects.get_type(e.target.type).split == "unseen"]
    assert unseen and bool(episode_arrays(unseen[0], 0, cfg, 2048).target_unseen)
