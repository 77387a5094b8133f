"""The stop detector: the baseline stops when GroundingDINO boxes the target in the front or down view and the
depth at the box's centre pixel reads < 18 m. Two models (`EvalConfig.detector`):

"oracle" (the default; `detect`): the object's centre projects inside the front (view 0) or down (view 4)
image, it is within `stop_range` of the UAV, and the line of sight from the camera to the centre is clear:
the first surface a ray cast toward it meets belongs to the object itself (exact ray casting against every
geom and the ground, not the depth image's pixel grid). Each episode's geoms carry an owner: -1 scene, 0 the
target, d >= 1 the d-th distractor. Optional detector confusion: a look-alike distractor seen by the same
test triggers a false stop with a configured probability (see `ttsjax.evaluation.env`).

"baseline" (`detect_baseline`): the failure modes of the baseline's detector (TravelUAV
`dino_monitor_online.py`: GroundingDINO on the 1024 x 1024 front and down RGB images, box threshold 0.6,
boxes wider than 60 % or taller than 50 % of the image discarded, a stop when the depth image at a kept
box's centre pixel reads < 18 m), modelled per object (the target and each distractor) and per stop view
(front, down) with exact ray casts, at the detector resolution R (`DetectorParams.resolution`, 1024) of a
90 degree pinhole camera, focal length f = R / 2 pixels:
  1. visible points: the object's valid sample points (`ttsjax.world.objects.sample_points`: its parts'
     centres) that lie inside the view (in front of the camera, inside the image) and whose ray from the
     camera first meets the object itself (`first_hit_owner`); visible fraction v = visible / valid points.
     No visible point: no box.
  2. box size in pixels, d the distance from the camera to the object's centre: front view width f w / d,
     height f h / d (w, h = `objects.object_size`: footprint diameter, height); down view both f w / d.
  3. box-size rule: a box wider than max_box_w R or taller than max_box_h R is discarded (so a detector
     that sees the object very close, filling the image, misses it: the baseline's rule).
  4. box centre = the projection of the centroid of the visible points (inside the image: the view's cone
     is convex); the depth read there is the first surface (anything: the object, an occluder in front of
     it, the ground) along that pixel's ray, 100 m if nothing (`surface_distance`). Stop only if it is
     < stop_range: a centre that falls on the background beyond the object (a thin or hollow shape) misses,
     a nearer occluder at the centre makes a stop although the object itself is farther (a far stop).
  5. detection probability, px = max(box width, box height):
         target      p = detect_prob * S(px) * v ** vis_power
         distractor  p = false_stop_prob * similarity ** sim_power * S(px) * v ** vis_power
     with S(px) = sigmoid((ln px - ln px50) / px_scale), and p = 0 when the box is discarded, absent, or
     its centre depth is >= stop_range. Every (object, view) pair draws once per decision (independent
     uniforms from the decision's key); the UAV stops if any draw fires. The result says which object
     fired (`BaselineDetection.source`), so a stop can be attributed to the target or a distractor.
Differences from the baseline: GroundingDINO's confidence is a smooth function of apparent size and
visibility instead of a network on rendered pixels (its defaults are reasoned, not fitted: see
`DetectorParams`); the box is the object's projected size, not a fitted box (no partial boxes, no merged
boxes of neighbouring objects); the text threshold (0.4) and the prompt wording are not modelled; the
depth at the centre is exact metric depth, not uint8 depth / 2.55 (0.39 m steps).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from ttsjax.sim.depth import ray_distance
from ttsjax.sim.views import project_points

STOP_VIEWS = (0, 4)  # front, down


def first_hit_owner(geoms, owner, origin, point):
    """Owner id of the first geom hit by the ray origin -> point (-2 for the ground, -3 for nothing before
    the point). geoms: `collision.DeviceGeoms` (G); owner (G,) int32. Every geom is tested (the reference
    of the culled `object_views`)."""
    d = point - origin
    dist = jnp.linalg.norm(d)
    u = d / jnp.maximum(dist, 1e-6)
    rel = origin - geoms.pos
    o_local = jnp.einsum("gj,gji->gi", rel, geoms.mat)
    d_local = jnp.einsum("j,gji->gi", u, geoms.mat)
    t = jnp.where(geoms.valid, ray_distance(geoms.type, geoms.size, o_local, d_local), jnp.inf)
    best = jnp.argmin(t)
    return _hit_owner(t[best], owner[best], _ground_hit(origin, u), dist)


def _ground_hit(origin, u):
    """Distance along origin + t u (u (..., 3)) to the ground plane z = 0, inf if the ray does not descend."""
    return jnp.where(u[..., 2] < 0, -origin[..., 2] / jnp.minimum(u[..., 2], -1e-9), jnp.inf)


def _hit_owner(t_best, owner_best, t_ground, dist):
    """`first_hit_owner`'s answer from the nearest geom hit (t_best, its owner), the ground's t and the
    distance to the point."""
    beyond = jnp.minimum(t_best, t_ground) > dist + 1e-3
    return jnp.where(beyond, -3, jnp.where(t_ground < t_best, -2, owner_best))


def sees_object(geoms, owner, object_id, centre, position, cam_pos, cam_mat, fovy, resolution: int,
                stop_range):
    """Whether object `object_id` (centre (3,)) is detected from `position` (see the module docstring)."""
    row, col, seen, dist = project_points(centre, cam_pos, cam_mat, fovy, resolution, resolution)
    in_view = jnp.any(seen[jnp.array(STOP_VIEWS)])
    near = jnp.linalg.norm(centre - position) < stop_range
    clear = first_hit_owner(geoms, owner, position, centre) == object_id
    return in_view & near & clear


def detect(geoms, owner, target, distractors, distractor_valid, position, cam_pos, cam_mat, fovy,
           resolution: int, stop_range):
    """(target seen, any distractor seen) for one episode at one position."""
    target_seen = sees_object(geoms, owner, 0, target, position, cam_pos, cam_mat, fovy, resolution, stop_range)
    ids = jnp.arange(1, distractors.shape[0] + 1)
    d_seen = jax.vmap(lambda i, c: sees_object(geoms, owner, i, c, position, cam_pos, cam_mat, fovy, resolution,
                                               stop_range))(ids, distractors)
    return target_seen, jnp.any(d_seen & distractor_valid)


# ---- the baseline's detector (detector="baseline") -------------------------------------------------------------

# Valid ranges as field metadata, in the format of `ttsjax.policy.proposers.knob` ({"range": {low, high,
# low_open}}; low / high None: unbounded), so a command line can check a value before a run.
_POSITIVE = dict(low=0.0, low_open=True)
_NON_NEGATIVE = dict(low=0.0)
_FRACTION = dict(low=0.0, low_open=True, high=1.0)
FOV_DEG = 90.0      # the detector cameras' field of view (both axes): f = R / (2 tan 45 deg) = R / 2
NO_HIT_DEPTH = 100.0  # metres: what the depth image reads where no surface is hit (the cameras' range)


def knob(default: float, valid: dict):
    """A `DetectorParams` field: its default and its valid range."""
    return struct.field(default=default, metadata={"range": dict(valid)})


@struct.dataclass
class DetectorParams:
    """Knobs of the "baseline" detector model (all traced: sweeping them never recompiles). The defaults are
    reasoned from how GroundingDINO-class open-vocabulary detectors behave, not fitted to the baseline:
    COCO-style small objects (< 32 px) are where their recall drops, objects of ~10 px are rarely found,
    objects of 40 px and more reliably.

    px50: box size (pixels, the larger side, at `resolution`) at which the size factor S is 1/2; 16 px, so
        S(10 px) = 0.28, S(32 px) = 0.80, S(40 px) = 0.86, S(64 px) = 0.94 (with px_scale 0.5).
    px_scale: width of the size sigmoid in ln-pixels (S = sigmoid((ln px - ln px50) / px_scale)); 0.5.
    vis_power: exponent of the visible fraction (v ** vis_power); 1: half hidden halves the probability.
    sim_power: exponent of a distractor's similarity to the target (`objects.similarity`); 2: a same-shape
        look-alike (similarity 0.7) fires with 0.49 of `false_stop_prob`, a same-colour other shape (0.3)
        with 0.09.
    resolution: the detector images' side, pixels; 1024 (the baseline runs GroundingDINO on 1024^2 images).
    max_box_w, max_box_h: the box-size rule, fractions of the image side; 0.6 and 0.5 (the baseline's).
    """

    px50: jax.Array = knob(16.0, _POSITIVE)
    px_scale: jax.Array = knob(0.5, _POSITIVE)
    vis_power: jax.Array = knob(1.0, _NON_NEGATIVE)
    sim_power: jax.Array = knob(2.0, _NON_NEGATIVE)
    resolution: jax.Array = knob(1024.0, _POSITIVE)
    max_box_w: jax.Array = knob(0.6, _FRACTION)
    max_box_h: jax.Array = knob(0.5, _FRACTION)


def detector_knob_ranges() -> dict[str, dict]:
    """{field: range dict (low, high, low_open)} of every `DetectorParams` knob, in field order."""
    return {f.name: f.metadata.get("range", {}) for f in dataclasses.fields(DetectorParams)}


@struct.dataclass
class DetectorObjects:
    """The N objects the baseline detector looks for in one episode: row 0 the target, rows 1.. the
    distractors. points (N, S, 3) sample points, points_valid (N, S); size (N, 2) (width, height) metres;
    centre (N, 3); present (N,) bool (False for a padding distractor); similarity (N,) to the target type
    (1 for the target)."""

    points: jax.Array
    points_valid: jax.Array
    size: jax.Array
    centre: jax.Array
    present: jax.Array
    similarity: jax.Array


@struct.dataclass
class ObjectView:
    """One object in one view (fields (...,) over objects and views): visible fraction, box width and height
    in pixels, whether the box is kept (some point visible, not discarded by the box-size rule), the depth
    read at the box centre (metres), and the detection probability."""

    visible: jax.Array
    box_w: jax.Array
    box_h: jax.Array
    kept: jax.Array
    centre_depth: jax.Array
    prob: jax.Array


@struct.dataclass
class BaselineDetection:
    """The baseline detector's verdict at one position: target_stop / distractor_stop (bool) whether a draw
    on the target / on any distractor fired; source () int32: 0 the target fired, d >= 1 distractor d fired
    (the first one) and the target did not, -1 no stop; views: the `ObjectView` (N, V) behind it."""

    target_stop: jax.Array
    distractor_stop: jax.Array
    source: jax.Array
    views: ObjectView


def surface_distance(geoms, origin, u, max_depth=NO_HIT_DEPTH):
    """Distance along the unit ray origin + t u to the first surface it meets (any geom or the ground plane
    z = 0), `max_depth` if none is met within it: what a depth image's pixel on that ray reads. Every geom is
    tested (the reference of the culled `object_views`)."""
    rel = origin - geoms.pos
    o_local = jnp.einsum("gj,gji->gi", rel, geoms.mat)
    d_local = jnp.einsum("j,gji->gi", u, geoms.mat)
    t = jnp.where(geoms.valid, ray_distance(geoms.type, geoms.size, o_local, d_local), jnp.inf)
    return _surface(jnp.min(t), _ground_hit(origin, u), max_depth)


def _surface(t_best, t_ground, max_depth):
    return jnp.minimum(jnp.minimum(t_best, t_ground), max_depth)


def _in_view(point, cam_pos, cam_mat):
    """Whether a world point lies inside a 90 degree square view (in front of the camera, |x|, |y| <= 1 in
    tan-normalised image coordinates). cam_mat: camera-to-world (looks along -z)."""
    local = (point - cam_pos) @ cam_mat
    fwd = -local[2]
    t = jnp.tan(jnp.deg2rad(FOV_DEG) / 2)
    safe = jnp.where(fwd > 1e-6, fwd, 1.0)
    return (fwd > 1e-6) & (jnp.abs(local[0] / safe) <= t) & (jnp.abs(local[1] / safe) <= t)


def _visible_points(points, points_valid, inside, own):
    """Rule 1 and the box centre's world point: (visible count, visible fraction, centroid of the visible
    points). inside, own (S,): the point is in the view, its ray first meets the object."""
    vis = points_valid & inside & own
    n_vis = jnp.sum(vis)
    visible = n_vis / jnp.maximum(jnp.sum(points_valid), 1)
    centroid = jnp.sum(jnp.where(vis[:, None], points, 0.0), 0) / jnp.maximum(n_vis, 1)
    return n_vis, visible, centroid


def _centre_ray(centroid, cam_pos):
    """Unit direction (..., 3) of the box centre's pixel ray."""
    ray = centroid - cam_pos
    return ray / jnp.maximum(jnp.linalg.norm(ray, axis=-1, keepdims=True), 1e-6)


def _view_verdict(n_vis, visible, centre_depth, size, centre, cam_pos, down, peak, params: DetectorParams,
                  stop_range) -> ObjectView:
    """Rules 2-5 from the visible points and the depth read at the box centre."""
    res = params.resolution
    f = res / (2 * jnp.tan(jnp.deg2rad(FOV_DEG) / 2))
    d = jnp.maximum(jnp.linalg.norm(centre - cam_pos), 1e-3)
    box_w = f * size[0] / d
    box_h = jnp.where(down, f * size[0], f * size[1]) / d
    kept = (n_vis > 0) & ~((box_w > params.max_box_w * res) | (box_h > params.max_box_h * res))
    px = jnp.maximum(jnp.maximum(box_w, box_h), 1e-6)
    size_factor = jax.nn.sigmoid((jnp.log(px) - jnp.log(params.px50)) / params.px_scale)
    prob = peak * size_factor * visible ** params.vis_power
    prob = jnp.where(kept & (centre_depth < stop_range), prob, 0.0)
    return ObjectView(visible=visible, box_w=box_w, box_h=box_h, kept=kept, centre_depth=centre_depth, prob=prob)


def object_view(geoms, owner, object_id, points, points_valid, size, centre, cam_pos, cam_mat, down, peak,
                params: DetectorParams, stop_range) -> ObjectView:
    """One object (`object_id` in `owner`) in one view (camera cam_pos (3,), cam_mat (3, 3); `down` True for
    the down view): rules 1-5 of the module docstring; `peak` the probability before the size and
    visibility factors (detect_prob, or false_stop_prob * similarity ** sim_power). Every ray is tested
    against every geom: the reference of `object_views` (the detector's culled form, the same answers)."""
    inside = jax.vmap(lambda q: _in_view(q, cam_pos, cam_mat))(points)
    own = jax.vmap(lambda q: first_hit_owner(geoms, owner, cam_pos, q) == object_id)(points)
    n_vis, visible, centroid = _visible_points(points, points_valid, inside, own)
    centre_depth = surface_distance(geoms, cam_pos, _centre_ray(centroid, cam_pos))
    return _view_verdict(n_vis, visible, centre_depth, size, centre, cam_pos, down, peak, params, stop_range)


# ---- the culled ray tests of `object_views` ----------------------------------------------------------------------
# A ray's answer depends only on the geoms it can hit within its reach: a point ray (camera -> sample point)
# reads the nearest hit only when it is nearer than the point (+ 1e-3 m), the box centre's ray reads it only
# up to NO_HIT_DEPTH. A geom whose bounding sphere does not meet that segment (with a float32 margin) cannot
# be that hit, so dropping it changes no answer: the nearest hit, when it matters, is among the kept geoms,
# and among equally near ones the lowest index still wins (candidates are taken in index order).
POINT_CHUNK = 16    # candidates per (object, view) group and pass of the point rays (measured: 9 on average)
CENTRE_CHUNK = 8    # candidates per box-centre ray and pass (measured: 3 on average, 10 at most)


def _meets_segment(rel, bound, axis, reach):
    """(..., G) whether spheres (centres rel (..., G, 3) relative to the segment's start, radii bound (..., G))
    can meet the segment {s axis : 0 <= s <= reach} (axis (..., 3), any length; reach (...)). Conservative:
    a margin of 1e-3 (1 + |rel|) m covers float32 rounding, as the depth caster's culling. Written per
    component (no reduction over the 3-vectors), so XLA fuses it into one elementwise loop."""
    rx, ry, rz = rel[..., 0], rel[..., 1], rel[..., 2]
    ax, ay, az = (axis[..., i, None] for i in range(3))
    aa = ax * ax + ay * ay + az * az
    s = jnp.clip((rx * ax + ry * ay + rz * az) / jnp.maximum(aa, 1e-30), 0.0, reach[..., None])
    gx, gy, gz = rx - s * ax, ry - s * ay, rz - s * az
    tol = bound + 1e-3 * (1.0 + jnp.sqrt(rx * rx + ry * ry + rz * rz))
    return gx * gx + gy * gy + gz * gz <= tol * tol


def _nearest_hits(geoms, origin, u, active, cand, chunk: int):
    """Nearest geom hit of rays in L groups: origin (L, 3), directions u (L, R, 3), active (L, R) (an inactive
    ray's answer is not used), cand (L, G) the geoms each group's rays can need. Returns (t (L, R), index
    (L, R)): the least distance over the group's candidates (inf if none) and its geom, the lowest index
    among equal distances. Candidates are taken `chunk` at a time per group, lowest index first, in passes
    until every group's are done; t is computed as `first_hit_owner` / `surface_distance` compute it."""
    g = geoms.count
    n_groups, n_rays = u.shape[:2]
    k = min(chunk, g)
    iota = jnp.arange(g, dtype=jnp.float32)                 # exact: g < 2**24
    cand = cand & jnp.any(active, axis=1, keepdims=True)    # a group without an active ray needs no tests
    count = jnp.sum(cand, axis=1)
    t0 = jnp.full((n_groups, n_rays), jnp.inf, jnp.float32)
    i0 = jnp.zeros((n_groups, n_rays), jnp.int32)

    def cond(carry):
        p = carry[0]
        return p * k < jnp.max(count)

    def body(carry):
        p, last, best_t, best_i = carry
        key = jnp.where(cand & (iota > last[:, None]), -iota, -jnp.inf)
        idx = jax.lax.top_k(key, k)[1]                      # the group's next k candidates, lowest index first
        used = jnp.take_along_axis(key, idx, axis=1) > -jnp.inf   # (not top_k's values: XLA:CPU then sorts)
        sub = jax.tree.map(lambda a: a[idx], geoms)         # (L, k, ...)
        rel = origin[:, None] - sub.pos
        o_local = jnp.einsum("lkj,lkji->lki", rel, sub.mat)
        d_local = jnp.einsum("lrj,lkji->lrki", u, sub.mat)
        t = ray_distance(sub.type[:, None], sub.size[:, None], o_local[:, None], d_local)   # (L, R, k)
        t = jnp.where((sub.valid & used)[:, None], t, jnp.inf)
        j = jnp.argmin(t, axis=-1)
        tj = jnp.take_along_axis(t, j[..., None], axis=-1)[..., 0]
        better = tj < best_t                                # ties: the earlier pass's (lower) index stays
        best_i = jnp.where(better, jnp.take_along_axis(jnp.broadcast_to(idx[:, None], t.shape), j[..., None],
                                                       axis=-1)[..., 0], best_i)
        # the last candidate taken (a reduction, not idx[:, -1]: a slice of top_k's output past its start makes
        # XLA:CPU sort the whole row instead of its top-k kernel); a group with a free slot is done
        last = jnp.where(used[:, -1], jnp.max(jnp.where(used, idx, -1), axis=1).astype(jnp.float32), jnp.float32(g))
        return p + 1, last, jnp.minimum(best_t, tj), best_i

    init = (jnp.int32(0), jnp.full(n_groups, -1.0, jnp.float32), t0, i0)
    _, _, best_t, best_i = jax.lax.while_loop(cond, body, init)
    return best_t, best_i


def object_views(geoms, owner, objs: DetectorObjects, cam_pos, cam_mat, down, peak, params: DetectorParams,
                 stop_range, point_chunk: int = POINT_CHUNK, centre_chunk: int = CENTRE_CHUNK) -> ObjectView:
    """`object_view` of every object (N) in every view (V: cam_pos (V, 3), cam_mat (V, 3, 3), down (V,);
    peak (N,)), fields (N, V), with culled ray tests: the same answers as `object_view` (the point rays'
    owners exactly, the centre depth as computed there), at a small part of the work.

    Culling (exact, see above): the point rays of one (object, view) lie within `spread` (the largest distance
    of a valid point from the object's centre) + 1e-3 m of the segment from the camera to the object's
    centre, so a geom whose bounding sphere is farther than that from it cannot be hit before any of its
    points; only points inside the view need a ray (the others are not visible whatever they hit). Each box
    centre ray keeps the geoms whose bounding sphere meets its first NO_HIT_DEPTH metres. `point_chunk` /
    `centre_chunk` (static) set the candidates per pass; they change only the work."""
    n = objs.points.shape[0]
    ids = jnp.arange(n)
    per_view = lambda f: jax.vmap(jax.vmap(f, in_axes=(None, 0, 0)), in_axes=(0, None, None))  # noqa: E731
    inside = per_view(lambda pts, c, m: jax.vmap(lambda q: _in_view(q, c, m))(pts))(objs.points, cam_pos,
                                                                                     cam_mat)     # (N, V, S)
    active = objs.points_valid[:, None] & inside
    d = objs.points[:, None] - cam_pos[None, :, None]                                            # (N, V, S, 3)
    dist = jnp.linalg.norm(d, axis=-1)
    u = d / jnp.maximum(dist, 1e-6)[..., None]
    spread = jnp.max(jnp.where(objs.points_valid, jnp.linalg.norm(objs.points - objs.centre[:, None], axis=-1),
                               0.0), axis=-1)                                                    # (N,)
    rel = geoms.pos[None] - cam_pos[:, None]                                                     # (V, G, 3)
    axis = objs.centre[:, None] - cam_pos[None]                                                  # (N, V, 3)
    near_axis = _meets_segment(rel[None], geoms.radius + spread[:, None, None] + 1e-3, axis,
                               jnp.ones(axis.shape[:2]))
    cand = geoms.valid & near_axis                                                               # (N, V, G)
    v, s, g = cam_pos.shape[0], objs.points.shape[1], geoms.count
    origin = jnp.broadcast_to(cam_pos[None], (n, v, 3)).reshape(n * v, 3)
    t_best, best = _nearest_hits(geoms, origin, u.reshape(n * v, s, 3), active.reshape(n * v, s),
                                 cand.reshape(n * v, g), point_chunk)
    t_best, best = t_best.reshape(n, v, s), best.reshape(n, v, s)
    t_ground = _ground_hit(cam_pos[None, :, None], u)
    own = _hit_owner(t_best, owner[best], t_ground, dist) == ids[:, None, None]
    n_vis, visible, centroid = jax.vmap(jax.vmap(_visible_points, in_axes=(None, None, 0, 0)))(
        objs.points, objs.points_valid, inside, own)                                             # (N, V), (N, V, 3)
    uc = _centre_ray(centroid, cam_pos[None])                                                    # (N, V, 3)
    reach = jnp.full((n, v), NO_HIT_DEPTH, jnp.float32)
    cand = geoms.valid & _meets_segment(rel[None], jnp.broadcast_to(geoms.radius, (n, v, g)), uc, reach)
    t_centre, _ = _nearest_hits(geoms, origin, uc.reshape(n * v, 1, 3), jnp.ones((n * v, 1), bool),
                                cand.reshape(n * v, g), centre_chunk)
    centre_depth = _surface(t_centre.reshape(n, v), _ground_hit(cam_pos[None], uc), NO_HIT_DEPTH)
    verdict = jax.vmap(jax.vmap(_view_verdict, in_axes=(0, 0, 0, None, None, 0, 0, None, None, None)),
                       in_axes=(0, 0, 0, 0, 0, None, None, 0, None, None))
    return verdict(n_vis, visible, centre_depth, objs.size, objs.centre, cam_pos, down, peak, params, stop_range)


def detect_baseline(key, geoms, owner, objs: DetectorObjects, cam_pos, cam_mat, detect_prob, false_stop_prob,
                    params: DetectorParams, stop_range, culled: bool = True) -> BaselineDetection:
    """The "baseline" detector for one episode at one position (cam_pos (5, 3), cam_mat (5, 3, 3): the five
    views of `depth.camera_frames`; the stop views `STOP_VIEWS` are used). One uniform per (object, view)
    from `key`; see the module docstring. culled=False tests every ray against every geom (`object_view`:
    the reference of the culled `object_views`; the same answers)."""
    views = jnp.array(STOP_VIEWS)
    down = views == 4
    n = objs.points.shape[0]
    ids = jnp.arange(n)
    peak = jnp.where(ids == 0, detect_prob, false_stop_prob * objs.similarity ** params.sim_power)

    def per_object(i, pts, pv, size, centre, pk):
        return jax.vmap(lambda c, m, dn: object_view(geoms, owner, i, pts, pv, size, centre, c, m, dn, pk, params,
                                                     stop_range))(cam_pos[views], cam_mat[views], down)

    if culled:
        ov = object_views(geoms, owner, objs, cam_pos[views], cam_mat[views], down, peak, params, stop_range)
    else:
        ov = jax.vmap(per_object)(ids, objs.points, objs.points_valid, objs.size, objs.centre, peak)   # (N, V)
    ov = ov.replace(prob=jnp.where(objs.present[:, None], ov.prob, 0.0))
    fired = jax.random.uniform(key, ov.prob.shape) < ov.prob
    hit = jnp.any(fired, axis=1)
    target_stop = hit[0]
    distractor_stop = jnp.any(hit[1:])
    source = jnp.where(jnp.any(hit), jnp.argmax(hit), -1).astype(jnp.int32)    # the first object that fired
    return BaselineDetection(target_stop=target_stop, distractor_stop=distractor_stop, source=source, views=ov)
