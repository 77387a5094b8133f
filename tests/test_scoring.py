"""The scorer against a plain NumPy version of the published formula, and hand-built cases with known answers."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsjax.policy import scoring


def reference_score(cands, pos, goal, depth, w=(0.5, 0.3, 0.2), alpha=10.0, roi=0.5):
    """The paper's formula written plainly, one candidate at a time (single decision)."""
    k, h, wd = depth.shape
    r0, r1 = int(round(h * (1 - roi) / 2)), int(round(h * (1 + roi) / 2))
    c0, c1 = int(round(wd * (1 - roi) / 2)), int(round(wd * (1 + roi) / 2))
    d_safe = min(float(depth[v, r0:r1, c0:c1].min()) for v in range(k))
    s_obs = math.log(d_safe + 1)
    out = []
    for c in cands:
        vc, vt = c - pos, goal - pos
        cos = float(np.dot(vc, vt) / (np.linalg.norm(vc) * np.linalg.norm(vt)))
        s_tar = (cos + 1) / 2
        s_prog = math.tanh(np.linalg.norm(vc) / alpha)
        out.append((w[0] * s_obs + w[1] * s_tar + w[2] * s_prog, s_obs, s_tar, s_prog))
    return np.array(out)


def test_matches_numpy_reference_on_random_inputs():
    rng = np.random.default_rng(0)
    B, N = 64, 8
    cands = rng.normal(0, 8, (B, N, 3))
    pos = rng.normal(0, 3, (B, 3))
    goal = rng.normal(0, 60, (B, 3))
    depth = rng.uniform(0.5, 100, (B, 5, 16, 16))
    w = rng.dirichlet(np.ones(3), B)
    alpha = rng.uniform(1, 50, B)
    t = jax.jit(scoring.score)(cands, pos, goal, depth, weights=w, alpha=alpha)
    for b in range(B):
        ref = reference_score(cands[b], pos[b], goal[b], depth[b], w[b], alpha[b])
        np.testing.assert_allclose(t.total[b], ref[:, 0], rtol=2e-5, atol=2e-5)
        np.testing.assert_allclose(t.safety[b], ref[:, 1], rtol=2e-5, atol=2e-5)
        np.testing.assert_allclose(t.alignment[b], ref[:, 2], rtol=2e-5, atol=2e-5)
        np.testing.assert_allclose(t.progress[b], ref[:, 3], rtol=2e-5, atol=2e-5)
        sel = scoring.select(cands[b], pos[b], goal[b], depth[b], weights=w[b], alpha=alpha[b])
        assert int(sel.index) == int(np.argmax(ref[:, 0]))
        np.testing.assert_allclose(sel.waypoint, cands[b, int(np.argmax(ref[:, 0]))], rtol=1e-6)


def test_roi_is_the_baselines_central_128_of_256():
    mask = np.asarray(scoring.roi_mask(256, 256, 0.5))
    rows = np.where(mask.any(1))[0]
    assert rows.min() == 64 and rows.max() == 191 and mask.sum() == 128 * 128
    depth = np.full((5, 256, 256), 80.0)
    depth[2, 63, 100] = 1.0     # just outside the RoI: ignored
    depth[3, 64, 64] = 7.0      # the RoI's corner: counted
    assert float(scoring.paper_clearance(depth, 0.5)) == 7.0


def test_any_leading_shape_and_traced_sweeps_do_not_recompile():
    rng = np.random.default_rng(1)
    cands = rng.normal(0, 5, (2, 3, 4, 3))
    pos, goal = np.zeros((2, 3, 3)), np.ones((2, 3, 3)) * 30
    depth = rng.uniform(1, 100, (2, 3, 5, 8, 8))

    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(w, a, r):
        return scoring.score(cands, pos, goal, depth, weights=w, alpha=a, roi=r).total

    out = [f(jnp.array(w, jnp.float32), jnp.float32(a), jnp.float32(r))
           for w, a, r in [((0.5, 0.3, 0.2), 10, 0.5), ((0.1, 0.1, 0.8), 3, 0.25), ((1, 0, 0), 50, 1.0)]]
    assert out[0].shape == (2, 3, 4)
    assert not np.allclose(out[0], out[1])
    # A grid of configurations as a batch axis: weights (C, 1, 1, 3) broadcast against the (2, 3) episodes.
    grid = rng.dirichlet(np.ones(3), 7)[:, None, None, :]
    t = scoring.score(cands, pos, goal, depth, weights=grid)
    assert t.total.shape == (7, 2, 3, 4)
    ref = scoring.score(cands, pos, goal, depth, weights=grid[3, 0, 0])
    np.testing.assert_allclose(t.total[3], ref.total, rtol=1e-6)


def test_grad_flows_to_weights_and_alpha():
    rng = np.random.default_rng(2)
    cands, pos, goal = rng.normal(0, 5, (4, 3)), np.zeros(3), np.array([20.0, 5, 0])
    depth = rng.uniform(1, 100, (5, 8, 8))

    def soft_choice(w, a):
        t = scoring.score(cands, pos, goal, depth, weights=w, alpha=a).total
        return jnp.sum(jax.nn.softmax(t * 5) * jnp.arange(4.0))

    gw, ga = jax.grad(soft_choice, argnums=(0, 1))(jnp.array([0.5, 0.3, 0.2]), 10.0)
    assert np.all(np.isfinite(gw)) and np.isfinite(ga) and np.abs(gw).sum() > 0


def test_degenerate_inputs_have_defined_results():
    depth = np.full((5, 8, 8), 50.0)
    pos = np.zeros(3)
    cands = np.array([[0, 0, 0], [np.nan, 0, 0], [np.inf, 1, 1], [10, 0, 0]], float)
    t = scoring.score(cands, pos, np.array([100.0, 0, 0]), depth)
    assert np.all(np.isfinite(t.total))
    assert float(t.alignment[0]) == 0.5 and float(t.progress[0]) == 0.0       # zero-length candidate
    assert float(t.total[1]) == scoring.INVALID_SCORE == float(t.total[2])    # non-finite candidates
    assert int(scoring.select(cands, pos, np.array([100.0, 0, 0]), depth).index) == 3
    # Goal unknown (NaN) or reached: alignment neutral for every candidate.
    t = scoring.score(cands[[0, 3]], pos, np.array([np.nan, 0, 0]), depth)
    np.testing.assert_array_equal(t.alignment, [0.5, 0.5])
    # Depth: NaN counts as 0 m, +inf as max depth, no pixels at all as max depth.
    bad = depth.copy()
    bad[0, 4, 4] = np.nan
    assert float(scoring.score(cands[[3]], pos, pos + 1, bad).clearance[0]) == 0.0
    bad[0, 4, 4] = np.inf
    assert float(scoring.score(cands[[3]], pos, pos + 1, bad).clearance[0]) == 50.0
    empty = scoring.score(cands[[3]], pos, pos + 1, np.zeros((0, 8, 8)))
    assert float(empty.clearance[0]) == 100.0 and np.isfinite(empty.total).all()
    # An entirely non-finite position: every candidate invalid, no NaN.
    t = scoring.score(cands, np.array([np.nan, 0, 0]), np.ones(3), depth)
    assert np.all(t.total == scoring.INVALID_SCORE)


def test_invalid_mode_names_are_rejected():
    with pytest.raises(ValueError, match="corridor"):
        scoring.score(np.zeros((1, 3)), np.zeros(3), np.ones(3), np.ones((5, 4, 4)), safety="nope")
    with pytest.raises(ValueError, match="bearing"):
        scoring.score(np.zeros((1, 3)), np.zeros(3), np.ones(3), np.ones((5, 4, 4)), goal_mode="nope")


def front_camera():
    """A camera at the origin looking along +x (MuJoCo convention: -z forward, +x right, +y up)."""
    mat = np.array([[0, 0, -1], [-1, 0, 0], [0, 1, 0]], float)   # columns: right=-y, up=+z, back=-x
    return np.zeros(3), mat


def wall_depth(mat, wall_x, res=32, fovy=90.0):
    """Perspective depth of the plane x = wall_x seen by a camera at the origin, per pixel centre."""
    t = math.tan(math.radians(fovy) / 2)
    j, i = np.meshgrid(np.arange(res), np.arange(res))
    d = np.stack([((j + 0.5) / res * 2 - 1) * t, (1 - (i + 0.5) / res * 2) * t, -np.ones_like(j, float)], -1)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    world = d @ mat.T
    return np.where(world[..., 0] > 0, np.minimum(wall_x / np.maximum(world[..., 0], 1e-9), 100.0), 100.0)


def test_corridor_ranks_the_candidate_through_the_wall_last():
    cam_pos, mat = front_camera()
    depth = wall_depth(mat, 10.0)[None]
    cands = np.array([[5.0, 0, 0], [8.0, 1, 0], [15.0, 0, 0], [12.0, -3, 1]])   # the last two pass the wall
    goal = np.array([40.0, 0, 0])
    t = scoring.score(cands, np.zeros(3), goal, depth, safety="corridor", cam_pos=cam_pos[None],
                      cam_mat=mat[None], fovy=90.0)
    clear = np.asarray(t.clearance)
    np.testing.assert_allclose(clear[0], 5.0, atol=0.4)     # 5 m of free space left in front of the wall
    assert clear[2] < 0 and clear[3] < 0 and clear[1] > 0
    order = np.argsort(-np.asarray(t.total))
    assert set(order[-2:]) == {2, 3}
    # The paper's safety term cannot tell them apart: it is the same number for every candidate.
    p = scoring.score(cands, np.zeros(3), goal, depth)
    assert np.ptp(np.asarray(p.safety)) == 0
    assert int(np.argmax(p.total)) == 2                      # and so it picks the longest step, through the wall


def test_corridor_ignores_points_no_camera_sees():
    cam_pos, mat = front_camera()
    depth = wall_depth(mat, 10.0)[None]
    t = scoring.score(np.array([[0.0, 0, 20]]), np.zeros(3), np.ones(3), depth, safety="corridor",
                      cam_pos=cam_pos[None], cam_mat=mat[None])
    assert float(t.clearance[0]) == 100.0


def test_bearing_goal_mode_uses_a_direction():
    depth = np.full((5, 4, 4), 50.0)
    pos = np.array([3.0, 3, 0])
    cands = pos + np.array([[10.0, 0, 0], [0, 10.0, 0]])
    t = scoring.score(cands, pos, np.array([0.0, 1, 0]), depth, goal_mode="bearing")
    np.testing.assert_allclose(t.alignment, [0.5, 1.0], atol=1e-6)


def test_noisy_goal_noise_model():
    key = jax.random.PRNGKey(0)
    target = np.tile([100.0, 0, 0], (20000, 1))
    est = np.asarray(scoring.noisy_goal(key, target, np.zeros(3), sigma_abs=2.0, sigma_rel=0.1))
    np.testing.assert_allclose(est.std(0), 12.0, rtol=0.05)
    np.testing.assert_allclose(est.mean(0), [100, 0, 0], atol=0.5)


def _central_difference(f, x, h):
    """(n,) d f / d x_i by central differences of the scalar f at the flat float64 array x."""
    out = np.zeros(x.size)
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        out[i] = (float(f(x + e)) - float(f(x - e))) / (2 * h)
    return out


def test_gradients_match_finite_differences():
    """The total score's gradient with respect to the candidates (alignment and progress move, the paper's
    clearance does not), the weights and alpha, against central differences (float32: h and tolerances
    chosen so the rounding error, ~1e-7 / h, stays well below them)."""
    rng = np.random.default_rng(4)
    cands = rng.normal(size=(3, 3)) * 6.0
    pos, goal = np.array([0.5, -0.3, 0.2]), np.array([20.0, 10.0, 3.0])
    depth = rng.uniform(2.0, 30.0, size=(5, 8, 8))
    w0, a0 = np.array([0.5, 0.3, 0.2]), 10.0

    def total(c, w, a):
        return jnp.sum(scoring.score(c.reshape(3, 3), pos, goal, depth, weights=w, alpha=a).total)

    g_c, g_w, g_a = jax.grad(total, argnums=(0, 1, 2))(jnp.asarray(cands.ravel(), jnp.float32),
                                                     jnp.asarray(w0, jnp.float32), jnp.float32(a0))
    np.testing.assert_allclose(g_c, _central_difference(lambda c: total(c, w0, a0), cands.ravel(), 1e-2),
                               rtol=2e-2, atol=2e-4)
    np.testing.assert_allclose(g_w, _central_difference(lambda w: total(cands.ravel(), w, a0), w0, 1e-2),
                               rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(g_a, _central_difference(lambda a: total(cands.ravel(), w0, a[0]), np.array([a0]),
                                                        1e-2), rtol=1e-2, atol=1e-5)
    assert np.all(np.abs(np.asarray(g_c)) > 1e-4)       # every coordinate really moves the score


def reference_select(cands, pos, goal, depth, valid=None, **kw):
    """`select`'s documented rule written plainly: the best finite, unmasked candidate by the NumPy total;
    nothing selectable (N = 0, all masked or non-finite): index -1 and the current position."""
    ok = [bool(np.all(np.isfinite(c))) and (valid is None or bool(valid[i])) for i, c in enumerate(cands)]
    if not any(ok):
        return -1, np.asarray(pos, float)
    total = reference_score(np.asarray(cands)[ok], pos, goal, depth, **kw)[:, 0]
    index = int(np.flatnonzero(ok)[int(np.argmax(total))])
    return index, np.asarray(cands[index], float)


CORRIDOR = dict(safety="corridor", cam_pos=np.zeros((5, 3)), cam_mat=np.tile(np.eye(3), (5, 1, 1)), fovy=90.0)


@pytest.mark.parametrize("safety", ["paper", "corridor"])
@pytest.mark.parametrize("case, n, depth_shape", [("N = 0", 0, (5, 8, 8)), ("K = 0", 2, (0, 8, 8)),
                                                  ("H = W = 0", 2, (5, 0, 0))])
def test_empty_candidates_or_views_keep_the_docstrings_promise(safety, case, n, depth_shape):
    """Was a ZeroDivisionError (corridor) and an argmax of nothing (select with N = 0)."""
    kw = dict(CORRIDOR) if safety == "corridor" else {"safety": "paper"}
    if depth_shape[0] == 0 and safety == "corridor":
        kw.update(cam_pos=np.zeros((0, 3)), cam_mat=np.zeros((0, 3, 3)))
    cands = np.tile(np.array([[5.0, 1.0, 0.0]]), (n, 1))
    pos, goal, depth = np.zeros(3), np.array([20.0, 0, 0]), np.full(depth_shape, 7.0)
    select = jax.jit(lambda c, p, g, d: scoring.select(c, p, g, d, **kw))
    sel = select(cands, pos, goal, depth)
    assert sel.scores.total.shape == (n,)
    if n == 0:
        assert int(sel.index) == -1
        np.testing.assert_array_equal(sel.waypoint, pos)
    else:                                              # no pixels at all: d = max_depth
        np.testing.assert_array_equal(sel.scores.clearance, [100.0] * n)
        assert int(sel.index) == 0 and np.isfinite(sel.scores.total).all()
    batched = scoring.select(np.zeros((4, n, 3)), np.zeros((4, 3)), np.ones((4, 3)), np.ones((4,) + depth_shape),
                             **kw)
    assert batched.index.shape == (4,) and batched.waypoint.shape == (4, 3)


def test_a_nan_roi_is_no_clearance_not_the_safest():
    depth = np.full((5, 8, 8), 30.0)
    cands = np.array([[5.0, 0, 0]])
    d = jax.jit(lambda r: scoring.score(cands, np.zeros(3), np.ones(3), depth, roi=r).clearance)
    assert float(d(jnp.float32(np.nan))[0]) == 0.0
    assert float(d(jnp.float32(0.5))[0]) == 30.0
    per_row = scoring.paper_clearance(jnp.asarray(np.stack([depth, depth])), jnp.array([np.nan, 0.5]))
    np.testing.assert_array_equal(per_row, [0.0, 30.0])     # a traced roi per batch row


def test_nothing_selectable_stays_in_place_like_the_numpy_reference():
    rng = np.random.default_rng(3)
    depth = rng.uniform(1, 100, (5, 16, 16))
    pos, goal = np.array([1.0, 2.0, 3.0]), np.array([40.0, 5.0, 3.0])
    cands = pos + rng.normal(0, 8, (4, 3))
    select = jax.jit(lambda c, v: scoring.select(c, pos, goal, depth, valid=v))
    all_nan = np.full((4, 3), np.nan)
    some_nan = cands.copy()
    some_nan[[0, 2]] = np.nan
    for c, valid in [(all_nan, np.ones(4, bool)), (cands, np.zeros(4, bool)), (some_nan, np.array([1, 1, 0, 1], bool)),
                     (cands, np.array([0, 1, 1, 0], bool)), (cands, np.ones(4, bool))]:
        sel = select(c, valid)
        index, waypoint = reference_select(c, pos, goal, depth, valid)
        assert int(sel.index) == index
        np.testing.assert_allclose(sel.waypoint, waypoint, rtol=1e-6)
        assert np.isfinite(sel.waypoint).all()
