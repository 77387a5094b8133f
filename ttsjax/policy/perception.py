"""The surrogate VLM's "apparent" perception: how likely a model given 256 x 256 views is to recognise an object,
from the object's apparent size in pixels and the share of it the depth views show.

Pure array functions (single object or any leading shape; no batching inside), used by
`ttsjax.policy.proposers.SurrogateVLM(perception="apparent")`; the knobs are fields of `SurrogateParams`.

    px        = f * max(width, height) / distance,       f = vlm_px / 2   (pinhole, 90 degree field of view)
    recognise = sigmoid((ln px - ln px50) / recog_px_scale) * visible_fraction ** recog_vis_power
                (0 when no sample point of the object is visible)
    px50      = recog_px50, times unseen_px_factor for a target of a type never seen in training
    confuse_d = p_confuse * similarity_d ** confuse_power * recognise_d          (distractor d)

`visible_fraction` is judged from the depth views the proposer has (any resolution): the share of the object's
valid sample points whose observed depth is at least their distance - 1 m in a view that sees them (the same
line-of-sight rule as `proposers.visible`, applied to every sample point instead of the centre only). The views'
resolution only decides occlusion; the apparent size is taken at `vlm_px`, the resolution the VLM is given.

Why these shapes: a VLM reads an object from the pixels it covers. Its chance of naming a colour-and-class
object ("red fire hydrant") rises from chance when the object is a pixel or two to near-certain when it spans
tens of pixels; a logistic in log size is the usual psychometric form (size ratios matter, not differences).
A partly hidden object offers proportionally less evidence: the visible share multiplies the chance
(recog_vis_power = 1, the proportional choice).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

PERCEPTION_MODES = ("range", "apparent")
OCCLUSION_TOLERANCE = 1.0  # metres: a sample point is visible when the observed depth >= its distance - this
_TINY = 1e-6


def check_perception(mode: str) -> None:
    """Raise a ValueError naming the valid modes for an unknown perception mode."""
    if mode not in PERCEPTION_MODES:
        raise ValueError(f"unknown perception mode {mode!r}; valid: {PERCEPTION_MODES}")


def apparent_size_px(size, distance, vlm_px):
    """Apparent size in pixels `(...)` of an object of `size (..., 2)` = (width, height) metres at `distance (...)`
    metres, in a square pinhole view of `vlm_px` pixels and 90 degree field of view (focal length vlm_px / 2
    pixels): f * max(width, height) / distance. A distance below 1e-6 m counts as 1e-6 m."""
    f = 0.5 * jnp.asarray(vlm_px, jnp.float32)
    return f * jnp.max(jnp.asarray(size, jnp.float32), axis=-1) / jnp.maximum(distance, _TINY)


def visible_fraction(observed, seen, dist, valid):
    """Share `(...)` of an object's sample points that are visible.

    observed, seen, dist `(..., S, K)`: per sample point and view, the observed depth through the point, whether
    the view sees it, and its distance from the camera (`proposers.observed_through`); valid `(..., S)` which
    sample points exist. A point is visible when some view sees it with observed >= dist - 1 m. No valid point: 0.
    """
    clear = jnp.any(seen & (observed >= dist - OCCLUSION_TOLERANCE), axis=-1) & valid
    n = jnp.sum(valid, axis=-1)
    return jnp.where(n > 0, jnp.sum(clear, axis=-1) / jnp.maximum(n, 1), 0.0)


def recognition_probability(px, fraction, px50, scale, vis_power):
    """Probability `(...)` of recognising an object of apparent size `px` pixels with visible share `fraction`:
    sigmoid((ln px - ln px50) / scale) * fraction ** vis_power, and 0 when fraction is 0 (nothing of it is in view,
    whatever vis_power). px <= 0 gives 0; scale below 1e-6 counts as 1e-6 (a step at px50)."""
    size_term = jax.nn.sigmoid((jnp.log(jnp.maximum(px, _TINY)) - jnp.log(jnp.maximum(px50, _TINY)))
                               / jnp.maximum(scale, _TINY))
    safe_fraction = jnp.where(fraction > 0, fraction, 1.0)
    return jnp.where(fraction > 0, size_term * safe_fraction ** vis_power, 0.0)


def confusion_probability(similarity, recognition, p_confuse, power):
    """Probability `(...)` that a distractor is taken for the target: p_confuse * similarity ** power *
    recognition (its own recognition probability); similarity is clipped to [0, 1]."""
    return p_confuse * jnp.clip(similarity, 0.0, 1.0) ** power * recognition
