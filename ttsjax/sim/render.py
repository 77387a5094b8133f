"""RGB (and GL depth) images of the five camera views, rendered with MuJoCo's C renderer on the host.

The scene and the pose are the same as the JAX depth's (`ttsjax.sim.depth`): the episode's MjModel is built from
`scene_to_mjcf(map, extra=episode.object_geoms())` (cached per episode), one model camera is placed at each
view's `cam_pos` / `cam_mat` from `depth.camera_frames` (MuJoCo convention: the camera looks along its -z,
+x right, +y up), 90 degree vertical field of view, square images of `size` pixels (the baseline: 256).
Row 0 of an image is its top row, as in the depth views.

Headless OpenGL: the backend is chosen by `MUJOCO_GL` ("osmesa" when unset: Debian's `libosmesa6`, software,
any machine; "egl" on a machine with a GPU driver; "glfw" needs a display). The context is created by this
module, so `MUJOCO_GL` may be set after `import mujoco`. A machine without a working backend raises
`RenderUnavailable`, whose message names the variable and the package. `available()` probes once.

GL depth: the z-buffer is linearised to the distance along the camera axis and converted to the distance along
each pixel's ray (the JAX depth's definition); `max_depth` (100 m) where nothing is hit within it. The ground
plane of the MJCF is finite (the map's extent + 50 m); the JAX caster's is infinite, so they differ only for
rays that would meet the ground beyond it. Agreement with the JAX depth is tested in `tests/test_render.py`.

Renderers own OpenGL contexts: call `close()` (or use `with ViewRenderer(...) as r:`); a renderer left to the
interpreter's teardown prints an OpenGL error.
"""

from __future__ import annotations

import collections
import os
import struct
import threading
import zlib

import mujoco
import numpy as np

from ttsjax.sim import depth as depth_lib
from ttsjax.world import scene as scene_lib

GL_BACKENDS = ("osmesa", "egl", "glfw")
DEFAULT_GL = "osmesa"
NEAR, FAR = 0.05, 1000.0  # metres: clip planes (24-bit z-buffer: ~1 cm resolution at 100 m)


class RenderUnavailable(RuntimeError):
    """No OpenGL backend works for MuJoCo's renderer on this machine."""


def gl_backend() -> str:
    """The backend `MUJOCO_GL` selects ("osmesa" when unset)."""
    name = os.environ.get("MUJOCO_GL", "").strip().lower() or DEFAULT_GL
    return "glfw" if name in ("enable", "enabled", "on", "true", "1") else name


def _unavailable(name: str, cause: BaseException | str) -> RenderUnavailable:
    return RenderUnavailable(
        f"no OpenGL backend for MuJoCo's renderer (MUJOCO_GL={name!r}): {str(cause).rstrip('.')}. "
        "Headless machines: install Debian's libosmesa6 (apt-get install -y libosmesa6) and set "
        "MUJOCO_GL=osmesa, or set MUJOCO_GL=egl where a GPU driver with EGL (libegl1) is present.")


def _context_class():
    name = gl_backend()
    if name not in GL_BACKENDS:
        raise _unavailable(name, f"unknown value; valid: {list(GL_BACKENDS)}")
    try:
        if name == "osmesa":
            from mujoco.osmesa import GLContext
        elif name == "egl":
            from mujoco.egl import GLContext
        else:
            from mujoco.glfw import GLContext
    except Exception as e:  # ImportError, OSError (missing .so), AttributeError (PyOpenGL without the symbol)
        raise _unavailable(name, f"{type(e).__name__}: {e}") from e
    return GLContext


_PROBE: dict[str, str | None] = {}
_GL_LOCK = threading.Lock()  # one context is current per thread; creating/patching contexts is serialised


def available() -> tuple[bool, str]:
    """(True, backend) when a 16x16 frame renders; (False, reason) otherwise. Probed once per backend."""
    name = gl_backend()
    if name not in _PROBE:
        try:
            model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom type="sphere" size="1"/>'
                                                   '</worldbody></mujoco>')
            r = _make_renderer(model, 16)
            try:
                r.update_scene(mujoco.MjData(model))
                r.render()
            finally:
                r.close()
            _PROBE[name] = None
        except Exception as e:
            _PROBE[name] = str(e) if isinstance(e, RenderUnavailable) else str(_unavailable(name, e))
    err = _PROBE[name]
    return (True, name) if err is None else (False, err)


def _make_renderer(model: mujoco.MjModel, size: int) -> mujoco.Renderer:
    """A `mujoco.Renderer` whose GL context is the `MUJOCO_GL` backend, whatever `import mujoco` picked."""
    from mujoco.rendering.classic import gl_context

    cls = _context_class()
    with _GL_LOCK:
        saved = getattr(gl_context, "GLContext", None)
        gl_context.GLContext = cls
        try:
            return mujoco.Renderer(model, size, size)
        except RenderUnavailable:
            raise
        except Exception as e:
            raise _unavailable(gl_backend(), f"{type(e).__name__}: {e}") from e
        finally:
            gl_context.GLContext = saved


def _mjcf_with_camera(xml: str, size: int, fovy: float) -> str:
    cam = f'    <camera name="view" mode="fixed" pos="0 0 0" fovy="{fovy:.9g}"/>\n  </worldbody>'
    xml = xml.replace("  </worldbody>", cam, 1)
    off = max(size, 1024)
    return xml.replace('<global offwidth="1024" offheight="1024"/>', f'<global offwidth="{off}" offheight="{off}"/>')


class ViewRenderer:
    """Five-view RGB and depth of episodes' scenes. Keeps up to `cache_size` episode models (and their GL
    renderers) in an LRU cache keyed by `key` (the episode id). Not thread-safe: render from one thread."""

    def __init__(self, size: int = 256, fovy_deg: float = 90.0, max_depth: float = 100.0, cache_size: int = 16):
        self.size, self.fovy_deg, self.max_depth, self.cache_size = int(size), float(fovy_deg), max_depth, cache_size
        self._cache: collections.OrderedDict[str, tuple] = collections.OrderedDict()
        self._ray_z = None

    # ---- models ----------------------------------------------------------------------------------------
    def _entry(self, key: str, scene: scene_lib.Scene, extra: scene_lib.Geoms | None):
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        xml = _mjcf_with_camera(scene_lib.scene_to_mjcf(scene, extra=extra), self.size, self.fovy_deg)
        model = mujoco.MjModel.from_xml_string(xml)
        model.vis.map.znear = NEAR / model.stat.extent  # MuJoCo's clip planes are relative to the extent
        model.vis.map.zfar = FAR / model.stat.extent
        data = mujoco.MjData(model)
        renderer = _make_renderer(model, self.size)
        # Shadows over a city-sized scene alias badly (and cost 3x the time); reflections add nothing.
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        entry = (model, data, renderer)
        self._cache[key] = entry
        while len(self._cache) > self.cache_size:
            _, (_, _, old) = self._cache.popitem(last=False)
            old.close()
        return entry

    def _frames(self, key, scene, extra, pos, yaw, depth: bool):
        model, data, renderer = self._entry(key, scene, extra)
        cam_pos, cam_mat = depth_lib.camera_frames(np.asarray(pos, np.float64), float(yaw), xp=np)
        if depth:
            renderer.enable_depth_rendering()
        else:
            renderer.disable_depth_rendering()
        out = []
        quat = np.zeros(4)
        for v in range(len(depth_lib.VIEW_NAMES)):
            mujoco.mju_mat2Quat(quat, np.ascontiguousarray(cam_mat[v]).reshape(-1))
            model.cam_pos[0] = cam_pos[v]
            model.cam_quat[0] = quat
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            renderer.update_scene(data, camera=0)
            out.append(renderer.render().copy())
        renderer.disable_depth_rendering()
        return np.stack(out)

    def rgb(self, key: str, scene: scene_lib.Scene, extra: scene_lib.Geoms | None, pos, yaw) -> np.ndarray:
        """(5, size, size, 3) uint8 images of the views in `VIEW_NAMES` order at pos (3,) m, yaw () rad."""
        return self._frames(key, scene, extra, pos, yaw, depth=False)

    def depth(self, key: str, scene: scene_lib.Scene, extra: scene_lib.Geoms | None, pos, yaw) -> np.ndarray:
        """(5, size, size) float32 distance along each pixel's ray, metres, `max_depth` where nothing is hit."""
        z = self._frames(key, scene, extra, pos, yaw, depth=True).astype(np.float64)  # along the camera axis
        if self._ray_z is None:
            self._ray_z = -depth_lib.pixel_directions(self.size, self.fovy_deg)[..., 2]  # cos of the off-axis angle
        d = z / self._ray_z
        return np.where((z >= 0.999 * FAR) | (d > self.max_depth), self.max_depth, d).astype(np.float32)

    def episode_rgb(self, episode, pos, yaw) -> np.ndarray:
        """`rgb` of an `episodes.Episode` (its map plus its target and distractors)."""
        from ttsjax.world import maps

        return self.rgb(episode.episode_id, maps.episode_map(episode), episode.object_geoms(), pos, yaw)

    def close(self) -> None:
        while self._cache:
            _, (_, _, r) = self._cache.popitem()
            r.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------- PNG (stdlib zlib, no imaging library)

def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of a uint8 image (H, W) grayscale or (H, W, 3) RGB. Deterministic (zlib level 6)."""
    img = np.ascontiguousarray(image, np.uint8)
    if img.ndim == 2:
        color, channels = 0, 1
    elif img.ndim == 3 and img.shape[2] == 3:
        color, channels = 2, 3
    else:
        raise ValueError(f"encode_png: expected (H, W) or (H, W, 3) uint8, got shape {img.shape}")
    h, w = img.shape[:2]
    raw = np.concatenate([np.zeros((h, 1), np.uint8), img.reshape(h, w * channels)], axis=1).tobytes()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, color, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")


def depth_to_gray(depth: np.ndarray, max_depth: float = 100.0, size: int | None = None) -> np.ndarray:
    """uint8 grayscale of a depth view (H, W) metres: near = bright, `max_depth` and beyond = black, on a log
    scale (resolves 1-10 m as well as 10-100 m); nearest-neighbour upscaled to at least `size` pixels."""
    d = np.clip(np.nan_to_num(np.asarray(depth, np.float64), nan=max_depth), 0.0, max_depth)
    g = np.round(255.0 * (1.0 - np.log1p(d) / np.log1p(max_depth))).astype(np.uint8)
    if size and g.shape[0] < size:
        k = int(np.ceil(size / g.shape[0]))
        g = np.kron(g, np.ones((k, k), np.uint8))
    return g
