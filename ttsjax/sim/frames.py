"""The two yaw-only frames attached to the UAV, and their conversions to and from the world frame.

World: x east, y north, z up, metres; a heading `yaw` is the angle of the UAV's forward axis about +z from +x,
radians. Both UAV frames share the world's z and the UAV's forward x; they differ in the sign of y:

  body (FLU)         x forward, y LEFT, z up: right-handed, a rotation of the world frame by `yaw`. The learned
                     navigators' observations and labels use it (`ttsjax.policy.learned`).
  instruction (FRU)  x forward, y RIGHT, z up: the convention the paper's instructions and VLM prompts state
                     ("your front as the x-axis and your right as the y-axis"); left-handed. VLM replies are
                     waypoints in it (`ttsjax.policy.vlm`).

A body vector (x, y, z) is the instruction vector (x, -y, z). The formulas below are written out per frame
(not one through the other) because a negation of a rounded sum can flip the sign of a zero, and a VLM
prompt prints the converted numbers: the results must stay bit-identical to what recorded runs used.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np


def world_to_body(vec, yaw, xp=jnp):
    """World vector(s) (..., 3) -> body frame (x forward, y left, z up) at heading `yaw` (..., radians).

    A direction or offset: no translation. xp: `jax.numpy` (traceable) or `numpy`.
    """
    c, s = xp.cos(yaw), xp.sin(yaw)
    x, y, z = vec[..., 0], vec[..., 1], vec[..., 2]
    return xp.stack([c * x + s * y, -s * x + c * y, z], -1)


def body_to_world(vec, yaw, xp=jnp):
    """Body vector(s) (..., 3) (x forward, y left, z up) -> world frame; the inverse of `world_to_body`."""
    c, s = xp.cos(yaw), xp.sin(yaw)
    x, y, z = vec[..., 0], vec[..., 1], vec[..., 2]
    return xp.stack([c * x - s * y, s * x + c * y, z], -1)


def instruction_to_world(offset, position, yaw) -> np.ndarray:
    """(..., 3) instruction-frame offsets (x forward, y right, z up, metres) from a UAV at `position` (3,) with
    scalar heading `yaw` -> (..., 3) world points, float64 (NumPy, on the host)."""
    b = np.asarray(offset, np.float64)
    c, s = math.cos(float(yaw)), math.sin(float(yaw))
    dx = b[..., 0] * c + b[..., 1] * s
    dy = b[..., 0] * s - b[..., 1] * c
    return np.asarray(position, np.float64) + np.stack([dx, dy, b[..., 2]], -1)


def world_to_instruction(point, position, yaw) -> np.ndarray:
    """(..., 3) world points -> instruction-frame offsets from `position` (inverse of `instruction_to_world`)."""
    d = np.asarray(point, np.float64) - np.asarray(position, np.float64)
    c, s = math.cos(float(yaw)), math.sin(float(yaw))
    return np.stack([d[..., 0] * c + d[..., 1] * s, d[..., 0] * s - d[..., 1] * c, d[..., 2]], -1)
