"""RGB views with MuJoCo's C renderer: same scene and pose as the JAX depth, PNG encoding, clear errors."""

import struct
import zlib

import numpy as np
import pytest

from ttsjax.sim import collision, depth, render
from ttsjax.world import scene as sc

OK, REASON = render.available()
needs_gl = pytest.mark.skipif(not OK, reason=f"no OpenGL backend: {REASON}")


def _simple_scene():
    rows = [  # type, pos, size, rgba
        (6, (20.0, 0.0, 5.0), (2.0, 3.0, 5.0), (0.8, 0.2, 0.2, 1)),
        (2, (0.0, 15.0, 4.0), (2.5, 0, 0), (0.2, 0.8, 0.2, 1)),
        (5, (-18.0, 0.0, 4.0), (2.0, 4.0, 0), (0.2, 0.2, 0.8, 1)),
        (3, (0.0, -12.0, 4.0), (1.5, 2.0, 0), (0.8, 0.8, 0.2, 1)),
    ]
    g = sc.Geoms(type=np.array([r[0] for r in rows], np.int32), pos=np.array([r[1] for r in rows]),
                 quat=np.tile([1.0, 0, 0, 0], (len(rows), 1)), size=np.array([r[2] for r in rows]),
                 rgba=np.array([r[3] for r in rows]), category=np.zeros(len(rows), np.int32))
    return sc.Scene(name="simple", style="test", extent=(-150.0, -150.0, 150.0, 150.0), geoms=g)


def _png_decode(data: bytes) -> np.ndarray:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, w, h, ch = 8, b"", 0, 0, 1
    while pos < len(data):
        (n,), tag = struct.unpack(">I", data[pos:pos + 4]), data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        assert zlib.crc32(tag + body) & 0xFFFFFFFF == struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])[0]
        if tag == b"IHDR":
            w, h, _, color = struct.unpack(">IIBB", body[:10])
            ch = 3 if color == 2 else 1
        elif tag == b"IDAT":
            idat += body
        pos += 12 + n
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + w * ch)
    assert np.all(raw[:, 0] == 0)
    return raw[:, 1:].reshape((h, w, ch) if ch == 3 else (h, w))


def test_png_roundtrip():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (7, 5, 3), dtype=np.uint8)
    gray = rng.integers(0, 256, (4, 9), dtype=np.uint8)
    assert np.array_equal(_png_decode(render.encode_png(rgb)), rgb)
    assert np.array_equal(_png_decode(render.encode_png(gray)), gray)
    with pytest.raises(ValueError):
        render.encode_png(np.zeros((2, 2, 4), np.uint8))


def test_depth_to_gray_near_bright():
    g = render.depth_to_gray(np.array([[0.0, 10.0], [100.0, np.nan]]), size=8)
    assert g.shape == (8, 8) and g[0, 0] == 255 and g[0, 7] < g[0, 0] and g[7, 0] == 0 and g[7, 7] == 0


def test_unknown_backend_names_the_variable(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "nonsense")
    with pytest.raises(render.RenderUnavailable, match="MUJOCO_GL.*libosmesa6"):
        render._context_class()


@needs_gl
def test_gl_depth_matches_jax_depth():
    """GL z-buffer depth converted to ray distance agrees with the JAX caster on a simple scene at 64^2."""
    scene = _simple_scene()
    pos, yaw, res = np.array([1.0, 2.0, 5.0]), 0.3, 64
    jax_depth = np.asarray(depth.make_depth_fn("jax", res)(collision.to_device_geoms(scene.geoms, 8), pos, yaw))
    with render.ViewRenderer(res) as r:
        gl = r.depth("simple", scene, None, pos, yaw)
    assert gl.shape == jax_depth.shape == (5, res, res)
    err = np.abs(gl - jax_depth)
    # Silhouette pixels (a pixel centre near a geom's edge) can be a hit in one and a miss in the other.
    edge = np.zeros_like(err, bool)
    for axis in (1, 2):
        jump = np.abs(np.diff(jax_depth, axis=axis)) > 1.0
        pad = [(0, 0)] * 3
        pad[axis] = (1, 0)
        edge |= np.pad(jump, pad)
        pad[axis] = (0, 1)
        edge |= np.pad(jump, pad)
    inner = ~edge
    assert np.median(err[inner]) < 0.01
    assert np.quantile(err[inner], 0.99) < 0.05
    assert np.mean(err > 0.05) < 0.02  # including silhouettes


@needs_gl
def test_rgb_views_show_coloured_objects():
    scene = _simple_scene()
    with render.ViewRenderer(64) as r:
        img = r.rgb("simple", scene, None, np.array([0.0, 0.0, 4.0]), 0.0)
    assert img.shape == (5, 64, 64, 3) and img.dtype == np.uint8
    centre = img[:, 28:36, 28:36].reshape(5, -1, 3).mean(1)
    # front: the red box; left (+90 deg yaw): the green sphere; right: the yellow capsule; rear: the blue cylinder
    assert np.argmax(centre[0]) == 0 and np.argmax(centre[1]) == 1 and np.argmax(centre[3]) == 2
    assert centre[2][0] > centre[2][2] and centre[2][1] > centre[2][2]
