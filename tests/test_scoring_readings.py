"""The published safety term read per candidate: "paper_view" (the RoI of the view the candidate points into)
and "paper_pixel" (an RoI-sized window at the candidate's pixel), against a plain-NumPy transcription of their
documented rules; a hand-built case where they change the choice "paper" makes; one closed-loop smoke."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsjax.evaluation import loop as EV
from ttsjax.policy import scoring
from ttsjax.sim import depth as depth_lib
from ttsjax.world import episodes

MAX_DEPTH = 100.0
FRONT, LEFT, RIGHT, REAR, DOWN = range(5)


# ---- the NumPy transcription (from the module docstring, not from the code) ----------------------------------
def np_view(c, p, yaw):
    """The documented rule in the UAV's frame: down when -u > max(|f|, |l|), else by the horizontal bearing."""
    v = np.asarray(c, float) - np.asarray(p, float)
    f = v[0] * math.cos(yaw) + v[1] * math.sin(yaw)
    lft = -v[0] * math.sin(yaw) + v[1] * math.cos(yaw)
    if -v[2] > max(abs(f), abs(lft)):
        return DOWN
    b = math.degrees(math.atan2(lft, f))
    if abs(b) <= 45:
        return FRONT
    if 45 < b <= 135:
        return LEFT
    if -135 <= b < -45:
        return RIGHT
    return REAR


def np_clean(img):
    img = np.where(np.isnan(img), 0.0, img)
    return np.clip(img, 0.0, MAX_DEPTH)


def np_window_min(img, row, col, roi):
    """Min depth over pixels whose centres lie within roi/2 (image fraction, at least the pixel) of (row, col)."""
    h, w = img.shape
    out = MAX_DEPTH
    for i in range(h):
        for j in range(w):
            if abs(i - row) / h < max(roi / 2, 0.5 / h + 1e-9) and abs(j - col) / w < max(roi / 2, 0.5 / w + 1e-9):
                out = min(out, np_clean(img[i, j]))
    return out


def np_central_min(img, roi):
    h, w = img.shape
    rows = [i for i in range(h) if abs((i + 0.5) / h - 0.5) < max(roi / 2, 0.5 / h + 1e-9)]
    cols = [j for j in range(w) if abs((j + 0.5) / w - 0.5) < max(roi / 2, 0.5 / w + 1e-9)]
    return float(np_clean(img[np.ix_(rows, cols)]).min())


def np_basis(view, yaw):
    """(forward, right, up) world vectors of a view (docs/ARCHITECTURE.md, "Cameras")."""
    heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    if view == DOWN:
        return np.array([0.0, 0.0, -1.0]), right, heading
    a = yaw + (0.0, 0.5 * math.pi, -0.5 * math.pi, math.pi)[view]
    return (np.array([math.cos(a), math.sin(a), 0.0]), np.array([math.sin(a), -math.cos(a), 0.0]),
            np.array([0.0, 0.0, 1.0]))


def np_pixel(c, p, yaw, view, h, w):
    v = np.asarray(c, float) - np.asarray(p, float)
    fwd, right, up = np_basis(view, yaw)
    depth_along = v @ fwd
    x, y = (v @ right) / depth_along, (v @ up) / depth_along        # tan(45 deg) = 1
    return (int(np.clip(math.floor((1 - y) / 2 * h), 0, h - 1)), int(np.clip(math.floor((x + 1) / 2 * w), 0, w - 1)))


def random_case(seed, b=12, n=6, k=5, res=12):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-50, 50, (b, 3)) + [0, 0, 60]
    yaw = rng.uniform(-math.pi, math.pi, b)
    cand = pos[:, None] + rng.normal(0, 10, (b, n, 3))
    depth = rng.uniform(0.5, 120.0, (b, k, res, res))
    depth[rng.random(depth.shape) < 0.02] = np.nan
    depth[rng.random(depth.shape) < 0.02] = np.inf
    roi = rng.uniform(0.1, 1.0, b)
    cam = jax.vmap(depth_lib.camera_frames)(jnp.asarray(pos, jnp.float32), jnp.asarray(yaw, jnp.float32))
    return pos, yaw, cand, depth.astype(np.float32), roi, cam


SCORE = jax.jit(scoring.score, static_argnames=("safety",))
SELECT = jax.jit(scoring.select, static_argnames=("safety",))


def _score(mode, pos, cand, depth, roi, cam, goal=None):
    goal = pos + [100.0, 0, 0] if goal is None else goal
    return SCORE(jnp.asarray(cand, jnp.float32), jnp.asarray(pos, jnp.float32),
                         jnp.asarray(goal, jnp.float32), jnp.asarray(depth), roi=jnp.asarray(roi, jnp.float32),
                         safety=mode, cam_pos=cam[0], cam_mat=cam[1], fovy=90.0)


def test_paper_view_matches_the_numpy_transcription():
    pos, yaw, cand, depth, roi, cam = random_case(0)
    terms = _score("paper_view", pos, cand, depth, roi, cam)
    want = np.array([[np_central_min(depth[i, np_view(c, pos[i], yaw[i])], roi[i]) for c in cand[i]]
                     for i in range(len(pos))])
    views = np.array([[np_view(c, pos[i], yaw[i]) for c in cand[i]] for i in range(len(pos))])
    assert set(views.ravel()) == {FRONT, LEFT, RIGHT, REAR, DOWN}          # every view is exercised
    np.testing.assert_allclose(np.asarray(terms.clearance), want, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(terms.safety), np.log1p(want), rtol=1e-5)
    got_views = jax.vmap(scoring.candidate_view)(jnp.asarray(cand, jnp.float32), jnp.asarray(pos, jnp.float32),
                                                  cam[1])
    np.testing.assert_array_equal(np.asarray(got_views), views)


def test_paper_pixel_matches_the_numpy_transcription():
    pos, yaw, cand, depth, roi, cam = random_case(1)
    terms = _score("paper_pixel", pos, cand, depth, roi, cam)
    h, w = depth.shape[-2:]
    want = np.zeros(cand.shape[:2])
    for i in range(len(pos)):
        for j, c in enumerate(cand[i]):
            view = np_view(c, pos[i], yaw[i])
            want[i, j] = np_window_min(depth[i, view], *np_pixel(c, pos[i], yaw[i], view, h, w), roi[i])
    np.testing.assert_allclose(np.asarray(terms.clearance), want, rtol=1e-6)


def test_the_view_rule_on_hand_built_directions():
    pos, yaw = np.zeros(3), 0.0
    cam = depth_lib.camera_frames(jnp.zeros(3), jnp.float32(yaw))
    cases = {(10, 0, 0): FRONT, (0, 10, 0): LEFT, (0, -10, 0): RIGHT, (-10, 0, 0): REAR, (1, 0, -10): DOWN,
             (10, 3, -9): FRONT,        # 41 deg below the horizon, inside the front image
             (10, 9, -10.5): DOWN,      # 38 deg below, but at a 42 deg bearing: inside the down image
             (3, -1, 10): FRONT, (-1, -3, 10): RIGHT,   # mostly up: no view sees it, read by bearing
             (0, 0, 0): FRONT}          # zero length
    for c, view in cases.items():
        assert np_view(c, pos, yaw) == view, c
        assert int(scoring.candidate_view(jnp.asarray([c], jnp.float32), jnp.zeros(3), cam[1])[0]) == view, c


def test_a_view_reading_is_the_paper_minimum_when_taken_over_all_views():
    # no NaN here: `paper_clearance` relies on NaN propagating through XLA's min reduction, which XLA:CPU does
    # not always do for batched input (a NaN pixel can then be skipped instead of counting as 0 m)
    pos, yaw, cand, depth, roi, cam = random_case(2)
    depth = np.where(np.isnan(depth), -1.0, depth).astype(np.float32)
    per_view = scoring.view_clearances(jnp.asarray(depth), jnp.asarray(roi, jnp.float32))
    np.testing.assert_array_equal(np.asarray(per_view).min(-1),
                                  np.asarray(scoring.paper_clearance(jnp.asarray(depth), jnp.asarray(roi))))


def test_the_readings_change_the_choice_paper_makes():
    # A wall 3 m ahead fills the front view's centre; the left view is open. The goal is ahead, so "paper"
    # (one d for everyone) takes the step ahead; both per-candidate readings take the open side.
    pos = np.array([0.0, 0.0, 20.0])
    cam = depth_lib.camera_frames(jnp.asarray(pos, jnp.float32), jnp.float32(0.0))
    depth = np.full((5, 16, 16), 100.0, np.float32)
    depth[FRONT, 4:12, 4:12] = 3.0
    cand = np.array([[10.0, 0, 20], [0, 10.0, 20]])
    goal = np.array([100.0, 0, 20])
    paper = _score("paper", pos, cand, depth, 0.5, cam, goal)
    np.testing.assert_allclose(np.asarray(paper.clearance), [3.0, 3.0])
    for mode in ("paper_view", "paper_pixel"):
        terms = _score(mode, pos, cand, depth, 0.5, cam, goal)
        np.testing.assert_allclose(np.asarray(terms.clearance), [3.0, 100.0])
        # by hand: 0.5 log 4 + 0.3 + 0.2 tanh 1 = 1.1455 against 0.5 log 101 + 0.15 + 0.2 tanh 1 = 2.6099
        np.testing.assert_allclose(np.asarray(terms.total), [0.5 * math.log(4) + 0.3 + 0.2 * math.tanh(1),
                                                             0.5 * math.log(101) + 0.15 + 0.2 * math.tanh(1)],
                                   rtol=1e-5)
    sel = {m: int(SELECT(jnp.asarray(cand, jnp.float32), jnp.asarray(pos, jnp.float32),
                          jnp.asarray(goal, jnp.float32), jnp.asarray(depth), safety=m, cam_pos=cam[0],
                          cam_mat=cam[1]).index) for m in ("paper", "paper_view", "paper_pixel")}
    assert sel == {"paper": 0, "paper_view": 1, "paper_pixel": 1}
    # the pixel reading sees more than the view's centre: a candidate at a 130 deg bearing is in the left view,
    # 40 deg off its axis (column 1 of 16); a post at that image edge (columns 0-2) is outside the central RoI
    # (columns 4-11), so "paper_view" reads the open 100 m and "paper_pixel" the post
    depth[LEFT, 6:10, 0:3] = 2.0
    a = math.radians(130)
    side = np.array([[10 * math.cos(a), 10 * math.sin(a), 20.0]])
    view = float(_score("paper_view", pos, side, depth, 0.5, cam).clearance[0])
    pixel = float(_score("paper_pixel", pos, side, depth, 0.5, cam).clearance[0])
    assert view == 100.0 and pixel == 2.0


@pytest.mark.parametrize("mode", ["paper_view", "paper_pixel"])
def test_degenerate_inputs(mode):
    pos = np.zeros(3)
    cam = depth_lib.camera_frames(jnp.zeros(3), jnp.float32(0.0))
    cand = np.array([[5.0, 0, 0], [np.nan, 0, 0]])
    depth = np.full((5, 8, 8), np.nan, np.float32)
    terms = _score(mode, pos, cand, depth, 0.5, cam)
    assert float(terms.clearance[0]) == 0.0                      # NaN depth is 0 m: unknown is unsafe
    assert float(terms.total[1]) == scoring.INVALID_SCORE        # a non-finite candidate
    nan_roi = _score(mode, pos, cand[:1], np.full((5, 8, 8), 50.0, np.float32), np.nan, cam)
    assert float(nan_roi.clearance[0]) == 0.0
    empty = _score(mode, pos, cand[:1], np.zeros((5, 0, 0), np.float32), 0.5, cam)
    assert float(empty.clearance[0]) == MAX_DEPTH
    with pytest.raises(ValueError, match="cam_mat"):
        scoring.score(jnp.asarray(cand), jnp.zeros(3), jnp.ones(3), jnp.asarray(depth), safety=mode)


def test_paper_view_with_apparent_perception_runs_closed_loop():
    """Smoke: the evaluator runs "paper_view" safety (and the "apparent" perception, one compile for both) on two
    CI episodes, and its candidates get different safety terms within a decision, which "paper" never gives."""
    cfg = EV.EvalConfig(p_max=3, s_max=1, engine="rigid", resolution=8, max_decisions=4, batch_size=2,
                        decision_time=2.0, safety="paper_view", perception="apparent")
    ev = EV.Evaluator(cfg)
    eps = episodes.load_split("ci_uo")[:2]
    out = list(ev.run(eps, ev.default_params(3, 1)))
    records = [r for recs, _ in out for r in recs]
    table = [row for _, t in out for row in t.to_pylist()]
    assert len(records) == 2 and all(1 <= r.decisions <= 4 for r in records)
    safety = [np.asarray(row["score_safety"]) for row in table]
    assert all(np.isfinite(s).all() and (s >= 0).all() for s in safety)
    assert any(np.ptp(s) > 0 for s in safety)
