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
    the point). geoms: `collision.DeviceGeoms` (G); owner (G,) int32."""
    d = point - origin
    dist = jnp.linalg.norm(d)
    u = d / jnp.maximum(dist, 1e-6)
    rel = origin - geoms.pos
    o_local = jnp.einsum("gj,gji->gi", rel, geoms.mat)
    d_local = jnp.einsum("j,gji->gi", u, geoms.mat)
    t = jnp.where(geoms.valid, ray_distance(geoms.type, geoms.size, o_local, d_local), jnp.inf)
    t_ground = jnp.where(u[2] < 0, -origin[2] / jnp.minimum(u[2], -1e-9), jnp.inf)
    best = jnp.argmin(t)
    t_best = t[best]
    beyond = jnp.minimum(t_best, t_ground) > dist + 1e-3
    return jnp.where(beyond, -3, jnp.where(t_ground < t_best, -2, owner[best]))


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
    z = 0), `max_depth` if none is met within it: what a depth image's pixel on that ray reads."""
    rel = origin - geoms.pos
    o_local = jnp.einsum("gj,gji->gi", rel, geoms.mat)
    d_local = jnp.einsum("j,gji->gi", u, geoms.mat)
    t = jnp.where(geoms.valid, ray_distance(geoms.type, geoms.size, o_local, d_local), jnp.inf)
    t_ground = jnp.where(u[2] < 0, -origin[2] / jnp.minimum(u[2], -1e-9), jnp.inf)
    return jnp.minimum(jnp.minimum(jnp.min(t), t_ground), max_depth)


def _in_view(point, cam_pos, cam_mat):
    """Whether a world point lies inside a 90 degree square view (in front of the camera, |x|, |y| <= 1 in
    tan-normalised image coordinates). cam_mat: camera-to-world (looks along -z)."""
    local = (point - cam_pos) @ cam_mat
    fwd = -local[2]
    t = jnp.tan(jnp.deg2rad(FOV_DEG) / 2)
    safe = jnp.where(fwd > 1e-6, fwd, 1.0)
    return (fwd > 1e-6) & (jnp.abs(local[0] / safe) <= t) & (jnp.abs(local[1] / safe) <= t)


def object_view(geoms, owner, object_id, points, points_valid, size, centre, cam_pos, cam_mat, down, peak,
                params: DetectorParams, stop_range) -> ObjectView:
    """One object (`object_id` in `owner`) in one view (camera cam_pos (3,), cam_mat (3, 3); `down` True for
    the down view): rules 1-5 of the module docstring; `peak` the probability before the size and
    visibility factors (detect_prob, or false_stop_prob * similarity ** sim_power)."""
    res = params.resolution
    f = res / (2 * jnp.tan(jnp.deg2rad(FOV_DEG) / 2))
    inside = jax.vmap(lambda q: _in_view(q, cam_pos, cam_mat))(points)
    own = jax.vmap(lambda q: first_hit_owner(geoms, owner, cam_pos, q) == object_id)(points)
    vis = points_valid & inside & own
    n_vis = jnp.sum(vis)
    visible = n_vis / jnp.maximum(jnp.sum(points_valid), 1)
    d = jnp.maximum(jnp.linalg.norm(centre - cam_pos), 1e-3)
    box_w = f * size[0] / d
    box_h = jnp.where(down, f * size[0], f * size[1]) / d
    kept = (n_vis > 0) & ~((box_w > params.max_box_w * res) | (box_h > params.max_box_h * res))
    centroid = jnp.sum(jnp.where(vis[:, None], points, 0.0), 0) / jnp.maximum(n_vis, 1)
    ray = centroid - cam_pos
    u = ray / jnp.maximum(jnp.linalg.norm(ray), 1e-6)
    centre_depth = surface_distance(geoms, cam_pos, u)
    px = jnp.maximum(jnp.maximum(box_w, box_h), 1e-6)
    size_factor = jax.nn.sigmoid((jnp.log(px) - jnp.log(params.px50)) / params.px_scale)
    prob = peak * size_factor * visible ** params.vis_power
    prob = jnp.where(kept & (centre_depth < stop_range), prob, 0.0)
    return ObjectView(visible=visible, box_w=box_w, box_h=box_h, kept=kept, centre_depth=centre_depth, prob=prob)


def detect_baseline(key, geoms, owner, objs: DetectorObjects, cam_pos, cam_mat, detect_prob, false_stop_prob,
                    params: DetectorParams, stop_range) -> BaselineDetection:
    """The "baseline" detector for one episode at one position (cam_pos (5, 3), cam_mat (5, 3, 3): the five
    views of `depth.camera_frames`; the stop views `STOP_VIEWS` are used). One uniform per (object, view)
    from `key`; see the module docstring."""
    views = jnp.array(STOP_VIEWS)
    down = views == 4
    n = objs.points.shape[0]
    ids = jnp.arange(n)
    peak = jnp.where(ids == 0, detect_prob, false_stop_prob * objs.similarity ** params.sim_power)

    def per_object(i, pts, pv, size, centre, pk):
        return jax.vmap(lambda c, m, dn: object_view(geoms, owner, i, pts, pv, size, centre, c, m, dn, pk, params,
                                                     stop_range))(cam_pos[views], cam_mat[views], down)

    ov = jax.vmap(per_object)(ids, objs.points, objs.points_valid, objs.size, objs.centre, peak)   # (N, V)
    ov = ov.replace(prob=jnp.where(objs.present[:, None], ov.prob, 0.0))
    fired = jax.random.uniform(key, ov.prob.shape) < ov.prob
    hit = jnp.any(fired, axis=1)
    target_stop = hit[0]
    distractor_stop = jnp.any(hit[1:])
    source = jnp.where(jnp.any(hit), jnp.argmax(hit), -1).astype(jnp.int32)    # the first object that fired
    return BaselineDetection(target_stop=target_stop, distractor_stop=distractor_stop, source=source, views=ov)
