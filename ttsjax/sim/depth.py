"""Five-view perspective depth of the UAV's cameras: a pure JAX ray caster and a MuJoCo C host backend.

Cameras (docs/ARCHITECTURE.md, "Cameras"): five levelled views at the UAV centre in the order `VIEW_NAMES`,
90 degree square field of view, MuJoCo convention (the camera looks along its -z, +x right, +y up; `cam_mat`
is camera-to-world). Depth is the distance along each pixel's unit ray through the pixel centre, clipped to
`max_depth` (100 m), and `max_depth` where nothing (not even the ground plane z = 0) is hit within it.

Ray semantics follow `mujoco.mj_ray`: the depth of a ray is the first crossing of a geom's surface at a
distance >= 0. A ray that starts inside a geom therefore reports where it leaves that geom (mj_ray does the
same for every primitive). The ground is an infinite plane; it is hit by any ray with a downward component
from above (and upward from below), as mj_ray's plane with size 0.

Backends (`make_depth_fn(backend=...)`):
  "jax":    `depth_fn(geoms: DeviceGeoms, pos (3,), yaw ()) -> (5, H, W)`, single episode, jit/vmap-able.
            Exact culling, it changes no pixel (tested bitwise-close against the unculled caster):
            1. per view, geoms whose bounding sphere lies outside the view frustum or beyond `max_depth` are
               dropped; the rest are sorted by a lower bound on their distance (|centre - camera| - bounding
               radius) and taken in chunks of a static M (`chunk`); the chunk loop stops when the next
               chunk's bound is >= the view's current largest pixel depth (nothing unprocessed can then be
               nearer on any pixel);
            2. each view is split into `tiles` x `tiles` tiles, and a chunk's geoms are tested against each
               tile's own frustum; each tile intersects only its survivors, `slots` at a time, in passes
               until all are done. More survivors than M or `slots` cost passes, never a result.
            Float32: against mj_ray (float64) pixels agree to ~1e-4 m. A ray grazing an edge or a curved
            surface (chord through the geom shorter than ~1e-4 m) is ill-conditioned in float32 world
            coordinates (the ulp at 150 m is 1.5e-5 m): it can be a hit in one and a miss in the other, so
            its depth can differ by metres. Measured: ~5 such pixels per million at 1,000 geoms.
  "mujoco": `depth_fn(geom_id int32 (), pos (3,), yaw ()) -> (5, H, W)`: MuJoCo C `mj_multiRay` on the host,
            through one `jax.pure_callback` per batch (vmap_method="broadcast_all"), threaded over episodes.
            `geom_id` indexes models registered beforehand with `DepthHost.register(index, geoms)`, so the
            geometry never travels with the call.
"""

from __future__ import annotations

import concurrent.futures
import math
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ttsjax.sim.collision import BOX, CAPSULE, SPHERE, DeviceGeoms, counting_order, mujoco_xml
from ttsjax.world import scene as scene_lib

VIEW_NAMES = ("front", "left", "right", "rear", "down")
_VIEW_YAW = (0.0, 0.5 * math.pi, -0.5 * math.pi, math.pi)
BACKENDS = ("jax", "mujoco")


def camera_frames(pos, yaw, xp=jnp):
    """Camera poses of the five views. pos (3,) metres, yaw () radians ->
    cam_pos (5, 3), cam_mat (5, 3, 3) camera-to-world (columns: camera x right, y up, z backwards)."""
    pos = xp.asarray(pos)
    up = xp.asarray([0.0, 0.0, 1.0], dtype=pos.dtype)
    mats = []
    for dyaw in _VIEW_YAW:
        c, s = xp.cos(yaw + dyaw), xp.sin(yaw + dyaw)
        fwd = xp.stack([c, s, xp.zeros_like(c)])
        right = xp.stack([s, -c, xp.zeros_like(c)])  # fwd x up
        mats.append(xp.stack([right, up, -fwd], axis=-1))
    c, s = xp.cos(yaw), xp.sin(yaw)
    heading = xp.stack([c, s, xp.zeros_like(c)])
    mats.append(xp.stack([xp.stack([s, -c, xp.zeros_like(c)]), heading, up], axis=-1))  # down view
    return xp.broadcast_to(pos, (5, 3)), xp.stack(mats)


def camera_intrinsics(resolution: int, fovy_deg: float = 90.0) -> np.ndarray:
    """(3, 3) pinhole matrix in pixels (u right, v down, pixel centres at integer + 0.5)."""
    f = 0.5 * resolution / math.tan(math.radians(fovy_deg) / 2)
    return np.array([[f, 0, resolution / 2], [0, f, resolution / 2], [0, 0, 1.0]])


def pixel_directions(resolution: int, fovy_deg: float = 90.0) -> np.ndarray:
    """(H, W, 3) unit ray directions in the camera frame; pixel (i, j): row i from the top, column j."""
    t = math.tan(math.radians(fovy_deg) / 2)
    c = (np.arange(resolution) + 0.5) / resolution * 2 - 1  # pixel centres in [-1, 1]
    x = np.broadcast_to(c[None, :] * t, (resolution, resolution))
    y = np.broadcast_to(-c[:, None] * t, (resolution, resolution))
    d = np.stack([x, y, -np.ones_like(x)], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def world_rays(pos, yaw, resolution: int, fovy_deg: float = 90.0, xp=jnp):
    """(5, H*W, 3) world unit directions of every pixel of the five views."""
    _, mat = camera_frames(pos, yaw, xp)
    d = xp.asarray(pixel_directions(resolution, fovy_deg).reshape(-1, 3), dtype=mat.dtype)
    return xp.einsum("vij,nj->vni", mat, d)


# ---------------------------------------------------------------- JAX ray caster

def _slab(o, d, h):
    inv = 1.0 / d
    t1, t2 = (-h - o) * inv, (h - o) * inv
    return jnp.minimum(t1, t2), jnp.maximum(t1, t2)


def _quadric(ox, oy, oz, dx, dy, dz, wz, r):
    """Interval of a ray inside the sphere (wz = 1) or the infinite z-cylinder (wz = 0) of radius r about
    the origin; numerically stable form (closest approach first, no difference of large squares)."""
    a = dx * dx + dy * dy + wz * dz * dz
    ok_a = a > 1e-12
    a_s = jnp.where(ok_a, a, 1.0)
    tc = -(ox * dx + oy * dy + wz * oz * dz) / a_s
    qx, qy, qz = ox + tc * dx, oy + tc * dy, oz + tc * dz
    disc = r * r - (qx * qx + qy * qy + wz * qz * qz)
    half = jnp.sqrt(jnp.maximum(disc, 0.0) / a_s)
    inside_axis = ox * ox + oy * oy <= r * r  # ray parallel to the cylinder axis
    hit = jnp.where(ok_a, disc >= 0, inside_axis)
    near = jnp.where(ok_a, tc - half, -jnp.inf)
    far = jnp.where(ok_a, tc + half, jnp.inf)
    return near, far, hit


def ray_distance(typ, size, o, d):
    """First surface crossing t >= 0 of rays (o + t d, local frame, (..., 3)) with primitives; inf if none."""
    ox, oy, oz = o[..., 0], o[..., 1], o[..., 2]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    s0, s1, s2 = size[..., 0], size[..., 1], size[..., 2]
    is_box, is_sph, is_cap = typ == BOX, typ == SPHERE, typ == CAPSULE
    # box: three slabs; cylinder and capsule: the z slab of half-height s1 and the infinite cylinder
    hz = jnp.where(is_box, s2, s1)
    nz, fz = _slab(oz, dz, hz)
    nx, fx = _slab(ox, dx, s0)
    ny, fy = _slab(oy, dy, s1)
    qn, qf, qhit = _quadric(ox, oy, oz, dx, dy, dz, jnp.where(is_sph, 1.0, 0.0), s0)
    near = jnp.where(is_box, jnp.maximum(jnp.maximum(nx, ny), nz), jnp.where(is_sph, qn, jnp.maximum(qn, nz)))
    far = jnp.where(is_box, jnp.minimum(jnp.minimum(fx, fy), fz), jnp.where(is_sph, qf, jnp.minimum(qf, fz)))
    hit = (near <= far) & (is_box | qhit)
    near = jnp.where(hit, near, jnp.inf)
    far = jnp.where(hit, far, -jnp.inf)
    # capsule: union with the two end spheres (the capsule is convex, so the union is one interval)
    for sgn in (1.0, -1.0):
        cn, cf, chit = _quadric(ox, oy, oz - sgn * s1, dx, dy, dz, 1.0, s0)
        use = is_cap & chit
        near = jnp.where(use, jnp.minimum(near, cn), near)
        far = jnp.where(use, jnp.maximum(far, cf), far)
    return jnp.where(near >= 0, near, jnp.where(far >= 0, far, jnp.inf))


def _to_local(mat, v):
    """World vectors v (..., 3) -> local frame via mat (..., 3, 3): written as products so XLA fuses it."""
    return jnp.stack([v[..., 0] * mat[..., 0, i] + v[..., 1] * mat[..., 1, i] + v[..., 2] * mat[..., 2, i]
                      for i in range(3)], -1)


def _chunk_depth(geoms: DeviceGeoms, idx, origin, rays):
    """Nearest hit (V, N) of rays (V, N, 3) from origin (3,) against geoms idx (V, K)."""
    sub = jax.tree.map(lambda a: a[idx], geoms)  # (V, K, ...)
    o = _to_local(sub.mat, origin - sub.pos)  # (V, K, 3)
    d = _to_local(sub.mat[:, :, None], rays[:, None])  # (V, K, N, 3)
    t = ray_distance(sub.type[..., None], sub.size[:, :, None], o[:, :, None], d)
    t = jnp.where(sub.valid[..., None], t, jnp.inf)
    return jnp.min(t, axis=1)


def _ground(origin, rays):
    t = -origin[2] / rays[..., 2]
    return jnp.where(t >= 0, t, jnp.inf)


def _tiling(resolution: int, tiles: int) -> int:
    """Tiles per image side: the largest of `tiles`, ..., 1 that divides the resolution."""
    return next(t for t in range(min(tiles, resolution), 0, -1) if resolution % t == 0)


def _tile_edges(resolution: int, tiles: int, tan: float):
    """(T*T, 4) tile bounds (u0, u1, w0, w1) in tangent space (u right, w up), tiles in row-major order."""
    e = np.linspace(-tan, tan, tiles + 1)
    rows = []
    for ti in range(tiles):
        for tj in range(tiles):
            rows.append((e[tj], e[tj + 1], -e[ti + 1], -e[ti]))
    return np.asarray(rows, np.float32)


def _tile_pass(geoms: DeviceGeoms, idx, keep, origin, rays_tiled, cam, edges, slots: int):
    """Nearest hit (V, T2, S2) of each tile's rays against the candidates whose bounding sphere meets the
    tile's frustum.

    idx (V, M) candidate geoms per view, keep (V, M) their view-level relevance; rays_tiled (V, T2, S2, 3);
    cam (V, 3, 3) camera-to-world; edges (T2, 4). Each tile's candidates are packed into `slots` dense slots
    per pass, and passes repeat until every tile's candidates are done (exact for any number)."""
    c = geoms.pos[idx] - origin  # (V, M, 3)
    rad = geoms.radius[idx]
    x = jnp.einsum("vmi,vi->vm", c, cam[:, :, 0])[:, None]
    y = jnp.einsum("vmi,vi->vm", c, cam[:, :, 1])[:, None]
    f = -jnp.einsum("vmi,vi->vm", c, cam[:, :, 2])[:, None]
    u0, u1, w0, w1 = (jnp.asarray(edges[:, i])[None, :, None] for i in range(4))
    tol = (rad + 1e-3 * (1 + jnp.linalg.norm(c, axis=-1)))[:, None]  # float32 rounding margin
    hit = ((x - u0 * f) >= -tol * jnp.sqrt(1 + u0 * u0)) & ((u1 * f - x) >= -tol * jnp.sqrt(1 + u1 * u1))
    hit &= ((y - w0 * f) >= -tol * jnp.sqrt(1 + w0 * w0)) & ((w1 * f - y) >= -tol * jnp.sqrt(1 + w1 * w1))
    mask = hit & keep[:, None]  # (V, T2, M)
    rank = jnp.cumsum(mask, axis=-1) - 1
    count = jnp.sum(mask, axis=-1)
    lanes = jnp.arange(slots)

    def cond(carry):
        p, _ = carry
        return p * slots < jnp.max(count)

    def body(carry):
        p, depth = carry
        pick = mask[..., None] & ((rank - p * slots)[..., None] == lanes)  # (V, T2, M, slots)
        geom = jnp.sum(jnp.where(pick, idx[:, None, :, None], 0), axis=2)  # (V, T2, slots)
        used = jnp.any(pick, axis=2)
        sub = jax.tree.map(lambda a: a[geom], geoms)
        o = _to_local(sub.mat, origin - sub.pos)  # (V, T2, slots, 3)
        d = _to_local(sub.mat[..., None, :, :], rays_tiled[:, :, None])  # (V, T2, slots, S2, 3)
        t = ray_distance(sub.type[..., None], sub.size[..., None, :], o[..., None, :], d)
        t = jnp.where((used & sub.valid)[..., None], t, jnp.inf)
        return p + 1, jnp.minimum(depth, jnp.min(t, axis=2))

    depth = jnp.full(rays_tiled.shape[:3], jnp.inf, jnp.float32)
    _, depth = jax.lax.while_loop(cond, body, (jnp.int32(0), depth))
    return depth


def cast_depth(geoms: DeviceGeoms, pos, yaw, resolution: int = 32, max_depth: float = 100.0,
               fovy_deg: float = 90.0, chunk: int = 64, cull: bool = True, tiles: int | None = None,
               slots: int = 4):
    """(5, H, W) depth (metres) of one episode; see the module docstring for the exact culling.

    Static config: `chunk` candidates per view per pass (M), `tiles` per image side, `slots` geoms per tile
    per inner pass. None of them changes a result, only the work."""
    pos = jnp.asarray(pos, jnp.float32)
    _, mat = camera_frames(pos, jnp.asarray(yaw, jnp.float32))
    rays = world_rays(pos, yaw, resolution, fovy_deg).astype(jnp.float32)  # (5, N, 3)
    if tiles is None:  # tiles of at least 8 x 8 pixels, at most 4 per side (measured best at 16^2 and 32^2)
        tiles = max(1, min(4, resolution // 8))
    tiles = _tiling(resolution, tiles) if cull else 1
    side = resolution // tiles
    # pixels grouped by tile: (5, T, S, T, S, 3) -> (5, T*T, S*S, 3)
    rays = rays.reshape(5, tiles, side, tiles, side, 3).transpose(0, 1, 3, 2, 4, 5)
    rays = rays.reshape(5, tiles * tiles, side * side, 3)
    depth0 = jnp.minimum(_ground(pos, rays), max_depth)
    g = geoms.count
    if g == 0:
        return depth0.reshape(5, resolution, resolution)
    k = min(chunk, g)
    n_chunks = -(-g // k)
    v = geoms.pos - pos  # (G, 3)
    dist = jnp.linalg.norm(v, axis=-1)
    lower = dist - geoms.radius
    tan = math.tan(math.radians(fovy_deg) / 2)
    if cull:
        fwd, right, up = -mat[:, :, 2], mat[:, :, 0], mat[:, :, 1]  # (5, 3)
        vf, vr, vu = v @ fwd.T, v @ right.T, v @ up.T  # (G, 5)
        # sphere vs the four side planes through the apex; the margin covers float32 rounding
        tol = geoms.radius[:, None] * math.sqrt(1 + tan * tan) + 1e-3 * (1 + dist[:, None])
        inside = (vf * tan - jnp.abs(vr) >= -tol) & (vf * tan - jnp.abs(vu) >= -tol)
        keep = inside & (lower < max_depth)[:, None] & geoms.valid[:, None]
        # Per view: its kept geoms by lower bound, then the rest. One sort for all views (sorting is the
        # costly part on CPU at low resolution), then a stable kept-first partition per view.
        glob = jnp.argsort(jnp.where(geoms.valid, lower, jnp.inf)).astype(jnp.int32)  # (G,)
        kept_first = jax.vmap(lambda m: counting_order(jnp.where(m, 0, 1), 2))(keep[glob].T)  # (5, G)
        order = glob[kept_first]
        key = jnp.where(keep, lower[:, None], jnp.inf).T  # (5, G)
    else:
        key = jnp.broadcast_to(jnp.where(geoms.valid, -jnp.inf, jnp.inf), (5, g))
        order = jnp.argsort(key, axis=-1)
    pad = n_chunks * k - g
    if pad:
        order = jnp.concatenate([order, jnp.broadcast_to(order[:, -1:], (5, pad))], axis=-1)
    key_sorted = jnp.concatenate([jnp.take_along_axis(key, order[:, :g], axis=-1),
                                  jnp.full((5, pad + 1), jnp.inf)], axis=-1)
    edges = _tile_edges(resolution, tiles, tan)

    def cond(carry):
        c, depth = carry
        nxt = jax.lax.dynamic_index_in_dim(key_sorted, c * k, axis=1, keepdims=False)
        return (c < n_chunks) & jnp.any(nxt < jnp.max(depth, axis=(1, 2)))

    def body(carry):
        c, depth = carry
        idx = jax.lax.dynamic_slice_in_dim(order, c * k, k, axis=1)
        if cull and tiles > 1:
            keys = jax.lax.dynamic_slice_in_dim(key_sorted, c * k, k, axis=1)
            near = _tile_pass(geoms, idx, keys < jnp.inf, pos, rays, mat, edges, slots)
        else:
            near = _chunk_depth(geoms, idx, pos, rays.reshape(5, -1, 3)).reshape(depth.shape)
        return c + 1, jnp.minimum(depth, near)

    _, depth = jax.lax.while_loop(cond, body, (jnp.int32(0), depth0))
    depth = depth.reshape(5, tiles, tiles, side, side).transpose(0, 1, 3, 2, 4)
    return depth.reshape(5, resolution, resolution)


def map_episodes(depth_fn: Callable, batch_size: int = 1) -> Callable:
    """Batch a "jax" single-episode depth function over a leading episode axis with `lax.map`, `batch_size`
    episodes vmapped at a time: `(geoms (B, G, ...), pos (B, 3), yaw (B,)) -> (B, 5, H, W)`.

    Why not plain `vmap`: under vmap the culling loops run for the batch's largest trip count (the episode
    with the most nearby geoms), so most episodes idle through masked passes; under `lax.map` each episode
    runs its own count. Measured on 2 CPU cores: batch_size=1 about 2x faster than vmap over 256 episodes."""
    def batched(geoms, pos, yaw):
        return jax.lax.map(lambda x: depth_fn(*x), (geoms, pos, yaw), batch_size=batch_size)
    return batched


# ---------------------------------------------------------------- MuJoCo C host backend

def build_host_model(geoms: scene_lib.Geoms) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """MjModel + MjData (kinematics done) of the geoms on an infinite ground plane, for `mj_multiRay`."""
    m = mujoco.MjModel.from_xml_string(mujoco_xml(geoms))
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    return m, d


def render_depth_host(model: mujoco.MjModel, data, pos, yaw, resolution: int = 32, max_depth: float = 100.0,
                      fovy_deg: float = 90.0) -> np.ndarray:
    """(5, H, W) float32 depth of one episode with MuJoCo C `mj_multiRay`. `data` is an MjData with
    kinematics computed, or a `scene.Geoms` (a model is then built on the fly: slow, for one-off use)."""
    if isinstance(data, scene_lib.Geoms):
        model, data = build_host_model(data)
    pos = np.asarray(pos, np.float64).reshape(3)
    vec = world_rays(pos, float(yaw), resolution, fovy_deg, xp=np).reshape(-1, 3)
    n = vec.shape[0]
    geomid = np.zeros(n, np.int32)
    dist = np.zeros(n, np.float64)
    mujoco.mj_multiRay(model, data, pos, vec.reshape(-1), None, 1, -1, geomid, dist, None, n, max_depth)
    dist = np.where(dist < 0, max_depth, np.minimum(dist, max_depth))
    return dist.astype(np.float32).reshape(5, resolution, resolution)


class DepthHost:
    """Host-side table of per-episode MuJoCo models for the "mujoco" depth backend.

    `register(index, geoms)` builds (and caches, keyed by the geometry's bytes) the model of one episode's
    obstacles; `render(ids (B,), pos (B, 3), yaw (B,))` casts every episode's five views on a pool of
    `threads` threads and returns (B, 5, H, W) float32."""

    def __init__(self, resolution: int = 32, max_depth: float = 100.0, fovy_deg: float = 90.0,
                 threads: int = 2):
        self.resolution, self.max_depth, self.fovy_deg = resolution, max_depth, fovy_deg
        self.threads = threads
        self._models: dict[int, tuple[mujoco.MjModel, mujoco.MjData]] = {}
        self._cache: dict[bytes, mujoco.MjModel] = {}
        self._pool = concurrent.futures.ThreadPoolExecutor(threads) if threads > 1 else None

    def register(self, index: int, geoms: scene_lib.Geoms) -> None:
        fields = (geoms.type, geoms.pos, geoms.quat, geoms.size)
        key = b"".join(np.ascontiguousarray(a).tobytes() for a in fields)
        if key not in self._cache:
            self._cache[key] = build_host_model(geoms)[0]
        m = self._cache[key]
        d = mujoco.MjData(m)  # one MjData per episode: threads never share one
        mujoco.mj_kinematics(m, d)
        self._models[int(index)] = (m, d)

    def _render_range(self, ids, pos, yaw, out, lo, hi):
        for b in range(lo, hi):
            m, d = self._models[int(ids[b])]
            out[b] = render_depth_host(m, d, pos[b], yaw[b], self.resolution, self.max_depth, self.fovy_deg)

    def render(self, ids, pos, yaw) -> np.ndarray:
        ids, yaw = np.asarray(ids).reshape(-1), np.asarray(yaw).reshape(-1)
        pos = np.asarray(pos, np.float64).reshape(-1, 3)
        missing = set(int(i) for i in ids) - set(self._models)
        if missing:
            raise KeyError(f"DepthHost: geometry ids {sorted(missing)[:5]} were never registered")
        b = ids.shape[0]
        out = np.empty((b, 5, self.resolution, self.resolution), np.float32)
        if self._pool is None or b < 2:
            self._render_range(ids, pos, yaw, out, 0, b)
        else:
            edges = np.linspace(0, b, self.threads + 1).astype(int)
            futs = [self._pool.submit(self._render_range, ids, pos, yaw, out, lo, hi)
                    for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
            for f in futs:
                f.result()
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()


def make_depth_fn(backend: str = "jax", resolution: int = 32, max_depth: float = 100.0,
                  fovy_deg: float = 90.0, chunk: int = 64, cull: bool = True, tiles: int | None = None,
                  slots: int = 4, host: DepthHost | None = None) -> Callable:
    """A single-episode depth function `(geometry, pos (3,), yaw ()) -> (5, H, W)` float32 metres.

    backend "jax": geometry is a `DeviceGeoms`; `chunk` (candidates per view per pass), `tiles` (per image
    side; 1 = view-level culling only) and `slots` (geoms per tile per pass) are static and change only the
    work; `cull=False` intersects every geom with every ray (the reference for the culling test).
    backend "mujoco": geometry is an int32 id registered in `host` (a `DepthHost` of the same resolution);
    jit/vmap-able, a vmapped batch makes one host call."""
    if backend == "jax":
        def depth_fn(geoms, pos, yaw):
            return cast_depth(geoms, pos, yaw, resolution, max_depth, fovy_deg, chunk, cull, tiles, slots)
        return depth_fn
    if backend == "mujoco":
        if host is None:
            host = DepthHost(resolution, max_depth, fovy_deg)
        if (host.resolution, host.max_depth, host.fovy_deg) != (resolution, max_depth, fovy_deg):
            raise ValueError("make_depth_fn: the DepthHost's resolution/max_depth/fovy differ from the "
                             "request")

        def _host(ids, pos, yaw):
            lead = np.shape(ids)
            out = host.render(ids, pos, yaw)
            return out.reshape(lead + (5, resolution, resolution))

        def depth_fn(geom_id, pos, yaw):
            geom_id, yaw = jnp.asarray(geom_id, jnp.int32), jnp.asarray(yaw, jnp.float32)
            pos = jnp.asarray(pos, jnp.float32)
            shape = jax.ShapeDtypeStruct(geom_id.shape + (5, resolution, resolution), jnp.float32)
            return jax.pure_callback(_host, shape, geom_id, pos, yaw, vmap_method="broadcast_all")

        depth_fn.host = host
        return depth_fn
    raise ValueError(f"make_depth_fn: unknown backend {backend!r}; valid: {list(BACKENDS)}")
