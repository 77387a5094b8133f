"""Hand-built cases for the stop detector and the assistant's stage hints."""

import jax.numpy as jnp
import numpy as np

from ttsjax.sim import assistant, collision, depth, detector
from ttsjax.sim.assistant import HINT_CRUISE, HINT_LANDING, HINT_LEFT, HINT_NONE, HINT_RIGHT, HINT_TAKEOFF
from ttsjax.world.scene import Geoms


def _boxes(centres, half):
    n = len(centres)
    return Geoms(type=np.full(n, 6, np.int32), pos=np.asarray(centres, float), quat=np.tile([1.0, 0, 0, 0], (n, 1)),
                 size=np.tile(half, (n, 1)).astype(float), rgba=np.ones((n, 4)), category=np.zeros(n, np.int32))


def _detect(target, extra_walls=(), position=(0.0, 0.0, 5.0), yaw=0.0):
    """Target: a 1 m box at `target`; optional walls; owner 0 = target, -1 = walls."""
    parts = [_boxes([target], [0.5, 0.5, 0.5])]
    owner = [0]
    if extra_walls:
        parts.append(_boxes(extra_walls, [0.2, 5.0, 5.0]))
        owner += [-1] * len(extra_walls)
    geoms = collision.to_device_geoms(Geoms.concatenate(parts), 8)
    owner = jnp.asarray(owner + [-1] * (8 - len(owner)), jnp.int32)
    pos = jnp.asarray(position, jnp.float32)
    cam_pos, cam_mat = depth.camera_frames(pos, jnp.float32(yaw))
    seen, _ = detector.detect(geoms, owner, jnp.asarray(target, jnp.float32), jnp.zeros((1, 3)),
                              jnp.zeros(1, bool), pos, cam_pos, cam_mat, jnp.float32(90.0), 16, 18.0)
    return bool(seen)


def test_stop_detector_range_view_and_line_of_sight():
    assert _detect((10.0, 0.0, 4.0))                                  # ahead, 10 m, clear
    assert not _detect((25.0, 0.0, 4.0))                              # beyond 18 m
    assert not _detect((10.0, 0.0, 4.0), extra_walls=[(5.0, 0.0, 5.0)])   # a wall in between
    assert not _detect((-10.0, 0.0, 4.0))                             # behind: only front and down views count
    assert not _detect((0.0, 10.0, 4.0))                              # to the left
    assert _detect((1.0, 0.5, 0.5))                                   # below: the down view
    assert _detect((0.0, 10.0, 4.0), yaw=np.pi / 2)                   # ahead once the UAV faces it


def _hint(level, position, yaw, path, depth_views=None, step=1):
    path = jnp.asarray(path, jnp.float32)
    dv = jnp.full((5, 8, 8), 50.0) if depth_views is None else jnp.asarray(depth_views, jnp.float32)
    return int(assistant.stage_hint(level, jnp.asarray(position, jnp.float32), jnp.float32(yaw), step, path,
                                    jnp.ones(path.shape[0], bool), dv))


def test_l1_hints_follow_the_reference_path():
    straight = [[0, 0, 10], [100, 0, 10]]
    assert _hint("L1_lookahead", (0, 0, 10), 0.0, straight) == HINT_CRUISE
    assert _hint("L1_lookahead", (0, 0, 10), np.pi / 2, straight) == HINT_RIGHT     # facing +y, the path goes +x
    assert _hint("L1_lookahead", (0, 0, 10), -np.pi / 2, straight) == HINT_LEFT
    climb = [[0, 0, 2], [0, 0, 20], [100, 0, 20]]
    assert _hint("L1_lookahead", (0, 0, 2), 0.0, climb) == HINT_TAKEOFF
    descend = [[0, 0, 20], [50, 0, 20], [50, 0, 3]]
    assert _hint("L1_lookahead", (49, 0, 20), 0.0, descend) == HINT_LANDING
    # The nearest point is found on a segment, not only at vertices: halfway along a long leg, still cruise.
    assert _hint("L1_lookahead", (50, 1, 10), 0.0, straight) == HINT_CRUISE


def test_l2_hints_only_when_triggered_and_none_never():
    straight = [[0, 0, 10], [100, 0, 10]]
    assert _hint("L2_lookahead", (50, 1, 10), 0.0, straight) == HINT_NONE
    assert _hint("L2_lookahead", (50, 1, 10), 0.0, straight, step=0) == HINT_CRUISE
    assert _hint("L2_lookahead", (50, 30, 10), 0.0, straight) != HINT_NONE          # 30 m off the path
    assert _hint("none", (50, 30, 10), 0.0, straight) == HINT_NONE


def test_l3_rules_on_depth():
    d = np.full((5, 8, 8), 50.0)
    d[0] = 5.0          # wall ahead, more room on the left
    d[2] = 20.0
    assert _hint("L3", (0, 0, 10), 0.0, [[0, 0, 10]], d) == HINT_LEFT
    d = np.full((5, 8, 8), 50.0)
    d[4] = 3.0          # close to the ground
    assert _hint("L3", (0, 0, 10), 0.0, [[0, 0, 10]], d) == HINT_TAKEOFF
    assert _hint("L3", (0, 0, 10), 0.0, [[0, 0, 10]]) == HINT_CRUISE
