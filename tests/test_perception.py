"""The surrogate's perception: "apparent" (apparent size, visible share, similarity-weighted confusion, unseen
factor) against hand-built views and a plain-Python transcription of its formula; "range" unchanged."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsjax.evaluation.env import bucket_size, episode_arrays
from ttsjax.evaluation.settings import EvalConfig
from ttsjax.policy import perception, proposers
from ttsjax.policy.proposers import EpisodeInfo, Observation, SurrogateParams, SurrogateVLM
from ttsjax.sim import depth as depth_lib
from ttsjax.world import maps
from ttsjax.world.episodes import load_split

S = 12
POS = (0.0, 0.0, 10.0)


def make_obs(depth, position=POS, yaw=0.0, bearing=(1.0, 0.0, 0.0)):
    cam_pos, cam_mat = depth_lib.camera_frames(jnp.asarray(position, jnp.float32), jnp.float32(yaw))
    return Observation(position=jnp.asarray(position, jnp.float32), yaw=jnp.float32(yaw),
                       depth=jnp.asarray(depth, jnp.float32), cam_pos=cam_pos, cam_mat=cam_mat,
                       fovy=jnp.float32(90.0), step=jnp.int32(0), hint=jnp.int32(proposers.HINT_NONE),
                       bearing=jnp.asarray(bearing, jnp.float32))


def open_views(res=16):
    return np.full((5, res, res), 100.0, np.float32)


def make_info(target, target_size=(0.5, 0.5), target_points=None, target_valid=None, distractors=((0.0, 50.0, 10.0),),
              distractor_size=None, similarity=None, distractor_valid=None, unseen=False):
    """EpisodeInfo with every "apparent" field; points default to the centre (valid at index 0 only)."""
    target = np.asarray(target, np.float32)
    d = np.asarray(distractors, np.float32).reshape(-1, 3)
    n = len(d)
    first = np.arange(S) == 0
    tp = np.repeat(target[None], S, 0) if target_points is None else np.asarray(target_points, np.float32)
    tv = first if target_valid is None else np.asarray(target_valid, bool)
    return EpisodeInfo(
        target=jnp.asarray(target), distractors=jnp.asarray(d),
        distractor_valid=jnp.ones(n, bool) if distractor_valid is None else jnp.asarray(distractor_valid),
        target_points=jnp.asarray(tp), target_points_valid=jnp.asarray(tv),
        target_size=jnp.asarray(target_size, jnp.float32),
        distractor_points=jnp.asarray(np.repeat(d[:, None], S, 1)),
        distractor_points_valid=jnp.asarray(np.tile(first, (n, 1))),
        distractor_size=jnp.asarray(np.ones((n, 2)) if distractor_size is None else distractor_size, jnp.float32),
        distractor_similarity=jnp.asarray(np.full(n, 0.5) if similarity is None else similarity, jnp.float32),
        target_unseen=jnp.bool_(unseen))


def expected_p(size_m, dist, px50=12.0, scale=0.5, fraction=1.0, power=1.0, vlm_px=256.0):
    """Plain-Python transcription of the documented recognition probability."""
    px = vlm_px / 2 * size_m / dist
    return fraction ** power / (1 + math.exp(-(math.log(px) - math.log(px50)) / scale))


recognition = jax.jit(proposers.apparent_recognition)


def test_recognition_falls_with_distance_as_the_apparent_size_does():
    obs, params = make_obs(open_views()), SurrogateParams()
    dists = [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 48.0, 64.0]
    got = [float(recognition(obs, make_info((d, 0.0, 10.0), target_size=(0.3, 0.5)), params)[0]) for d in dists]
    np.testing.assert_allclose(got, [expected_p(0.5, d) for d in dists], rtol=1e-4, atol=1e-7)
    assert all(a > b for a, b in zip(got, got[1:]))             # strictly falling with distance
    assert got[-1] < 0.01                                       # 0.5 m at 64 m: 1 pixel at 256^2, ~never
    assert got[0] > 0.95                                        # 64 pixels: almost surely
    # half the pixels (vlm_px 128) is the same as twice the distance
    half = float(recognition(obs, make_info((16.0, 0.0, 10.0)), params.replace(vlm_px=128.0))[0])
    np.testing.assert_allclose(half, got[5], rtol=1e-5)
    # beyond what the depth views reach (100 m) nothing is visible: not recognised, however large
    far = recognition(obs, make_info((150.0, 0.0, 10.0), target_size=(500.0, 500.0)), params)[0]
    assert float(far) == 0.0


def test_a_half_occluded_object_shows_half_its_points_and_is_recognised_half_as_often():
    # 12 points across the target at 30 m ahead, y = -1.1 .. 1.1 (none at 0). World +y is the front image's
    # left half; a wall 10 m ahead fills that half, so exactly the 6 points with y > 0 are hidden.
    ys = -1.1 + 0.2 * np.arange(S)
    pts = np.stack([np.full(S, 30.0), ys, np.full(S, 10.0)], -1)
    views = open_views()
    views[0, :, :8] = 10.0
    args = dict(target=(30.0, 0.0, 10.0), target_size=(2.2, 1.0), target_points=pts, target_valid=np.ones(S, bool))
    params = SurrogateParams()
    p_open = float(recognition(make_obs(open_views()), make_info(**args), params)[0])
    p_half = float(recognition(make_obs(views), make_info(**args), params)[0])
    np.testing.assert_allclose(p_open, expected_p(2.2, 30.0), rtol=1e-4)
    np.testing.assert_allclose(p_half, expected_p(2.2, 30.0, fraction=0.5), rtol=1e-4)
    p_sq = float(recognition(make_obs(views), make_info(**args), params.replace(recog_vis_power=2.0))[0])
    np.testing.assert_allclose(p_sq, expected_p(2.2, 30.0, fraction=0.5, power=2.0), rtol=1e-4)
    # invalid points do not count: only the 6 hidden ones valid -> nothing visible -> 0, even with power 0
    hidden = make_info(**{**args, "target_valid": ys > 0})
    assert float(recognition(make_obs(views), hidden, params.replace(recog_vis_power=0.0))[0]) == 0.0


def test_visible_fraction_by_hand():
    # 3 points x 2 views: point 0 seen clear in view 1, point 1 seen but behind a surface (observed 5 < 9 - 1),
    # point 2 within the 1 m tolerance in view 0 (observed 8.2 >= 9 - 1); point 3 clear but not valid
    observed = jnp.array([[0.0, 50.0], [5.0, 0.0], [8.2, 0.0], [99.0, 99.0]])
    seen = jnp.array([[False, True], [True, False], [True, False], [True, True]])
    dist = jnp.full((4, 2), 9.0)
    valid = jnp.array([True, True, True, False])
    assert float(perception.visible_fraction(observed, seen, dist, valid)) == pytest.approx(2 / 3)
    assert float(perception.visible_fraction(observed, seen, dist, jnp.zeros(4, bool))) == 0.0
    # unseen in every view: not visible, whatever the depth
    assert float(perception.visible_fraction(observed, jnp.zeros((4, 2), bool), dist, valid)) == 0.0


def test_the_unseen_factor_raises_px50_for_an_unseen_target_only():
    obs = make_obs(open_views())
    base = dict(target=(20.0, 0.0, 10.0), target_size=(1.5, 1.5), distractors=((0.0, 20.0, 10.0),),
                distractor_size=((1.5, 1.5),))
    params = SurrogateParams(unseen_px_factor=2.0)
    seen_t, seen_d = recognition(obs, make_info(**base), params)
    unseen_t, unseen_d = recognition(obs, make_info(**base, unseen=True), params)
    np.testing.assert_allclose(float(seen_t), expected_p(1.5, 20.0), rtol=1e-4)
    np.testing.assert_allclose(float(unseen_t), expected_p(1.5, 20.0, px50=24.0), rtol=1e-4)
    assert float(unseen_t) < float(seen_t) - 0.2
    np.testing.assert_array_equal(np.asarray(unseen_d), np.asarray(seen_d))   # distractors are not affected
    # factor 1 (the default): an unseen target is recognised as a seen one
    one_t, _ = recognition(obs, make_info(**base, unseen=True), SurrogateParams())
    assert float(one_t) == float(seen_t)


N_KEYS = 4000
MC_PARAMS = SurrogateParams(p_confuse=0.8, bearing_noise=0.0, range_noise=0.0, blind_bearing_noise=0.0,
                            p_follow_hint=0.0, p_obstacle_aware=0.0, down_bias=0.0)


@jax.jit
def _aims(keys, info):
    model = SurrogateVLM(perception="apparent")
    obs = make_obs(open_views(), bearing=(-1.0, 0.0, 0.0))       # blind flight goes to -x
    return jax.vmap(lambda k: model.propose(k, obs, info, MC_PARAMS)[0])(keys)


def test_confusion_grows_with_similarity_and_picks_only_taken_distractors():
    # The target is never recognised (no valid sample point): the model flies blind to -x unless it takes a
    # distractor for the target. Distractor A at +y 20 m (left) has similarity s, B at -y 20 m similarity 0;
    # both 20 m wide (128 px: recognised with p = 0.9913). P(aim at A) = 0.8 * s * 0.9913, B never.
    keys = jax.random.split(jax.random.PRNGKey(7), N_KEYS)
    r_d = expected_p(20.0, 20.0)
    rates = []
    for s in (0.0, 0.25, 0.5, 1.0):
        info = make_info((30.0, 0.0, 10.0), target_valid=np.zeros(S, bool),
                         distractors=((0.0, 20.0, 10.0), (0.0, -20.0, 10.0)),
                         distractor_size=((20.0, 20.0), (20.0, 20.0)), similarity=(s, 0.0))
        cand = np.asarray(_aims(keys, info))
        at_a, at_b, blind = cand[:, 1] > 1.0, cand[:, 1] < -1.0, cand[:, 0] < -1.0
        assert np.all(at_a ^ blind) and not at_b.any()
        rates.append(at_a.mean())
        # 4000 draws: the standard error is <= 0.008, so 0.04 is 5 of them
        assert abs(at_a.mean() - 0.8 * s * r_d) < 0.04, (s, at_a.mean())
    assert rates[0] == 0.0 and rates[1] < rates[2] < rates[3]


def test_confusion_probability_formula():
    q = perception.confusion_probability(jnp.array([0.0, 0.5, 1.0, 1.5]), jnp.array([1.0, 0.5, 0.2, 1.0]), 0.3, 2.0)
    np.testing.assert_allclose(np.asarray(q), [0.0, 0.3 * 0.25 * 0.5, 0.3 * 0.2, 0.3], rtol=1e-6)


# ---- "range" mode: the default, unchanged --------------------------------------------------------------------
def _golden_case():
    pos = jnp.array([0.0, 0.0, 10.0])
    yaw = jnp.float32(0.2)
    cam_pos, cam_mat = depth_lib.camera_frames(pos, yaw)
    depth = 6.0 + (jnp.arange(5 * 16 * 16, dtype=jnp.float32).reshape(5, 16, 16) % 37) * 2.5
    obs = Observation(position=pos, yaw=yaw, depth=depth, cam_pos=cam_pos, cam_mat=cam_mat, fovy=jnp.float32(90.0),
                      step=jnp.int32(3), hint=jnp.int32(3), bearing=jnp.array([0.8, 0.6, 0.0]))
    info = EpisodeInfo(target=jnp.array([25.0, 5.0, 8.0]),
                       distractors=jnp.array([[20.0, -10.0, 9.0], [0.0, 30.0, 10.0]]),
                       distractor_valid=jnp.array([True, True]))
    return obs, info


# Written by the implementation before the "apparent" mode existed (same keys, same case): default knobs, then
# p_confuse = 1 and visibility_range = 100 m. Proposals, then refinements of the plan (5, 0, 9).
GOLDEN = {
    "default": ([[6.227388381958008, 1.6135371923446655, 9.285924911499023],
                 [4.660531520843506, -2.9703192710876465, 9.28995418548584],
                 [5.300481796264648, -3.6936771869659424, 9.470855712890625],
                 [9.154118537902832, 1.9122827053070068, 8.897425651550293],
                 [9.279635429382324, -4.911627769470215, 9.164050102233887],
                 [5.474597454071045, 2.215322494506836, 9.163949966430664]],
                [[6.324528217315674, -3.097438097000122, 9.505484580993652],
                 [8.655267715454102, -4.445173263549805, 9.39293384552002],
                 [0.3732464909553528, 4.516781330108643, 9.479093551635742],
                 [4.997591018676758, 0.4569953680038452, 9.255988121032715],
                 [5.0, 0.0, 9.0],
                 [9.763980865478516, -1.8221107721328735, 9.098016738891602]]),
    "confusing": ([[5.918447971343994, -2.5548765659332275, 9.502283096313477],
                   [4.660531520843506, -2.9703192710876465, 9.28995418548584],
                   [5.300481796264648, -3.6936771869659424, 9.470855712890625],
                   [-0.08012273162603378, 9.380109786987305, 9.631034851074219],
                   [9.279635429382324, -4.911627769470215, 9.164050102233887],
                   [-1.1020208597183228, 5.820571422576904, 9.627242088317871]],
                  [[6.324528217315674, -3.097438097000122, 9.505484580993652],
                   [8.655267715454102, -4.445173263549805, 9.39293384552002],
                   [0.3732464909553528, 4.516781330108643, 9.479093551635742],
                   [4.234176158905029, -2.713099718093872, 9.42477035522461],
                   [5.0, 0.0, 9.0],
                   [9.763980865478516, -1.8221107721328735, 9.098016738891602]]),
}


@jax.jit
def _range_answers(keys, obs, info, params):
    model = SurrogateVLM(perception="range")
    prop = jax.vmap(lambda k: model.propose(k, obs, info, params)[0])(keys)
    ref = jax.vmap(lambda k: model.refine(k, obs, info, params, jnp.array([5.0, 0.0, 9.0]), 1)[0])(keys)
    return prop, ref


def test_range_mode_answers_as_before_and_apparent_is_the_default():
    assert SurrogateVLM().perception == "apparent" and EvalConfig().perception == "apparent"
    obs, info = _golden_case()
    keys = jax.random.split(jax.random.PRNGKey(42), 6)
    for name, params in (("default", SurrogateParams()),
                         ("confusing", SurrogateParams(p_confuse=1.0, visibility_range=100.0))):
        prop, ref = _range_answers(keys, obs, info, params)
        np.testing.assert_allclose(np.asarray(prop), GOLDEN[name][0], rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(np.asarray(ref), GOLDEN[name][1], rtol=1e-6, atol=1e-5)
    # the "apparent" facts and knobs change nothing in "range" mode
    full = make_info((25.0, 5.0, 8.0), distractors=((20.0, -10.0, 9.0), (0.0, 30.0, 10.0)), target_size=(9.0, 9.0))
    prop, ref = _range_answers(keys, obs, full, SurrogateParams(recog_px50=1000.0, unseen_px_factor=5.0))
    np.testing.assert_allclose(np.asarray(prop), GOLDEN["default"][0], rtol=1e-6, atol=1e-5)


def test_modes_are_checked():
    with pytest.raises(ValueError, match="apparent"):
        SurrogateVLM(perception="pixels")
    with pytest.raises(ValueError, match="perception"):
        EvalConfig(perception="pixels")
    obs, info = _golden_case()      # no "apparent" facts
    with pytest.raises(ValueError, match="target_points"):
        SurrogateVLM(perception="apparent").propose(jax.random.PRNGKey(0), obs, info, SurrogateParams())


def _arrays(ep):
    return episode_arrays(ep, 0, EvalConfig(), bucket_size(len(maps.load_map(ep.scene).geoms)
                                                         + len(ep.object_geoms()), 256))


def test_episode_arrays_fill_the_perception_fields():
    ep = load_split("ci_uo")[2]          # a pink ball (unseen type) among a pink parasol and a purple ball
    assert ep.target.type == "pink_ball" and [d.type for d in ep.distractors] == ["pink_parasol", "purple_ball"]
    a = _arrays(ep)
    np.testing.assert_allclose(np.asarray(a.target_size), [1.5, 1.5], atol=1e-5)         # a 0.75 m sphere
    # the parasol: a 1.3 m disc (z-axis cylinder, whatever its yaw) whose top is 2.27 m + a 0.12 m finial at 2.3 m
    np.testing.assert_allclose(np.asarray(a.distractor_size)[:2], [[2.6, 2.42], [1.5, 1.5]], atol=1e-5)
    np.testing.assert_array_equal(np.asarray(a.distractor_size)[2:], 0.0)
    assert bool(a.target_unseen)
    assert not bool(_arrays(load_split("ci_ts")[0]).target_unseen)
    # sample points: one per part (a ball has 1, the parasol 4), each inside its object's bounding box
    from ttsjax.world import objects as O
    n_parts = lambda t: len(O.SHAPES[O.get_type(t).shape])  # noqa: E731
    assert int(np.asarray(a.target_points_valid).sum()) == n_parts("pink_ball") == 1
    np.testing.assert_allclose(np.asarray(a.target_points)[0], np.asarray(a.target), atol=1e-5)  # the ball's centre
    valid = np.asarray(a.distractor_points_valid)
    assert [int(valid[i].sum()) for i in range(2)] == [n_parts("pink_parasol"), n_parts("purple_ball")] == [4, 1]
    assert not valid[2:].any()
    for i, d in enumerate(ep.distractors):
        pts = np.asarray(a.distractor_points)[i][valid[i]]
        g = d.geoms("distractor")
        assert (np.abs(pts[:, :2] - np.asarray(d.pos)[:2]) <= np.asarray(a.distractor_size)[i, 0] / 2 + 1e-5).all()
        assert (pts[:, 2] >= -1e-6).all() and (pts[:, 2] <= g.pos[:, 2].max() + 1e-5).all()
    # similarity to the pink ball: the parasol shares the colour only (0.3), the purple ball the shape (0.7)
    np.testing.assert_allclose(np.asarray(a.distractor_similarity)[:2], [0.3, 0.7], atol=1e-6)


def test_episode_arrays_mark_the_maps_held_out_of_training():
    assert bool(_arrays(load_split("ci_um")[0]).map_unseen)
    assert not bool(_arrays(load_split("ci_ts")[0]).map_unseen)
    assert maps.map_info(load_split("ci_um")[0].scene)["role"] == "unseen"


@jax.jit
def _blind_and_seen(keys, info, params):
    """Aims of the range-mode surrogate (every other effect off): at a visible target 20 m ahead on +x, and
    flying blind by the instruction's bearing (+y) at a target behind a wall."""
    model = SurrogateVLM(perception="range")
    seen = jax.vmap(lambda k: model.propose(k, make_obs(open_views()), info, params)[0])(keys)
    walled = make_obs(np.full((5, 16, 16), 2.0, np.float32), bearing=(0.0, 1.0, 0.0))
    blind = jax.vmap(lambda k: model.propose(k, walled, info, params)[0])(keys)
    return seen, blind


def test_the_unseen_map_factor_widens_both_bearing_noises_on_unseen_maps_only():
    keys = jax.random.split(jax.random.PRNGKey(3), 256)
    quiet = dict(range_noise=0.0, p_follow_hint=0.0, p_obstacle_aware=0.0, down_bias=0.0, step_sigma=0.0,
                 p_confuse=0.0)
    info = make_info((20.0, 0.0, 10.0))
    angle = lambda p, axis: np.arctan2(np.asarray(p)[:, 1 - axis], np.asarray(p)[:, axis])  # noqa: E731
    base_seen, base_blind = _blind_and_seen(keys, info.replace(map_unseen=jnp.bool_(True)), SurrogateParams(**quiet))
    f3 = SurrogateParams(**quiet, unseen_map_factor=3.0)
    seen, blind = _blind_and_seen(keys, info.replace(map_unseen=jnp.bool_(True)), f3)
    # the same normal draws, three times the angle: seen aims about +x, blind ones about +y
    wrapped = lambda a: np.angle(np.exp(1j * a))  # noqa: E731   (blind noise 0.6 x 3 wraps past pi)
    np.testing.assert_allclose(wrapped(angle(seen, 0) - 3 * angle(base_seen, 0)), 0.0, atol=1e-4)
    np.testing.assert_allclose(wrapped(angle(blind, 1) - 3 * angle(base_blind, 1)), 0.0, atol=1e-4)
    assert np.std(angle(base_seen, 0)) > 0.1            # the noise is there to be scaled (bearing_noise 0.2)
    for flag in (jnp.bool_(False), None):               # a seen map (or no flag): bit for bit the factor-1 aims
        s, b = _blind_and_seen(keys, info.replace(map_unseen=flag), f3)
        s1, b1 = _blind_and_seen(keys, info.replace(map_unseen=flag), SurrogateParams(**quiet))
        np.testing.assert_array_equal(np.asarray(s), np.asarray(s1))
        np.testing.assert_array_equal(np.asarray(b), np.asarray(b1))
    from ttsjax.evaluation import knobs
    assert "surrogate.unseen_map_factor" in knobs.knob_names()
    assert knobs.knob_problem("surrogate.unseen_map_factor", 0.5)      # below 1: out of range
    assert knobs.knob_problem("surrogate.unseen_map_factor", 2.0) is None
