"""The UAV's body (x forward, y left, z up) and instruction (x forward, y right, z up) frames, hand-built."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from ttsjax.sim import frames

YAWS = [0.0, math.pi / 2, math.pi, -math.pi / 2, 0.7, -2.3]


@pytest.mark.parametrize("yaw, forward, left", [
    (0.0, [1, 0, 0], [0, 1, 0]),           # facing +x: left is +y
    (math.pi / 2, [0, 1, 0], [-1, 0, 0]),  # facing +y: left is -x
    (math.pi, [-1, 0, 0], [0, -1, 0]),
    (-math.pi / 2, [0, -1, 0], [1, 0, 0]),
])
def test_axes_by_hand(yaw, forward, left):
    for xp in (np, jnp):
        np.testing.assert_allclose(frames.body_to_world(xp.array([1.0, 0, 0]), yaw, xp=xp), forward, atol=1e-6)
        np.testing.assert_allclose(frames.body_to_world(xp.array([0.0, 1, 0]), yaw, xp=xp), left, atol=1e-6)
        np.testing.assert_allclose(frames.body_to_world(xp.array([0.0, 0, 1]), yaw, xp=xp), [0, 0, 1], atol=1e-6)
    p = np.array([10.0, -4.0, 7.0])
    # instruction frame: same forward and up, y is the right side = minus the body frame's left
    np.testing.assert_allclose(frames.instruction_to_world([1.0, 0, 0], p, yaw), p + forward, atol=1e-12)
    np.testing.assert_allclose(frames.instruction_to_world([0.0, 1, 0], p, yaw), p - np.array(left), atol=1e-12)
    np.testing.assert_allclose(frames.instruction_to_world([0.0, 0, 2], p, yaw), p + [0, 0, 2], atol=1e-12)


def test_body_is_the_instruction_frame_with_y_flipped():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(50, 3)) * 20
    p = rng.normal(size=3) * 50
    for yaw in YAWS:
        body = frames.world_to_body(v, yaw, xp=np)
        instr = frames.world_to_instruction(p + v, p, yaw)
        np.testing.assert_allclose(instr, body * [1, -1, 1], atol=1e-12)


@pytest.mark.parametrize("yaw", YAWS)
def test_round_trips(yaw):
    rng = np.random.default_rng(1)
    v = rng.normal(size=(7, 4, 3)) * 30
    p = np.array([3.0, 4.0, 12.0])
    np.testing.assert_allclose(frames.body_to_world(frames.world_to_body(v, yaw, xp=np), yaw, xp=np), v, atol=1e-12)
    np.testing.assert_allclose(frames.world_to_instruction(frames.instruction_to_world(v, p, yaw), p, yaw), v,
                               atol=1e-12)
    vj = jnp.asarray(v, jnp.float32)
    np.testing.assert_allclose(frames.body_to_world(frames.world_to_body(vj, yaw), yaw), v, atol=1e-4)


def test_batched_yaw_broadcasts():
    """A (B,) yaw with (B, 3) vectors, as the learned navigators' training batches use it."""
    yaw = np.array([0.0, math.pi / 2])
    v = np.array([[1.0, 0, 0], [1.0, 0, 0]])
    np.testing.assert_allclose(frames.body_to_world(v, yaw, xp=np), [[1, 0, 0], [0, 1, 0]], atol=1e-12)


def test_bit_identical_to_the_formulas_recorded_runs_used():
    """The instruction-frame conversions feed prompts printed with 2 decimals (a record's key): the exact
    float64 expressions, including the sign of zeros, must not drift."""
    p = np.array([1.0, 2.0, 3.0])
    for yaw in YAWS:
        c, s = math.cos(yaw), math.sin(yaw)
        for b in ([0.0, 0.0, 0.0], [5.0, -2.0, 1.0], [0.0, 3.0, 0.0]):
            w = frames.instruction_to_world(b, p, yaw)
            want = p + np.array([b[0] * c + b[1] * s, b[0] * s - b[1] * c, b[2]])
            assert w.tobytes() == want.tobytes()
            d = w - p
            back = np.array([d[0] * c + d[1] * s, d[0] * s - d[1] * c, d[2]])
            assert frames.world_to_instruction(w, p, yaw).tobytes() == back.tobytes()
