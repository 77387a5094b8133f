"""Procedural city maps by style, deterministic from a seed.

Every style lays a street grid over a square map centred on the origin: a border street runs round the edge
and interior streets split the map into blocks. Streets are kept clear except for street lights and parked
vehicles at the kerbs, so a flyer at 5-30 m altitude can reach most points along them. Blocks are filled per
style. Geom counts stay at roughly 300-1500 per map because depth casting and collision cost scale with them.

Styles (see docs/formats.md, "How each style is built"):
  downtown   dense blocks of towers, 20-100 m, a few plazas           (seen)
  suburb     houses with roofs along the streets, many trees          (seen)
  industrial big low halls, tanks, container rows, chimneys           (seen)
  park       open lawns with tree clusters and paths, buildings at the edges (seen)
  harbour    container yard, warehouses, cranes on a quay, moored ships (unseen maps only)
  old_town   irregular narrow streets, perimeter blocks, a church tower (unseen maps only)
"""

from __future__ import annotations

import math

import numpy as np

from ttsjax.world import scene as sc
from ttsjax.world.citybuild import VEHICLE_PAINT, CityBuilder, street_lines

SEEN_STYLES = ("downtown", "suburb", "industrial", "park")
UNSEEN_STYLES = ("harbour", "old_town")
STYLES = SEEN_STYLES + UNSEEN_STYLES

# Default map side (metres) and the geom categories each style promises (tests check them).
STYLE_SIZE = {
    "downtown": 480.0,
    "suburb": 440.0,
    "industrial": 540.0,
    "park": 420.0,
    "harbour": 520.0,
    "old_town": 400.0,
}
STYLE_CATEGORIES = {
    "downtown": ("building", "tree", "pole", "furniture", "vehicle"),
    "suburb": ("building", "tree", "pole", "vehicle"),
    "industrial": ("building", "pole", "vehicle", "misc"),
    "park": ("building", "tree", "pole", "furniture", "wall", "misc"),
    "harbour": ("building", "pole", "vehicle", "misc"),
    "old_town": ("building", "tree", "pole", "furniture", "misc"),
}

def _blocks(xs, ys, width):
    """(x0, y0, x1, y1) of each block between the streets."""
    return [
        (xs[i] + width / 2, ys[j] + width / 2, xs[i + 1] - width / 2, ys[j + 1] - width / 2)
        for i in range(len(xs) - 1)
        for j in range(len(ys) - 1)
    ]


def _street_furniture(b: CityBuilder, xs, ys, width, size, light_every, car_prob, furniture_prob):
    """Lights along both kerbs of every street, parked cars at the kerbs, benches and bins by the kerb."""
    rng = b.rng
    for axis, lines in ((0, xs), (1, ys)):
        cross = ys if axis == 0 else xs  # a street runs between the first and last crossing street
        for c in lines:
            for side in (-1, 1):
                kerb = c + side * (width / 2 - 0.8)
                park = c + side * (width / 2 - 2.2)
                for t in np.arange(cross[0] + light_every / 2, cross[-1], light_every):
                    # Skip crossings so intersections stay open.
                    if np.min(np.abs(cross - t)) < width:
                        continue
                    x, y = (kerb, t) if axis == 0 else (t, kerb)
                    b.light(x, y)
                    u = rng.uniform()
                    yaw = math.pi / 2 if axis == 0 else 0.0
                    off = light_every / 2
                    if u < car_prob:
                        px, py = (park, t + off) if axis == 0 else (t + off, park)
                        if np.min(np.abs(cross - (t + off))) > width and t + off < cross[-1]:
                            b.vehicle(px, py, yaw)
                    elif u < car_prob + furniture_prob:
                        px, py = (kerb, t + 3.0) if axis == 0 else (t + 3.0, kerb)
                        b.bench(px, py, yaw) if rng.uniform() < 0.5 else b.bin(px, py)


def _lots(x0, y0, x1, y1, nx, ny, gap):
    """Centres and half-sizes of an nx x ny grid of lots inside a block, `gap` metres apart."""
    wx, wy = (x1 - x0 - gap * (nx - 1)) / nx, (y1 - y0 - gap * (ny - 1)) / ny
    for i in range(nx):
        for j in range(ny):
            yield x0 + wx / 2 + i * (wx + gap), y0 + wy / 2 + j * (wy + gap), wx / 2, wy / 2


def _plaza(b: CityBuilder, x0, y0, x1, y1, n_trees):
    rng = b.rng
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    b.cylinder(cx, cy, 4.0, 0.6, "misc", (0.7, 0.7, 0.72))  # fountain basin
    b.cylinder(cx, cy, 0.8, 1.8, "misc", (0.7, 0.7, 0.72))
    for _ in range(n_trees):
        b.tree(rng.uniform(x0 + 3, x1 - 3), rng.uniform(y0 + 3, y1 - 3))
    for k in range(4):
        a = k * math.pi / 2
        b.bench(cx + 9 * math.cos(a), cy + 9 * math.sin(a), a + math.pi / 2)


def _downtown(b: CityBuilder, size):
    rng, w = b.rng, 20.0
    xs, ys = street_lines(size, 70, w, 0.15, rng), street_lines(size, 70, w, 0.15, rng)
    for x0, y0, x1, y1 in _blocks(xs, ys, w):
        if rng.uniform() < 0.12:
            _plaza(b, x0, y0, x1, y1, 6)
            continue
        nx, ny = rng.integers(1, 4), rng.integers(1, 4)
        dist = math.hypot((x0 + x1) / 2, (y0 + y1) / 2) / (size / 2)  # taller towards the centre
        for cx, cy, lx, ly in _lots(x0, y0, x1, y1, nx, ny, 6.0):
            h = float(np.clip(rng.lognormal(math.log(45 * (1.3 - 0.7 * dist)), 0.4), 15, 100))
            b.building(cx, cy, lx, ly, h, max_yaw=0.35 if rng.uniform() < 0.2 else 0.0)
            if 50 < h < 90 and rng.uniform() < 0.4:  # setback crown on tall towers, top <= 100 m
                crown = float(rng.uniform(3, min(8.0, (100 - h) / 2)))
                b.box(cx, cy, lx * 0.6, ly * 0.6, crown, "building", b.facade(), z0=h)
    _street_furniture(b, xs, ys, w, size, 30.0, 0.45, 0.3)


def _suburb(b: CityBuilder, size):
    rng, w = b.rng, 14.0
    xs, ys = street_lines(size, 90, w, 0.2, rng), street_lines(size, 70, w, 0.2, rng)
    for x0, y0, x1, y1 in _blocks(xs, ys, w):
        nx = max(2, int((x1 - x0) // 24))
        for cx, cy, lx, ly in _lots(x0, y0, x1, y1, nx, 2, 2.0):
            # A house in the street-facing half of each lot and a garden tree behind it.
            toward = 1.0 if cy > (y0 + y1) / 2 else -1.0
            hx, hy = min(lx - 2, rng.uniform(4, 7)), min(ly / 2 - 1, rng.uniform(4, 6))
            hy_c = cy + toward * (ly - hy - 3)
            h = float(rng.uniform(5, 9))
            colour = b.facade()
            b.box(cx, hy_c, hx, hy, h / 2, "building", colour)
            b.box(cx, hy_c, hx * 0.8, hy * 0.75, 1.2, "building", (0.45, 0.2, 0.15), z0=h)  # roof
            if rng.uniform() < 0.8:
                b.tree(cx + rng.uniform(-lx + 2, lx - 2), cy - toward * rng.uniform(ly * 0.3, ly - 2.5))
            if rng.uniform() < 0.3 and lx - hx > 2.5:  # a car in the driveway beside the house
                b.vehicle(cx + hx + 1.4, cy + toward * (ly - 2.5), math.pi / 2)
    # Street trees instead of most lights.
    for axis, lines in ((0, xs), (1, ys)):
        for c in lines:
            for t in np.arange(-size / 2 + 12, size / 2, 24.0):
                if np.min(np.abs((ys if axis == 0 else xs) - t)) < w:
                    continue
                side = 1 if rng.uniform() < 0.5 else -1
                x, y = (c + side * (w / 2 - 1), t) if axis == 0 else (t, c + side * (w / 2 - 1))
                b.tree(x, y) if rng.uniform() < 0.6 else b.light(x, y, 7.0)


def _industrial(b: CityBuilder, size):
    rng, w = b.rng, 24.0
    xs, ys = street_lines(size, 130, w, 0.15, rng), street_lines(size, 110, w, 0.15, rng)
    for x0, y0, x1, y1 in _blocks(xs, ys, w):
        kind = rng.choice(["hall", "hall", "tanks", "containers"])
        if kind == "hall":
            for cx, cy, lx, ly in _lots(x0, y0, x1, y1, int(rng.integers(1, 3)), 1, 10.0):
                h = float(rng.uniform(8, 18))
                b.box(cx, cy, lx - 4, ly - 6, h / 2, "building", b.facade())
                if rng.uniform() < 0.4:
                    b.cylinder(
                        cx + lx - 8,
                        cy + ly - 10,
                        1.5,
                        float(rng.uniform(20, 30)),
                        "building",
                        (0.45, 0.4, 0.38),
                    )  # chimney, 40-60 m
        elif kind == "tanks":
            r = float(rng.uniform(6, 10))
            for cx, cy, lx, ly in _lots(
                x0,
                y0,
                x1,
                y1,
                max(1, int((x1 - x0) // (2 * r + 8))),
                max(1, int((y1 - y0) // (2 * r + 8))),
                8.0,
            ):
                rr = min(r, lx - 1, ly - 1)
                b.cylinder(cx, cy, rr, float(rng.uniform(6, 14)), "misc", (0.78, 0.78, 0.76))
        else:
            rows = int((y1 - y0 - 10) // 8)
            for j in range(rows):
                y = y0 + 9 + j * 8
                for x in np.arange(x0 + 12, x1 - 10, 16.0):
                    stack = int(rng.integers(1, 5))
                    paint = VEHICLE_PAINT[rng.integers(len(VEHICLE_PAINT))] * 1.2
                    b.box(float(x), float(y), 6.1, 1.22, 1.3 * stack, "misc", np.clip(paint, 0, 1))
        for _ in range(int(rng.integers(0, 3))):  # lorries in the yards
            b.vehicle(rng.uniform(x0 + 8, x1 - 8), y0 + 3, 0.0, large=True)
    _street_furniture(b, xs, ys, w, size, 40.0, 0.3, 0.0)


def _park(b: CityBuilder, size):
    rng, w = b.rng, 16.0
    inner = size / 2 - 60.0  # the park is the square |x|, |y| < inner; buildings in the ring outside it
    xs = np.array([-size / 2 + w / 2, -inner - w / 2, inner + w / 2, size / 2 - w / 2])
    for x0, y0, x1, y1 in _blocks(xs, xs, w):
        if abs(x0 + x1) < 1 and abs(y0 + y1) < 1:  # the central block is the park itself
            continue
        long_x = (x1 - x0) > (y1 - y0)
        n = max(1, int(((x1 - x0) if long_x else (y1 - y0)) // 40))
        for cx, cy, lx, ly in _lots(x0, y0, x1, y1, n if long_x else 1, 1 if long_x else n, 8.0):
            b.building(cx, cy, lx, ly, float(rng.uniform(12, 40)), max_yaw=0.2)
    # A low hedge round the park with four gates.
    e = inner + 1.0
    for k, (x, y, hx, hy) in enumerate(
        (
            (0, e, inner / 2 - 6, 0.5),
            (0, -e, inner / 2 - 6, 0.5),
            (e, 0, 0.5, inner / 2 - 6),
            (-e, 0, 0.5, inner / 2 - 6),
        )
    ):
        for sgn in (-1, 1):
            ox, oy = (sgn * (inner / 2 + 6), 0) if k < 2 else (0, sgn * (inner / 2 + 6))
            b.box(x + ox, y + oy, hx, hy, 0.6, "wall", (0.15, 0.35, 0.12))
    # Tree clusters on the lawns, kept off two cross paths (|x| < 6 or |y| < 6) and a pond-like clearing.
    for _ in range(int(rng.integers(14, 19))):
        cx, cy = rng.uniform(-inner + 20, inner - 20, 2)
        for _ in range(int(rng.integers(6, 14))):
            x, y = cx + rng.normal(0, 10), cy + rng.normal(0, 10)
            if abs(x) < 6 or abs(y) < 6 or max(abs(x), abs(y)) > inner - 4 or math.hypot(x - 40, y + 40) < 30:
                continue
            b.tree(x, y, float(rng.uniform(6, 16)))
    for t in np.arange(-inner + 10, inner, 20.0):  # lamps and benches along the paths
        if abs(t) < 10:
            continue
        b.light(3.5, t, 5.0)
        b.light(t, 3.5, 5.0)
        if rng.uniform() < 0.5:
            b.bench(-3.8, t, math.pi / 2)
        if rng.uniform() < 0.3:
            b.bin(t, -3.8)
    b.box(0, 0, 1.2, 1.2, 1.0, "misc", (0.6, 0.6, 0.6))  # monument at the crossing
    b.cylinder(0, 0, 0.6, 2.0, "misc", (0.55, 0.45, 0.3), z0=2.0)
    b.box(25, 35, 6, 4, 2.5, "building", (0.6, 0.5, 0.35))  # kiosk and pavilion
    b.cylinder(-40, 30, 8.0, 2.5, "building", (0.85, 0.85, 0.8))
    _street_furniture(b, xs, xs, w, size, 30.0, 0.4, 0.2)


def _harbour(b: CityBuilder, size):
    rng, w = b.rng, 20.0
    quay = size / 2 - 150.0  # land for x < quay, water (open ground) beyond
    land = size - 150.0
    xs = street_lines(land, 90, w, 0.1, rng) - 75.0
    ys = street_lines(size, 90, w, 0.15, rng)
    for x0, y0, x1, y1 in _blocks(xs, ys, w):
        if x1 > quay - 60 or rng.uniform() < 0.35:  # warehouses on the quay side and elsewhere
            for cx, cy, lx, ly in _lots(x0, y0, x1, y1, 1, int(rng.integers(1, 3)), 10.0):
                b.box(cx, cy, lx - 3, ly - 3, float(rng.uniform(5, 9)), "building", b.facade())
        else:
            for j in range(int((y1 - y0 - 8) // 7)):
                for x in np.arange(x0 + 10, x1 - 8, 15.0):
                    stack = int(rng.integers(1, 5))
                    paint = np.clip(VEHICLE_PAINT[rng.integers(len(VEHICLE_PAINT))] * 1.3, 0, 1)
                    b.box(float(x), y0 + 6 + j * 7, 6.1, 1.22, 1.3 * stack, "misc", paint)
    # Gantry cranes on the quay: two legs, a beam at 40 m, a boom over the water.
    for y in np.arange(-size / 2 + 60, size / 2 - 40, float(rng.uniform(70, 90))):
        qx = quay + 8
        for dy in (-8, 8):
            b.box(qx - 10, y + dy, 1.0, 1.0, 20.0, "misc", (0.85, 0.45, 0.1))
            b.box(qx + 10, y + dy, 1.0, 1.0, 20.0, "misc", (0.85, 0.45, 0.1))
        b.box(qx + 15, y, 35.0, 9.0, 1.5, "misc", (0.85, 0.45, 0.1), z0=40.0)
    # Moored ships: a hull and a superstructure at the stern.
    for y in np.linspace(-size / 2 + 70, size / 2 - 70, 4):
        hl, hw = float(rng.uniform(35, 55)), float(rng.uniform(8, 12))
        sx = quay + 40 + hw
        hull = np.clip(VEHICLE_PAINT[rng.integers(len(VEHICLE_PAINT))], 0, 1)
        b.box(sx, y, hw, hl, 5.0, "misc", hull)
        b.box(sx, y - hl + 10, hw * 0.8, 7.0, 7.0, "misc", (0.9, 0.9, 0.9), z0=10.0)
    for y in np.arange(-size / 2 + 20, size / 2, 25.0):  # quay lights and bollards
        b.light(quay + 1, y, 10.0)
        b.cylinder(quay + 3, y + 12, 0.3, 0.4, "misc", (0.2, 0.2, 0.2))
    _street_furniture(b, xs[xs < quay - w], ys, w, size, 35.0, 0.4, 0.0)


def _old_town(b: CityBuilder, size):
    rng, w = b.rng, 12.0
    # Irregular streets: every band between two east-west streets has its own staggered north-south streets,
    # giving T-junctions and offset blocks instead of a grid.
    ys = street_lines(size, 55, w, 0.3, rng)
    bands = [
        (ys[j], ys[j + 1], street_lines(size, float(rng.uniform(45, 75)), w, 0.35, rng))
        for j in range(len(ys) - 1)
    ]
    blocks = [
        (xs[i] + w / 2, ya + w / 2, xs[i + 1] - w / 2, yb - w / 2)
        for ya, yb, xs in bands
        for i in range(len(xs) - 1)
    ]
    square = int(np.argmin([math.hypot((x0 + x1) / 2, (y0 + y1) / 2) for x0, y0, x1, y1 in blocks]))
    for k, (x0, y0, x1, y1) in enumerate(blocks):
        if k == square:
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            b.box(cx, y1 - 12, 10, 8, 9, "building", (0.75, 0.7, 0.6))  # church nave and tower
            b.box(cx + 6, y1 - 12, 3.5, 3.5, 24, "building", (0.7, 0.66, 0.58))
            b.cylinder(cx + 6, y1 - 12, 2.2, 4.0, "building", (0.3, 0.45, 0.4), z0=48.0)
            _plaza(b, x0, y0, x1, y1 - 24, 3)
            continue
        # A perimeter block: row houses along each side round a courtyard, each slightly turned.
        depth = min(float(rng.uniform(8, 12)), (y1 - y0) / 3, (x1 - x0) / 3)
        gate_side, gate = (
            int(rng.integers(4)),
            float(rng.uniform()),
        )  # one gap opens the courtyard to a street
        for side in range(4):
            horiz = side < 2
            a0, a1 = (x0, x1) if horiz else (y0 + depth, y1 - depth)
            n = max(1, int((a1 - a0) // float(rng.uniform(8, 14))))
            edge = (
                (y0 + depth / 2, y1 - depth / 2)[side % 2]
                if horiz
                else (x0 + depth / 2, x1 - depth / 2)[side % 2]
            )
            seg = (a1 - a0) / n
            for i in range(n):
                if side == gate_side and i == int(gate * n):
                    continue
                t = a0 + seg * (i + 0.5)
                cx, cy = (t, edge) if horiz else (edge, t)
                lx, ly = (seg / 2, depth / 2) if horiz else (depth / 2, seg / 2)
                b.building(cx, cy, lx, ly, float(rng.uniform(9, 22)), max_yaw=0.12)
        if rng.uniform() < 0.5:
            b.tree((x0 + x1) / 2, (y0 + y1) / 2, float(rng.uniform(6, 10)))
    # Lights (and now and then a bench or bin) along one kerb of every street segment, clear of junctions.
    xs_all = np.concatenate([xs for _, _, xs in bands])
    segments = [(1, y, -size / 2, size / 2, xs_all) for y in ys]
    segments += [(0, x, ya, yb, ys) for ya, yb, xs in bands for x in xs]
    for axis, c, t0, t1, cross in segments:
        side = 1 if rng.uniform() < 0.5 else -1
        for t in np.arange(t0 + 14, t1 - 8, 28.0):
            if np.min(np.abs(cross - t)) < w:
                continue
            p = c + side * (w / 2 - 0.8)
            x, y = (p, t) if axis == 0 else (t, p)
            b.light(x, y, 6.0)
            if rng.uniform() < 0.25:
                x, y = (p, t + 3) if axis == 0 else (t + 3, p)
                b.bench(x, y, math.pi / 2 if axis == 0 else 0.0) if rng.uniform() < 0.5 else b.bin(x, y)


_STYLE_FN = {
    "downtown": _downtown,
    "suburb": _suburb,
    "industrial": _industrial,
    "park": _park,
    "harbour": _harbour,
    "old_town": _old_town,
}


def generate_city(style: str, seed: int, size: float | None = None, name: str | None = None) -> sc.Scene:
    """A procedural map of `style`, side `size` metres (default per style), deterministic from `seed`."""
    if style not in _STYLE_FN:
        raise KeyError(f"unknown city style {style!r}; valid styles: {list(STYLES)}")
    size = float(size or STYLE_SIZE[style])
    b = CityBuilder(np.random.default_rng([seed, STYLES.index(style)]))
    _STYLE_FN[style](b, size)
    scene = sc.Scene(
        name=name or f"{style}_{seed}",
        style=style,
        extent=(-size / 2, -size / 2, size / 2, size / 2),
        geoms=b.geoms(),
        source=f"procedural (ttsjax.citygen, style={style}, seed={seed})",
    )
    scene.validate()
    return scene


def occupancy_slice(scene: sc.Scene, z: float, resolution: float = 2.0, clearance: float = 0.0) -> np.ndarray:
    """(nx, ny) bool: cells of the horizontal slice at altitude `z` whose centre lies within `clearance`
    metres of a geom. Cell (i, j) has centre (xmin + (i + 0.5) * resolution, ymin + (j + 0.5) * resolution).

    Assumes upright geoms (yaw-only rotation), as every map here has. A quick free-space summary for checking
    street corridors; the planner keeps its own 3-D occupancy grid."""
    x0, y0, x1, y1 = scene.extent
    nx, ny = int(math.ceil((x1 - x0) / resolution)), int(math.ceil((y1 - y0) / resolution))
    occ = np.zeros((nx, ny), bool)
    g = scene.geoms
    rot = g.rotation_matrices()
    for k in range(len(g)):
        t, (cx, cy, cz), s = int(g.type[k]), g.pos[k], g.size[k]
        dz = z - cz
        if t == sc.BOX:
            half_z, reach = s[2], float(np.hypot(s[0], s[1]))
        elif t == sc.SPHERE:
            half_z, reach = s[0], s[0]
        else:
            half_z, reach = s[1] + (s[0] if t == sc.CAPSULE else 0.0), s[0]
        if abs(dz) > half_z + clearance:
            continue
        reach += clearance
        i0, i1 = max(0, int((cx - reach - x0) / resolution)), min(nx, int((cx + reach - x0) / resolution) + 1)
        j0, j1 = max(0, int((cy - reach - y0) / resolution)), min(ny, int((cy + reach - y0) / resolution) + 1)
        if i0 >= i1 or j0 >= j1:
            continue
        px = x0 + (np.arange(i0, i1) + 0.5) * resolution - cx
        py = y0 + (np.arange(j0, j1) + 0.5) * resolution - cy
        dx, dy = np.meshgrid(px, py, indexing="ij")
        if t == sc.BOX:
            u = rot[k][:2, :2].T @ np.stack([dx.ravel(), dy.ravel()])  # world offsets -> box frame
            ex = np.maximum(np.abs(u[0]) - s[0], 0)
            ey = np.maximum(np.abs(u[1]) - s[1], 0)
            ez = max(abs(dz) - s[2], 0.0)
            inside = (ex**2 + ey**2 + ez**2 <= clearance**2).reshape(dx.shape)
        else:
            if t == sc.SPHERE:
                radius = math.sqrt(max(s[0] ** 2 - dz**2, 0.0)) if abs(dz) <= s[0] else 0.0
                ez = max(abs(dz) - s[0], 0.0)
            elif t == sc.CAPSULE:
                radius, ez = s[0], 0.0
                ez = max(abs(dz) - s[1], 0.0)
                radius = math.sqrt(max(s[0] ** 2 - ez**2, 0.0)) if ez <= s[0] else 0.0
                ez = max(ez - s[0], 0.0)
            else:
                radius, ez = s[0], max(abs(dz) - s[1], 0.0)
            er = np.maximum(np.hypot(dx, dy) - radius, 0)
            inside = er**2 + ez**2 <= clearance**2
        occ[i0:i1, j0:j1] |= inside
    return occ
