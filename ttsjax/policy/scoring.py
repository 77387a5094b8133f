"""The Explore-Refine-Select candidate score, as a jit/vmap/grad-friendly library.

    total = w_obs * S_obs + w_tar * S_tar + w_prog * S_prog            (weights default 0.5 / 0.3 / 0.2)
    S_obs  = log(d + 1)                                                d >= 0 a clearance in metres
    S_tar  = (cos(c - p, v_tar) + 1) / 2
    S_prog = tanh(||c - p|| / alpha)                                   alpha default 10 m

Safety modes (static): how the clearance d is obtained.
  "paper":     d_safe = min over the K depth views of the minimum depth inside each view's central region of
               interest (`roi` = central fraction of each image axis; 0.5 = the middle 128 x 128 of 256 x 256).
               Taken at the current position, so it is the same for every candidate (as published: it cannot
               change the argmax; see `experiments/` for the measurement).
  "corridor":  candidate-conditioned, from the same depth images: points q on the segment p -> c are projected
               into every view that sees them; the clearance is min over q and views of
               (observed depth through q) - (distance from the camera to q). Negative means the segment goes
               behind an observed surface (through an obstacle); clipped at 0 in S_obs. Points no view sees
               (e.g. straight up) add no constraint. Needs `cam_pos`, `cam_mat`, `fovy`.
  "paper_view": the published term read per candidate. The paper: "S_obs = log(d_safe + 1), d_safe = the minimum
               depth inside the central region of interest of the K = 5 depth views (front, back, left, right,
               down)" (/work/shared/REFERENCE.md's wording). Read here as: the central-RoI minimum depth of the ONE
               view the candidate points into, d = RoI-min(view(c)), so the term differs between candidates.
               view(c) = the view whose optical axis has the largest cosine with c - p (`candidate_view`; axes from
               `cam_mat`). For the five levelled 90-degree views, with (f, l, u) the components of c - p along the
               UAV's heading, its left and up: front / left / right / rear by the horizontal bearing b = atan2(l, f)
               (|b| <= 45 deg front, 45 < b <= 135 left, -135 <= b < -45 right, else rear; ties go to the earlier of
               front, left, right, rear), and down when -u > max(|f|, |l|) (it points mostly downward: exactly the
               directions inside the down view's image). A candidate pointing mostly up lies in no view and is read
               in the horizontal view of its bearing; a zero-length one in the front view. Needs `cam_mat`.
  "paper_pixel": a second reading of "region of interest": the RoI of the same size (`roi` of each axis) centred
               on the candidate's own pixel (the pixel its direction c - p falls in, in view(c); clipped into the
               image for a candidate pointing mostly up; the window shrinks where it meets the border), instead of
               the image centre: d = min depth in that window. It reads where the UAV would go, at the published
               RoI size. Needs `cam_pos`, `cam_mat`, `fovy`.
  (Not added: "min over the views the candidate's direction falls in": a direction lies in exactly one of the
  five views except on their shared edges, so that reading equals "paper_view" almost everywhere.)
  "geometric": privileged upper bound: the exact distance from points on p -> c to the nearest obstacle or the
               ground, from the scene's geoms (`geoms`, a `collision.DeviceGeoms` with the same leading batch
               shape as `position`).

Goal modes (static): what `goal` means.
  "oracle":   `goal` is the true target position (as published; privileged).
  "estimate": `goal` is a noisy target estimate (see `noisy_goal` for the stated noise model).
  "bearing":  `goal` is a world-frame direction (the initial bearing from the instruction); v_tar = goal.

Defined results for degenerate input (never NaN in the total):
  - a zero-length candidate (||c - p|| < eps): S_tar = 0.5 (cos taken as 0), S_prog = 0;
  - v_tar of zero length or non-finite (at the goal, unknown goal): S_tar = 0.5 for every candidate;
  - a non-finite candidate (or position): all terms 0 and total = INVALID_SCORE (below any valid total);
  - depth: +inf and values above `max_depth` are clipped to `max_depth`, NaN and negatives count as 0 m
    (unknown is unsafe); no pixels at all (K, H or W = 0) gives d = max_depth, in every depth-reading mode;
  - roi = NaN: no region of interest can be read, so d = 0 m in the "paper*" modes (unknown is unsafe; `ttsjax run`
    refuses it before this); roi <= 0 still reads the centre pixel(s), roi >= 1 the whole view;
  - no candidates (N = 0): `score` gives (..., 0) terms;
  - `select` with nothing to select (N = 0, or every candidate masked out by `valid` or non-finite): index -1
    and the current position as waypoint (stay in place): NaN only where the position itself is.
Weights, alpha and roi are traced (they may carry batch axes that broadcast against the leading shape);
changing them never recompiles.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from ttsjax.sim.views import clean_depth, project_points, roi_mask, safe_norm

SAFETY_MODES = ("paper", "corridor", "geometric", "paper_view", "paper_pixel")
GOAL_MODES = ("oracle", "bearing", "estimate")
DEFAULT_WEIGHTS = (0.5, 0.3, 0.2)
INVALID_SCORE = -1e6
_EPS = 1e-6


@struct.dataclass
class ScoreTerms:
    """Per-candidate score terms, each `(..., N)`. `clearance` is the raw d in metres behind `safety`."""

    total: jax.Array
    safety: jax.Array
    alignment: jax.Array
    progress: jax.Array
    clearance: jax.Array


@struct.dataclass
class Selection:
    """The chosen candidate: `index (...,)` int32, `waypoint (..., 3)`, and the scores it was chosen by."""

    index: jax.Array
    waypoint: jax.Array
    scores: ScoreTerms


def check_modes(safety: str, goal_mode: str) -> None:
    """Raise a ValueError naming the valid modes for an unknown safety or goal mode."""
    if safety not in SAFETY_MODES:
        raise ValueError(f"unknown safety mode {safety!r}; valid: {SAFETY_MODES}")
    if goal_mode not in GOAL_MODES:
        raise ValueError(f"unknown goal_mode {goal_mode!r}; valid: {GOAL_MODES}")


def paper_clearance(depth: jax.Array, roi: jax.Array = 0.5, max_depth: float = 100.0) -> jax.Array:
    """d_safe `(...,)`: min over views of the min depth in each view's central RoI. depth `(..., K, H, W)`."""
    k, h, w = depth.shape[-3:]
    if k * h * w == 0:
        return jnp.full(depth.shape[:-3], max_depth, depth.dtype)
    # One pass: pixels outside the RoI are lifted to max_depth by a max (a select in the reduction is ~4x
    # slower on XLA:CPU). NaN propagates through max and min, and a NaN pixel counts as 0 m, so a NaN
    # minimum means 0; clipping after the minimum equals clipping every pixel (clip is monotone).
    outside = jnp.where(roi_mask(h, w, roi), 0.0, max_depth).astype(depth.dtype)[..., None, :, :]
    m = jnp.min(jnp.min(jnp.maximum(depth, outside), axis=-1), axis=(-2, -1))
    # a NaN roi selects no pixel, which would read as the safest max_depth: count it as 0 m instead
    unknown = jnp.isnan(m) | jnp.isnan(jnp.asarray(roi, jnp.float32))
    return jnp.where(unknown, 0.0, jnp.clip(m, 0.0, max_depth))


def view_clearances(depth: jax.Array, roi: jax.Array = 0.5, max_depth: float = 100.0) -> jax.Array:
    """`(..., K)`: each view's minimum depth inside its central RoI (what "paper" takes the minimum of), with
    "paper"'s conventions (NaN and negatives 0 m, clipped to max_depth, a NaN roi 0 m). depth `(..., K, H, W)`."""
    k, h, w = depth.shape[-3:]
    if h * w == 0:
        return jnp.full(depth.shape[:-2], max_depth, depth.dtype)
    inside = roi_mask(h, w, roi)[..., None, :, :]
    m = jnp.min(jnp.where(inside, clean_depth(depth, max_depth), max_depth), axis=(-2, -1))
    return jnp.where(jnp.isnan(jnp.asarray(roi, jnp.float32))[..., None], 0.0, m)


def candidate_view(candidates, position, cam_mat) -> jax.Array:
    """`(N,)` int32: the view each candidate points into, the one whose optical axis (-z of `cam_mat (K, 3, 3)`,
    camera-to-world) has the largest cosine with c - p; ties go to the lowest view index. candidates (N, 3),
    position (3,). See the module docstring ("paper_view") for the rule in the UAV's frame."""
    axes = -cam_mat[:, :, 2]                                                    # (K, 3) unit viewing directions
    return jnp.argmax((candidates - position) @ axes.T, axis=-1).astype(jnp.int32)


def paper_view_clearance(candidates, position, depth, cam_mat, roi=0.5, max_depth: float = 100.0):
    """`(N,)`: the central-RoI minimum depth of the view each candidate points into ("paper_view"). Single decision:
    candidates (N, 3), position (3,), depth (K, H, W), cam_mat (K, 3, 3)."""
    k, h, w = depth.shape
    if k * h * w == 0:
        return jnp.full(candidates.shape[:-1], max_depth)
    return view_clearances(depth, roi, max_depth)[candidate_view(candidates, position, cam_mat)]


def paper_pixel_clearance(candidates, position, depth, cam_pos, cam_mat, fovy, roi=0.5, max_depth: float = 100.0):
    """`(N,)`: minimum depth in the RoI-sized window centred on each candidate's pixel in the view it points into
    ("paper_pixel"). The window holds the pixels whose centres lie within roi / 2 of the candidate pixel's centre
    on both axes (image fractions; at least that pixel). Single decision; shapes as `corridor_clearance`."""
    k, h, w = depth.shape
    if k * h * w == 0:
        return jnp.full(candidates.shape[:-1], max_depth)
    view = candidate_view(candidates, position, cam_mat)                        # (N,)
    direction = candidates - position
    unit = direction / jnp.maximum(safe_norm(direction), _EPS)[..., None]
    row, col, _, _ = project_points(position + unit, cam_pos, cam_mat, fovy, h, w)   # (N, K)
    n = jnp.arange(candidates.shape[0])
    row, col = row[n, view], col[n, view]
    roi = jnp.asarray(roi, jnp.float32)
    half_h = jnp.maximum(roi / 2, 0.5 / h + 1e-9)
    half_w = jnp.maximum(roi / 2, 0.5 / w + 1e-9)
    near_r = jnp.abs(jnp.arange(h)[None, :] - row[:, None]) / h < half_h        # (N, H)
    near_c = jnp.abs(jnp.arange(w)[None, :] - col[:, None]) / w < half_w        # (N, W)
    window = near_r[:, :, None] & near_c[:, None, :]
    m = jnp.min(jnp.where(window, clean_depth(depth, max_depth)[view], max_depth), axis=(-2, -1))
    return jnp.where(jnp.isnan(roi), 0.0, m)


def corridor_clearance(candidates, position, depth, cam_pos, cam_mat, fovy, *, samples: int = 16,
                       max_depth: float = 100.0) -> jax.Array:
    """Clearance `(N,)` along each segment position -> candidate, read from one decision's depth views.

    candidates (N, 3), position (3,), depth (K, H, W), cam_pos (K, 3), cam_mat (K, 3, 3) camera-to-world
    (MuJoCo convention: looks along -z, +x right, +y up), fovy (K,) degrees. Single decision; vmap for batches.
    """
    k, h, w = depth.shape
    if k * h * w == 0:
        return jnp.full(candidates.shape[:-1], max_depth)
    depth = clean_depth(depth, max_depth)
    t = jnp.arange(1, samples + 1) / samples                                    # (S,)
    q = position + t[:, None, None] * (candidates - position)[None]             # (S, N, 3)
    row, col, seen, dist = project_points(q, cam_pos, cam_mat, fovy, h, w)       # (S, N, K)
    observed = depth.reshape(k, h * w)[jnp.arange(k), row * w + col]
    margin = jnp.where(seen, observed - dist, max_depth)
    return jnp.min(margin, axis=(0, 2))


def geometric_clearance(candidates, position, geoms, *, samples: int = 16, max_depth: float = 100.0):
    """Exact clearance `(N,)`: min over points on position -> candidate of the distance to the nearest obstacle
    or the ground (privileged: reads the scene). Single decision; `geoms` a `collision.DeviceGeoms`."""
    from ttsjax.sim import collision  # the scene geometry module; imported here so the scorer works without it

    t = jnp.arange(1, samples + 1) / samples
    q = position + t[:, None, None] * (candidates - position)[None]             # (S, N, 3)
    d = jax.vmap(jax.vmap(lambda p: collision.min_clearance(geoms, p, 0.0)))(q)
    return jnp.minimum(jnp.min(d, axis=0), max_depth)


def _leading(*shapes) -> tuple[int, ...]:
    return tuple(jnp.broadcast_shapes(*shapes))


def _batched(fn, lead: tuple[int, ...], args, core_ndims):
    """Broadcast every arg to `lead` + its core shape, vmap `fn` over the flattened leading axes, unflatten."""
    flat, size = [], math.prod(lead)      # not reshape(-1, ...): -1 is ambiguous when a core axis is 0
    for a, nd in zip(args, core_ndims):
        core = a.shape[a.ndim - nd:] if nd else ()
        flat.append(jnp.broadcast_to(a, lead + core).reshape((size,) + core))
    out = jax.vmap(fn)(*flat)
    return out.reshape(lead + out.shape[1:])


def score(candidates, position, goal, depth=None, *, weights=DEFAULT_WEIGHTS, alpha=10.0, roi=0.5,
          safety: str = "paper", goal_mode: str = "oracle", cam_pos=None, cam_mat=None, fovy=90.0,
          geoms: Any = None, max_depth: float = 100.0, samples: int = 16) -> ScoreTerms:
    """Score candidate waypoints.

    Args:
      candidates: (..., N, 3) candidate waypoints, metres, world frame.
      position: (..., 3) current UAV position.
      goal: (..., 3) target position ("oracle", "estimate") or a world direction ("bearing").
      depth: (..., K, H, W) depth views in metres (needed by every mode but "geometric").
      weights: (..., 3) w_obs, w_tar, w_prog. alpha: (...,) metres. roi: (...,) central fraction per axis.
      safety, goal_mode: static mode names (see the module docstring).
      cam_pos (..., K, 3), cam_mat (..., K, 3, 3), fovy (..., K) or scalar degrees: camera geometry for
        "corridor" and "paper_pixel" ("paper_view" needs cam_mat only).
      geoms: `collision.DeviceGeoms` with leading shape (...) for "geometric".
      samples: points per segment for "corridor" / "geometric" (static).
    Returns:
      ScoreTerms with fields (..., N).
    """
    check_modes(safety, goal_mode)
    candidates = jnp.asarray(candidates, jnp.float32)
    position = jnp.asarray(position, jnp.float32)
    goal = jnp.asarray(goal, jnp.float32)
    weights = jnp.asarray(weights, jnp.float32)
    alpha = jnp.asarray(alpha, jnp.float32)
    if candidates.ndim < 2 or candidates.shape[-1] != 3:
        raise ValueError(f"candidates must have shape (..., N, 3), got {candidates.shape}")
    if weights.shape[-1:] != (3,):
        raise ValueError(f"weights must have shape (..., 3) = (w_obs, w_tar, w_prog), got {weights.shape}")

    length, finite = step_length(candidates, position)
    cand = jnp.where(finite[..., None], candidates, 0.0)
    pos = jnp.where(jnp.isfinite(position), position, 0.0)
    v_cand = jnp.where(finite[..., None], cand - pos[..., None, :], 0.0)
    v_tar = goal if goal_mode == "bearing" else goal - pos
    v_tar = jnp.where(jnp.all(jnp.isfinite(v_tar), -1, keepdims=True), v_tar, 0.0)
    tar_len = safe_norm(v_tar)
    cos = jnp.sum(v_cand * v_tar[..., None, :], -1) / jnp.maximum(length * tar_len[..., None], _EPS)
    usable = (length > _EPS) & (tar_len[..., None] > _EPS)
    alignment = jnp.where(usable, (jnp.clip(cos, -1.0, 1.0) + 1) / 2, 0.5)

    n = candidates.shape[-2]
    if safety == "paper":
        if depth is None:
            raise ValueError("safety='paper' needs depth views (..., K, H, W)")
        d = paper_clearance(jnp.asarray(depth, jnp.float32), roi, max_depth)[..., None]
        clearance = jnp.broadcast_to(d, jnp.broadcast_shapes(d.shape, alignment.shape))
    elif safety == "corridor":
        if depth is None or cam_pos is None or cam_mat is None:
            raise ValueError("safety='corridor' needs depth, cam_pos and cam_mat")
        depth = jnp.asarray(depth, jnp.float32)
        cam_pos = jnp.asarray(cam_pos, jnp.float32)
        cam_mat = jnp.asarray(cam_mat, jnp.float32)
        k = depth.shape[-3]
        fovy = jnp.broadcast_to(jnp.asarray(fovy, jnp.float32), jnp.broadcast_shapes(jnp.shape(fovy), (k,)))
        lead = _leading(cand.shape[:-2], pos.shape[:-1], depth.shape[:-3], cam_pos.shape[:-2],
                        cam_mat.shape[:-3], fovy.shape[:-1])
        fn = lambda c, p, dp, cp, cm, fv: corridor_clearance(  # noqa: E731
            c, p, dp, cp, cm, fv, samples=samples, max_depth=max_depth)
        clearance = _batched(fn, lead, (cand, pos, depth, cam_pos, cam_mat, fovy), (2, 1, 3, 2, 3, 1))
    elif safety in ("paper_view", "paper_pixel"):
        if depth is None or cam_mat is None or (safety == "paper_pixel" and cam_pos is None):
            need = "depth and cam_mat" if safety == "paper_view" else "depth, cam_pos and cam_mat"
            raise ValueError(f"safety={safety!r} needs {need}")
        depth = jnp.asarray(depth, jnp.float32)
        cam_mat = jnp.asarray(cam_mat, jnp.float32)
        roi_arr = jnp.asarray(roi, jnp.float32)
        k = depth.shape[-3]
        cam_pos = jnp.zeros(cam_mat.shape[:-1], jnp.float32) if cam_pos is None else jnp.asarray(cam_pos, jnp.float32)
        fovy = jnp.broadcast_to(jnp.asarray(fovy, jnp.float32), jnp.broadcast_shapes(jnp.shape(fovy), (k,)))
        lead = _leading(cand.shape[:-2], pos.shape[:-1], depth.shape[:-3], cam_pos.shape[:-2],
                        cam_mat.shape[:-3], fovy.shape[:-1], roi_arr.shape)
        if safety == "paper_view":
            fn = lambda c, p, dp, cp, cm, fv, r: paper_view_clearance(c, p, dp, cm, r, max_depth)  # noqa: E731
        else:
            fn = lambda c, p, dp, cp, cm, fv, r: paper_pixel_clearance(  # noqa: E731
                c, p, dp, cp, cm, fv, r, max_depth)
        clearance = _batched(fn, lead, (cand, pos, depth, cam_pos, cam_mat, fovy, roi_arr), (2, 1, 3, 2, 3, 1, 0))
    else:  # geometric
        if geoms is None:
            raise ValueError("safety='geometric' needs geoms (a collision.DeviceGeoms)")
        lead = _leading(cand.shape[:-2], pos.shape[:-1])
        size = math.prod(lead)
        cb = jnp.broadcast_to(cand, lead + (n, 3)).reshape(size, n, 3)
        pb = jnp.broadcast_to(pos, lead + (3,)).reshape(size, 3)
        gb = jax.tree.map(lambda x: x.reshape((size,) + x.shape[len(lead):]), geoms)
        clearance = jax.vmap(lambda c, p, g: geometric_clearance(c, p, g, samples=samples,
                                                                 max_depth=max_depth))(cb, pb, gb)
        clearance = clearance.reshape(lead + (n,))
    clearance = jnp.where(jnp.isnan(clearance), 0.0, clearance)
    safety_term = jnp.log1p(jnp.clip(clearance, 0.0, max_depth))

    total, progress = combine(safety_term, alignment, length, finite, weights, alpha)
    shape = total.shape
    finite = jnp.broadcast_to(finite, shape)
    zero = lambda x: jnp.where(finite, jnp.broadcast_to(x, shape), 0.0)  # noqa: E731
    return ScoreTerms(total=total, safety=zero(safety_term), alignment=zero(alignment),
                      progress=zero(progress), clearance=zero(clearance))


def step_length(candidates, position):
    """||c - p|| `(..., N)` and whether candidate and position are finite `(..., N)` (length 0 where not)."""
    candidates = jnp.asarray(candidates, jnp.float32)
    position = jnp.asarray(position, jnp.float32)
    finite = jnp.all(jnp.isfinite(candidates), -1) & jnp.all(jnp.isfinite(position), -1)[..., None]
    cand = jnp.where(finite[..., None], candidates, 0.0)
    pos = jnp.where(jnp.isfinite(position), position, 0.0)
    return safe_norm(jnp.where(finite[..., None], cand - pos[..., None, :], 0.0)), finite


def combine(safety_term, alignment, length, finite, weights, alpha):
    """The weighted total `(..., N)` from the weight-free terms, and S_prog: what `score` does after the
    terms. Re-weighting recorded terms under other weights or alpha through this function gives the choice
    `select` would make (the same arithmetic), without recomputing any clearance."""
    weights = jnp.asarray(weights, jnp.float32)
    alpha = jnp.asarray(alpha, jnp.float32)
    progress = jnp.tanh(length / jnp.maximum(alpha, _EPS)[..., None])
    w = weights[..., None, :]
    total = w[..., 0] * safety_term + w[..., 1] * alignment + w[..., 2] * progress
    shape = jnp.broadcast_shapes(total.shape, jnp.shape(finite))
    finite = jnp.broadcast_to(finite, shape)
    total = jnp.where(finite & jnp.isfinite(total), jnp.broadcast_to(total, shape), INVALID_SCORE)
    return total, progress


def select(candidates, position, goal, depth=None, *, valid=None, **kwargs) -> Selection:
    """Score and pick the argmax candidate. `valid (..., N)` masks candidates out (e.g. Par below its static
    maximum); ties go to the lowest index. Keyword arguments are those of `score`."""
    terms = score(candidates, position, goal, depth, **kwargs)
    total = terms.total
    selectable = total > INVALID_SCORE            # finite (a non-finite candidate scores INVALID_SCORE)
    if valid is not None:
        selectable = selectable & valid
        total = jnp.where(valid, total, 2 * INVALID_SCORE)
    cand = jnp.broadcast_to(jnp.asarray(candidates, jnp.float32), total.shape + (3,))
    stay = jnp.broadcast_to(jnp.asarray(position, jnp.float32), total.shape[:-1] + (3,))
    if total.shape[-1] == 0:                      # N = 0 (static): argmax of nothing
        return Selection(index=jnp.full(total.shape[:-1], -1, jnp.int32), waypoint=stay, scores=terms)
    index = jnp.argmax(total, axis=-1).astype(jnp.int32)
    waypoint = jnp.take_along_axis(cand, index[..., None, None], axis=-2)[..., 0, :]
    some = jnp.any(selectable, axis=-1)
    return Selection(index=jnp.where(some, index, -1), waypoint=jnp.where(some[..., None], waypoint, stay),
                     scores=terms)


def noisy_goal(key, target, position, *, sigma_abs=2.0, sigma_rel=0.1):
    """The "estimate" goal mode's noise model: target + N(0, sigma^2 I) with
    sigma = sigma_abs + sigma_rel * ||target - position|| (metres): a detector/estimator that is sharper up close."""
    target = jnp.asarray(target, jnp.float32)
    dist = jnp.linalg.norm(target - jnp.asarray(position, jnp.float32), axis=-1, keepdims=True)
    sigma = sigma_abs + sigma_rel * dist
    return target + sigma * jax.random.normal(key, target.shape)
