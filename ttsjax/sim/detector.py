"""The stop detector: the baseline stops when the target is seen in the front or down view within 18 m.

"Seen" here: the object's centre projects inside the front (view 0) or down (view 4) image, it is within
`stop_range` of the UAV, and the line of sight from the camera to the centre is clear: the first surface a ray
cast toward it meets belongs to the object itself (exact ray casting against every geom and the ground, not
the depth image's pixel grid). Each episode's geoms carry an owner: -1 scene, 0 the target, d >= 1 the d-th
distractor. Optional detector confusion: a look-alike distractor seen by the same test triggers a false stop
with a configured probability (see `evaluate`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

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
