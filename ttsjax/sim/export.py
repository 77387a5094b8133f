"""One episode as a standalone MuJoCo model and its start-pose depth views, for checking ttsjax against MuJoCo C
(`ttsjax scene export`, docs/formats.md).

`export_episode` writes the episode's MJCF (map + target/distractors + the UAV body `uav` at the start pose and
yaw, with its rotor actuators) and an npz of the five start-pose depth views with their cameras:
depth (5, H, W) float32 metres in `depth.VIEW_NAMES` order; cam_pos (5, 3) metres; cam_mat (5, 3, 3)
camera-to-world (MuJoCo convention); fovy (5,) degrees; resolution (); max_depth (); view_names (5,).
`mujoco.mj_ray` on the exported model reproduces the depth (it is cast on the geoms as the model holds them).
"""

from __future__ import annotations

import functools
import re
from pathlib import Path

import numpy as np

MAX_DEPTH = 100.0
FOVY_DEG = 90.0


@functools.lru_cache(maxsize=None)
def _depth_jit(resolution: int):
    import jax

    from ttsjax.sim import depth

    return jax.jit(lambda g, p, y: depth.cast_depth(g, p, y, resolution, MAX_DEPTH, FOVY_DEG))


def start_depth(geoms, pos, yaw, resolution: int) -> np.ndarray:
    """(5, H, W) float32 depth of `geoms` (scene.Geoms) at pose (pos, yaw), with the JAX caster."""
    import jax.numpy as jnp

    from ttsjax.sim import collision

    dg = collision.to_device_geoms(geoms)
    out = _depth_jit(int(resolution))(dg, jnp.asarray(pos, jnp.float32), jnp.asarray(yaw, jnp.float32))
    return np.asarray(out, np.float32)


def episode_geoms(episode, scene=None):
    """Target + distractor geoms followed by the map's geoms (host `scene.Geoms`)."""
    from ttsjax.world import maps
    from ttsjax.world import scene as sc

    scene = scene or maps.episode_map(episode)
    return sc.Geoms.concatenate([episode.object_geoms(), scene.geoms])


def episode_mjcf(episode, scene=None, max_depth: float = MAX_DEPTH) -> str:
    """The episode's MJCF: map, target and distractors, the UAV body `uav` (free joint) at the start position
    and yaw, and its rotor actuators. The ground plane reaches `max_depth` beyond the map's extent so that
    every ground hit of a start-pose depth ray lies on it."""
    from ttsjax.sim import quadrotor
    from ttsjax.world import maps
    from ttsjax.world import scene as sc

    scene = scene or maps.episode_map(episode)
    x0, y0, x1, y1 = scene.extent
    pos = [float(v) for v in episode.start_pos]
    uav = quadrotor.uav_body_xml(quadrotor.QuadParams(), pos=pos)
    quat = [float(v) for v in sc.yaw_quat(float(episode.start_yaw))]

    def f(a):  # full precision
        return " ".join(repr(v) for v in a)

    new_tag = f'<body name="uav" pos="{f(pos)}" quat="{f(quat)}">'
    uav, n = re.subn(r'<body name="uav"[^>]*>', new_tag, uav, count=1)
    if n != 1:  # pragma: no cover - guards a change of uav_body_xml
        raise RuntimeError("uav_body_xml no longer produces <body name=\"uav\" ...>")
    xml = sc.scene_to_mjcf(scene, extra=episode.object_geoms(), uav_xml=uav,
                           ground_size=0.5 * max(x1 - x0, y1 - y0) + max_depth + 20.0,
                           model_name=episode.episode_id)
    act = quadrotor.uav_actuator_xml(quadrotor.QuadParams())
    return xml.replace("</mujoco>", act + "\n</mujoco>", 1)


def model_obstacle_geoms(model):
    """The exported model's obstacle geoms (all primitives except the ground plane and the uav body's),
    as compiled: `scene.Geoms` in model order."""
    import mujoco

    from ttsjax.world import scene as sc

    uav = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "uav")
    keep = np.flatnonzero(np.isin(model.geom_type, list(sc.GEOM_NAMES)) & (model.geom_bodyid != uav))
    n = len(keep)
    return sc.Geoms(type=model.geom_type[keep].astype(np.int32), pos=model.geom_pos[keep].copy(),
                    quat=model.geom_quat[keep].copy(), size=model.geom_size[keep].copy(),
                    rgba=model.geom_rgba[keep].astype(float), category=np.full(n, sc.CATEGORIES.index("misc"),
                                                                               np.int32))


def export_episode(episode, out_xml, out_npz=None, resolution: int = 32) -> dict:
    """Write the episode's MJCF (and, with `out_npz`, its start-pose depth and cameras); returns the npz
    arrays ({} without `out_npz`)."""
    import mujoco

    from ttsjax.sim import depth

    xml = episode_mjcf(episode)
    model = mujoco.MjModel.from_xml_string(xml)  # the exported XML must compile
    out_xml = Path(out_xml)
    out_xml.parent.mkdir(parents=True, exist_ok=True)
    out_xml.write_text(xml)
    arrays = {}
    if out_npz is not None:
        # cast on the geoms as the exported model holds them (MJCF text rounds to 6 significant digits)
        geoms = model_obstacle_geoms(model)
        dep = start_depth(geoms, episode.start_pos, episode.start_yaw, resolution)
        cam_pos, cam_mat = depth.camera_frames(np.asarray(episode.start_pos, float), float(episode.start_yaw),
                                               xp=np)
        arrays = dict(depth=dep.astype(np.float32), cam_pos=np.array(cam_pos, np.float64),
                      cam_mat=np.array(cam_mat, np.float64), fovy=np.full(5, FOVY_DEG),
                      resolution=np.int64(resolution), max_depth=np.float64(MAX_DEPTH),
                      view_names=np.array(depth.VIEW_NAMES))
        out_npz = Path(out_npz)
        out_npz.parent.mkdir(parents=True, exist_ok=True)
        with open(out_npz, "wb") as f:
            np.savez_compressed(f, **arrays)
    return arrays
