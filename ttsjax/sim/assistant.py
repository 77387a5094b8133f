"""The baseline's assistant: stage hints (take off / landing / left / right / cruise) at four levels.

  "L1":   a hint at every decision from the reference path: the direction from the UAV to the point
          `lookahead` metres further along the path than the path point nearest to it: take off / landing
          when that point is more than 3 m above / below and the climb is steeper than 1 in 2; else left /
          right when it lies more than 30 degrees off the heading; else cruise.
  "L2":   the L1 hint, but only when triggered: at the first decision, or when the UAV is more than
          `trigger_distance` from the reference path; otherwise no hint.
  "L3":   rules on depth (no reference path): front central depth < 10 m -> turn to the side view with more
          room; a side view < 7 m -> turn away from it; down view < 7 m -> take off; else cruise.
  "none": never a hint.
Pure single-episode functions; the level is static (chosen when the evaluator is built).
"""

from __future__ import annotations

import jax.numpy as jnp

from ttsjax.sim.views import clean_depth, roi_mask

# The hint vocabulary (the baseline's L1 assistant): an observation's `hint` is an index into HINTS.
HINTS = ("none", "take off", "landing", "left", "right", "cruise")
HINT_NONE, HINT_TAKEOFF, HINT_LANDING, HINT_LEFT, HINT_RIGHT, HINT_CRUISE = range(6)
LEVELS = ("L1", "L2", "L3", "none")


def _path_hint(position, yaw, path, path_valid, lookahead):
    """Hint toward the reference path point `lookahead` metres (of arc length) beyond the point of the path
    nearest to the UAV, and the distance from the UAV to the path."""
    seg = jnp.linalg.norm(jnp.diff(path, axis=0), axis=-1)
    seg = jnp.where(path_valid[1:], seg, 0.0)
    arc = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])
    a, b = path[:-1], path[1:]
    t = jnp.clip(jnp.sum((position - a) * (b - a), -1) / jnp.maximum(seg * seg, 1e-9), 0.0, 1.0)
    d = jnp.where(path_valid[1:], jnp.linalg.norm(a + t[:, None] * (b - a) - position, axis=-1), jnp.inf)
    d = jnp.concatenate([d, jnp.linalg.norm(path[:1] - position, axis=-1)])   # a one-point path
    nearest = jnp.argmin(d)
    near_arc = jnp.where(nearest < seg.shape[0], arc[jnp.minimum(nearest, seg.shape[0] - 1)]
                         + t[jnp.minimum(nearest, seg.shape[0] - 1)] * seg[jnp.minimum(nearest, seg.shape[0] - 1)],
                         0.0)
    last = jnp.max(jnp.where(path_valid, jnp.arange(path.shape[0]), 0))
    goal_arc = jnp.minimum(near_arc + lookahead, arc[last])
    i = jnp.clip(jnp.searchsorted(arc, goal_arc, side="right") - 1, 0, jnp.maximum(last - 1, 0))
    frac = jnp.clip((goal_arc - arc[i]) / jnp.maximum(seg[jnp.minimum(i, seg.shape[0] - 1)], 1e-6), 0.0, 1.0)
    ahead_point = path[i] + frac * (path[jnp.minimum(i + 1, last)] - path[i])
    v = ahead_point - position
    horiz = jnp.linalg.norm(v[:2])
    rel = jnp.arctan2(v[1], v[0]) - yaw
    rel = jnp.arctan2(jnp.sin(rel), jnp.cos(rel))
    vertical = (jnp.abs(v[2]) > 3.0) & (jnp.abs(v[2]) > 0.5 * horiz)
    hint = jnp.where(vertical, jnp.where(v[2] > 0, HINT_TAKEOFF, HINT_LANDING),
                     jnp.where(rel > jnp.pi / 6, HINT_LEFT, jnp.where(rel < -jnp.pi / 6, HINT_RIGHT, HINT_CRUISE)))
    return hint.astype(jnp.int32), d[nearest]


def _depth_hint(depth):
    """L3 rules on the five views (front, left, right, rear, down)."""
    k, h, w = depth.shape
    depth = clean_depth(depth)
    centre = jnp.min(jnp.where(roi_mask(h, w, 0.5), depth, jnp.inf), axis=(-2, -1))   # (K,)
    front, left, right, down = centre[0], centre[1], centre[2], centre[4]
    hint = jnp.where(front < 10.0, jnp.where(left >= right, HINT_LEFT, HINT_RIGHT),
                     jnp.where(left < 7.0, HINT_RIGHT, jnp.where(right < 7.0, HINT_LEFT,
                                                                 jnp.where(down < 7.0, HINT_TAKEOFF, HINT_CRUISE))))
    return hint.astype(jnp.int32)


def stage_hint(level: str, position, yaw, step, path, path_valid, depth, *, lookahead=10.0,
               trigger_distance=15.0):
    """The hint (int index into `HINTS`) for one episode at one decision.

    position (3,), yaw (), step () int, path (P, 3) padded reference path with path_valid (P,) bool,
    depth (K, H, W). `level` is static: one of LEVELS.
    """
    if level not in LEVELS:
        raise ValueError(f"unknown assistant level {level!r}; valid: {LEVELS}")
    if level == "none":
        return jnp.int32(HINT_NONE)
    if level == "L3":
        return _depth_hint(depth)
    hint, off_path = _path_hint(position, yaw, path, path_valid, lookahead)
    if level == "L1":
        return hint
    return jnp.where((step == 0) | (off_path > trigger_distance), hint, HINT_NONE).astype(jnp.int32)
