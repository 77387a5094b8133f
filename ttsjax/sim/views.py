"""Image helpers shared by the simulator's views and the policies that read them: depth clean-up, the central
region-of-interest mask and the pinhole projection of world points into the five depth views.

They live in the sim layer because the stop detector and the assistant need them too; `ttsjax.policy.scoring`
re-exports them under their old names (`scoring.clean_depth`, `scoring.roi_mask`, `scoring.project_points`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_EPS = 1e-6  # metres: a point closer than this in front of a camera counts as behind it


def clean_depth(depth: jax.Array, max_depth: float | jax.Array = 100.0) -> jax.Array:
    """NaN and negatives -> 0 m, +inf and beyond max_depth -> max_depth."""
    depth = jnp.where(jnp.isnan(depth), 0.0, depth)
    return jnp.clip(depth, 0.0, max_depth)


def roi_mask(height: int, width: int, roi: jax.Array) -> jax.Array:
    """(..., H, W) bool: pixels whose centre lies in the central `roi` fraction of both axes.

    For H = W = 256 and roi = 0.5 this is exactly rows and columns 64..191 (the baseline's central 128 x 128).
    The centre pixel(s) are always included, so a tiny roi still reads something.
    """
    roi = jnp.asarray(roi)[..., None, None]
    u = (jnp.arange(height) + 0.5) / height - 0.5
    v = (jnp.arange(width) + 0.5) / width - 0.5
    half_h = jnp.maximum(roi / 2, 0.5 / height + 1e-9)
    half_w = jnp.maximum(roi / 2, 0.5 / width + 1e-9)
    return (jnp.abs(u)[:, None] < half_h) & (jnp.abs(v)[None, :] < half_w)


def project_points(points, cam_pos, cam_mat, fovy, height: int, width: int):
    """Project world points `(..., 3)` into K pinhole views.

    cam_pos (K, 3), cam_mat (K, 3, 3) camera-to-world (MuJoCo: looks along -z, +x right, +y up), fovy (K,) or
    scalar vertical field of view in degrees. Returns `row, col` (..., K) int32 (clipped into the image),
    `seen` (..., K) bool (in front of the camera and inside the image) and `dist` (..., K) the distance from
    each camera to the point, i.e. the perspective depth the point would have in that view.
    """
    k = cam_pos.shape[0]
    rel = points[..., None, :] - cam_pos                                        # (..., K, 3)
    local = jnp.einsum("...kj,kji->...ki", rel, cam_mat)                        # R^T (q - c)
    forward = -local[..., 2]
    tan_half = jnp.tan(jnp.deg2rad(jnp.broadcast_to(jnp.asarray(fovy, jnp.float32), (k,))) / 2)
    safe_fwd = jnp.where(forward > _EPS, forward, 1.0)
    x = local[..., 0] / safe_fwd / (tan_half * (width / height))               # in [-1, 1] inside the image
    y = local[..., 1] / safe_fwd / tan_half
    col = jnp.floor((x + 1) / 2 * width).astype(jnp.int32)
    row = jnp.floor((1 - y) / 2 * height).astype(jnp.int32)
    seen = (forward > _EPS) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    return jnp.clip(row, 0, height - 1), jnp.clip(col, 0, width - 1), seen, safe_norm(rel)


def safe_norm(v):
    """`(...,)` Euclidean norm over the last axis of `v (..., n)`, 0 for a zero vector, with a finite gradient
    there (the square root never sees 0)."""
    sq = jnp.sum(v * v, -1)
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)
