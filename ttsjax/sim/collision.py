"""Obstacles on the device and sphere-vs-primitive signed distances: the UAV's collision check.

The UAV is a sphere of `radius` metres. Its signed distance to a primitive is the exact Euclidean signed
distance of its centre to the primitive's surface minus `radius` (negative: penetration depth, as
`mujoco.mj_geomDistance` reports it for a sphere geom). The ground plane z = 0 is always present.

Culling in `first_collision` is exact: a geom is skipped only when a lower bound on its distance over every
position of the decision proves it cannot collide (see `first_collision`). Culling changes work, never
results.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from ttsjax.world import scene as scene_lib
from ttsjax.world.scene import BOX, CAPSULE, CYLINDER, SPHERE  # noqa: F401  (re-exported for sim.depth)

FAR = 1.0e6  # where padding geoms sit (metres); they are also masked by `valid`
BIG = 1.0e9  # distance reported for padding geoms


@flax.struct.dataclass
class DeviceGeoms:
    """One episode's obstacles padded to a static count G (a batch stacks a leading axis B).

    Attributes:
      type: (..., G) int32 MuJoCo geom type (2 sphere, 3 capsule, 5 cylinder, 6 box).
      pos: (..., G, 3) centre, metres.
      mat: (..., G, 3, 3) local-to-world rotation.
      size: (..., G, 3) MuJoCo size parameters, metres.
      radius: (..., G) bounding-sphere radius about `pos`, metres.
      valid: (..., G) bool, False for padding rows.
    """

    type: jax.Array
    pos: jax.Array
    mat: jax.Array
    size: jax.Array
    radius: jax.Array
    valid: jax.Array

    @property
    def count(self) -> int:
        return int(self.type.shape[-1])

    def validate(self) -> None:
        g = self.count
        lead = self.type.shape[:-1]
        for name, shape in (("pos", (g, 3)), ("mat", (g, 3, 3)), ("size", (g, 3)), ("radius", (g,)),
                            ("valid", (g,))):
            got = getattr(self, name).shape
            if got != lead + shape:
                raise ValueError(f"DeviceGeoms.{name} has shape {got}, expected {lead + shape}")


def _to_numpy_rows(geoms: scene_lib.Geoms, pad_to: int | None) -> dict:
    g = len(geoms)
    n = g if pad_to is None else int(pad_to)
    if g > n:
        raise ValueError(f"to_device_geoms: the scene has {g} geoms, more than pad_to={n}; raise pad_to")
    pad = n - g
    typ = np.concatenate([np.asarray(geoms.type, np.int32), np.full(pad, SPHERE, np.int32)])
    pos = np.concatenate([np.asarray(geoms.pos, np.float32).reshape(g, 3),
                          np.tile(np.array([FAR, FAR, FAR], np.float32), (pad, 1))])
    mat = np.concatenate([geoms.rotation_matrices().astype(np.float32).reshape(g, 3, 3),
                          np.tile(np.eye(3, dtype=np.float32), (pad, 1, 1))])
    size = np.concatenate([np.asarray(geoms.size, np.float32).reshape(g, 3), np.zeros((pad, 3), np.float32)])
    radius = np.concatenate([geoms.bounding_radius().astype(np.float32).reshape(g),
                             np.zeros(pad, np.float32)])
    valid = np.concatenate([np.ones(g, bool), np.zeros(pad, bool)])
    return dict(type=typ, pos=pos, mat=mat, size=size, radius=radius, valid=valid)


def to_device_geoms(geoms: scene_lib.Geoms, pad_to: int | None = None) -> DeviceGeoms:
    """Host `scene.Geoms` -> `DeviceGeoms` padded to `pad_to` rows (default: no padding).

    Padding rows are invalid spheres of radius 0 placed 1e6 m away. Raises ValueError if the scene has more
    geoms than `pad_to`."""
    return jax.tree.map(jnp.asarray, host_geoms(geoms, pad_to))


def host_geoms(geoms: scene_lib.Geoms, pad_to: int | None = None) -> DeviceGeoms:
    """`to_device_geoms` with NumPy leaves (the same values and dtypes, still on the host)."""
    return DeviceGeoms(**_to_numpy_rows(geoms, pad_to))


def stack_device_geoms(geoms_list, pad_to: int | None = None) -> DeviceGeoms:
    """A batch of episodes' geoms -> `DeviceGeoms` with leading axis B, all padded to `pad_to`
    (default: the largest scene)."""
    geoms_list = list(geoms_list)
    n = max(len(g) for g in geoms_list) if pad_to is None else int(pad_to)
    rows = [_to_numpy_rows(g, n) for g in geoms_list]
    return DeviceGeoms(**{k: jnp.asarray(np.stack([r[k] for r in rows])) for k in rows[0]})


def _surface_distance(typ, size, local):
    """Exact signed distance of local points (..., 3) to each primitive's surface, metres."""
    x, y, z = local[..., 0], local[..., 1], local[..., 2]
    s0, s1, s2 = size[..., 0], size[..., 1], size[..., 2]
    # box: outside part + inside part (largest negative face distance)
    qx, qy, qz = jnp.abs(x) - s0, jnp.abs(y) - s1, jnp.abs(z) - s2
    out = jnp.sqrt(jnp.maximum(qx, 0) ** 2 + jnp.maximum(qy, 0) ** 2 + jnp.maximum(qz, 0) ** 2)
    d_box = out + jnp.minimum(jnp.maximum(qx, jnp.maximum(qy, qz)), 0)
    # cylinder: the same in (radial, axial) coordinates
    rho = jnp.sqrt(x * x + y * y)
    qr, qa = rho - s0, jnp.abs(z) - s1
    d_cyl = jnp.sqrt(jnp.maximum(qr, 0) ** 2 + jnp.maximum(qa, 0) ** 2) + jnp.minimum(jnp.maximum(qr, qa), 0)
    # capsule: distance to the axis segment minus the radius
    zc = jnp.clip(z, -s1, s1)
    d_cap = jnp.sqrt(x * x + y * y + (z - zc) ** 2) - s0
    d_sph = jnp.sqrt(x * x + y * y + z * z) - s0
    d_round = jnp.where(typ == CAPSULE, d_cap, d_sph)
    return jnp.where(typ == BOX, d_box, jnp.where(typ == CYLINDER, d_cyl, d_round))


def _local(geoms: DeviceGeoms, point):
    """point (..., 3) against all geoms -> local coordinates (..., G, 3) (explicit products fuse on CPU)."""
    v = point[..., None, :] - geoms.pos
    m = geoms.mat
    return jnp.stack([v[..., 0] * m[..., 0, i] + v[..., 1] * m[..., 1, i] + v[..., 2] * m[..., 2, i]
                      for i in range(3)], -1)


def signed_distance(geoms: DeviceGeoms, point, radius) -> jax.Array:
    """(G,) signed distance (metres) from a sphere of `radius` at `point` (3,) to each geom; padding: 1e9."""
    d = _surface_distance(geoms.type, geoms.size, _local(geoms, point)) - radius
    return jnp.where(geoms.valid, d, BIG)


def ground_distance(point, radius) -> jax.Array:
    """Signed distance of the UAV sphere to the ground plane z = 0."""
    return point[..., 2] - radius


def min_clearance(geoms: DeviceGeoms, point, radius) -> jax.Array:
    """Smallest signed distance (metres) from the UAV sphere to any geom or the ground."""
    nearest = jnp.min(signed_distance(geoms, point, radius), initial=BIG)
    return jnp.minimum(nearest, ground_distance(point, radius))


def _steps_clearance(geoms: DeviceGeoms, idx, positions, radius, used=True):
    """Clearance (T,) of each position against the geoms `idx` (K,) (those with `used` (K,))."""
    sub = jax.tree.map(lambda a: a[idx], geoms)
    d = _surface_distance(sub.type, sub.size, _local(sub, positions)) - radius  # (T, K)
    return jnp.min(jnp.where(sub.valid & used, d, BIG), axis=-1)


def counting_order(bins, n_bins: int):
    """A stable permutation (N,) int32 that orders `bins` (N,) int (values 0..n_bins-1) ascending: a counting
    sort (cumulative sums and one scatter), much cheaper on XLA:CPU than `argsort` when n_bins is small."""
    n = bins.shape[0]
    onehot = bins[:, None] == jnp.arange(n_bins)
    within = jnp.cumsum(onehot, axis=0, dtype=jnp.int32) - 1                        # rank inside its bin
    counts = jnp.sum(onehot, axis=0, dtype=jnp.int32)
    start = jnp.cumsum(counts) - counts
    slot = start[bins] + jnp.take_along_axis(within, bins[:, None], axis=1)[:, 0]
    return jnp.zeros(n, jnp.int32).at[slot].set(jnp.arange(n, dtype=jnp.int32), unique_indices=True)


def first_collision(geoms: DeviceGeoms, positions, radius, chunk: int = 32):
    """Index (int32) of the first of `positions` (T, 3) where the UAV sphere touches or penetrates a geom or
    the ground (signed distance < 0), or -1 if none.

    Exact culling: with travel = max_t |p_t - p_0|, a geom at distance D from p_0 with bounding radius r
    satisfies sd >= D - r - travel - radius at every step. Only geoms whose bound is < 0 can collide; they are
    checked in chunks of `chunk` (a static K) until all are done, however many there are (more than K only
    costs iterations)."""
    positions = jnp.asarray(positions)
    p0 = positions[0]
    travel = jnp.max(jnp.linalg.norm(positions - p0, axis=-1))
    lower = jnp.linalg.norm(geoms.pos - p0, axis=-1) - geoms.radius - travel - radius
    lower = jnp.where(geoms.valid, lower, jnp.inf)
    g = geoms.count
    if g == 0:
        hit = ground_distance(positions, radius) < 0
        return jnp.where(hit.any(), jnp.argmax(hit), -1).astype(jnp.int32)
    k = min(chunk, g)
    n_chunks = -(-g // k)
    # The geoms that can collide (lower < 0) first, in index order; the loop runs until all are checked.
    close = lower < 0
    count = jnp.sum(close)
    order = counting_order(jnp.where(close, 0, 1), 2)
    order = jnp.concatenate([order, jnp.zeros(n_chunks * k - g, jnp.int32)])
    clear0 = ground_distance(positions, radius)

    def cond(carry):
        c, _ = carry
        return (c < n_chunks) & (c * k < count)

    def body(carry):
        c, clear = carry
        idx = jax.lax.dynamic_slice(order, (c * k,), (k,))
        used = c * k + jnp.arange(k) < count
        d = _steps_clearance(geoms, idx, positions, radius, used)
        return c + 1, jnp.minimum(clear, d)

    _, clear = jax.lax.while_loop(cond, body, (jnp.int32(0), clear0))
    hit = clear < 0
    return jnp.where(hit.any(), jnp.argmax(hit), -1).astype(jnp.int32)


def first_collision_unculled(geoms: DeviceGeoms, positions, radius):
    """Reference for tests: `first_collision` without culling."""
    clear = jnp.minimum(jnp.min(signed_distance_many(geoms, positions, radius), axis=-1, initial=BIG),
                        ground_distance(positions, radius))
    hit = clear < 0
    return jnp.where(hit.any(), jnp.argmax(hit), -1).astype(jnp.int32)


def signed_distance_many(geoms: DeviceGeoms, points, radius):
    """(T, G) signed distances of the UAV sphere at each of `points` (T, 3)."""
    d = _surface_distance(geoms.type, geoms.size, _local(geoms, points)) - radius
    return jnp.where(geoms.valid, d, BIG)


def random_geoms(seed: int, n: int, extent: float = 200.0, max_size: float = 12.0) -> scene_lib.Geoms:
    """Random test scene (for tests and benchmarks): `n` boxes, spheres, cylinders and capsules with random
    rotations (rotated boxes, tilted cylinders and capsules) in a square of side `extent` metres."""
    rng = np.random.default_rng(seed)
    typ = rng.choice(np.array([BOX, SPHERE, CYLINDER, CAPSULE], np.int32), size=n, p=[0.5, 0.15, 0.2, 0.15])
    size = rng.uniform(0.3, 1.0, (n, 3)) * max_size * rng.uniform(0.1, 1.0, (n, 1))
    size[typ == SPHERE, 1:] = 0
    size[(typ == CYLINDER) | (typ == CAPSULE), 2] = 0
    pos = np.column_stack([rng.uniform(-extent / 2, extent / 2, (n, 2)), rng.uniform(0, max_size * 1.5, n)])
    quat = rng.normal(size=(n, 4))
    upright = rng.uniform(size=n) < 0.4  # some axis-aligned/yaw-only geoms, like a city's
    quat[upright, 1:3] = 0
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    cat = np.zeros(n, np.int32)
    return scene_lib.Geoms(type=typ, pos=pos, quat=quat, size=size,
                           rgba=np.tile([0.5, 0.5, 0.5, 1.0], (n, 1)), category=cat)


def _full_precision(values) -> str:
    return " ".join(repr(float(v)) for v in values)  # scene.py writes 6 digits; tests compare to 1e-4 m


def mujoco_xml(geoms: scene_lib.Geoms, uav_radius: float | None = None) -> str:
    """Minimal MJCF of the geoms on an infinite ground plane (MuJoCo C reference and host depth backend).
    With `uav_radius`, adds a free body 'uav' (position = qpos[:3]) holding a sphere geom 'uav' of that radius
    (a free body, not a mocap one: MuJoCo makes no contacts between two bodies without degrees of freedom)."""
    lines = []
    for i in range(len(geoms)):
        t = scene_lib.GEOM_NAMES[int(geoms.type[i])]
        n = {"sphere": 1, "capsule": 2, "cylinder": 2, "box": 3}[t]
        size, pos = _full_precision(geoms.size[i][:n]), _full_precision(geoms.pos[i])
        lines.append(f'    <geom name="g{i}" type="{t}" size="{size}" pos="{pos}" '
                     f'quat="{_full_precision(geoms.quat[i])}" contype="1" conaffinity="2"/>')
    body = "\n".join(lines)
    uav = ""
    if uav_radius is not None:
        uav = (f'<body name="uav" pos="0 0 10"><freejoint/><geom name="uav" type="sphere" '
               f'size="{uav_radius:.9g}" contype="2" conaffinity="1"/></body>')
    return f"""<mujoco model="ttsjax_geoms">
  <option><flag gravity="disable" filterparent="disable"/></option>
  <worldbody>
    <geom name="ground" type="plane" size="0 0 1" rgba="0.3 0.3 0.3 1"/>
{body}
    {uav}
  </worldbody>
</mujoco>
"""
