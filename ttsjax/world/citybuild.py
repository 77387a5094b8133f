"""The pieces every procedural city style is built from (`ttsjax.world.citygen`): a geom collector with the
city's stock objects (buildings, trees, street lights, vehicles, benches, bins) and the street layout.

Sizes are MuJoCo's (`ttsjax.world.scene`): half extents and radii in metres; yaw in radians about +z.
Every random draw comes from the builder's own generator, in call order, so a style function is deterministic
from its seed (the committed maps regenerate byte-identically: `experiments/build_maps.py --check`).
"""

from __future__ import annotations

import math

import numpy as np

from ttsjax.world import scene as sc

# RGB palettes a builder draws from (facades are then scaled by U(0.9, 1.05) per building).
FACADES = np.array(
    [
        (0.62, 0.6, 0.57),
        (0.72, 0.68, 0.6),
        (0.55, 0.57, 0.6),
        (0.45, 0.47, 0.52),
        (0.66, 0.52, 0.42),
        (0.58, 0.42, 0.34),
        (0.8, 0.77, 0.7),
        (0.5, 0.52, 0.5),
    ]
)
VEHICLE_PAINT = np.array(
    [
        (0.2, 0.3, 0.6),
        (0.35, 0.35, 0.38),
        (0.75, 0.75, 0.75),
        (0.15, 0.15, 0.15),
        (0.45, 0.15, 0.15),
        (0.25, 0.4, 0.3),
    ]
)


class CityBuilder:
    """Collects primitive geoms; positions are world metres, yaw radians about +z."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.rows: list[tuple] = []

    def add(self, kind, pos, size, category, rgba=None, yaw=0.0):
        rgba = tuple(rgba) + (1.0,) * (4 - len(rgba)) if rgba is not None else sc.CATEGORY_RGBA[category]
        self.rows.append(
            (
                sc.GEOM_TYPES[kind],
                tuple(pos),
                tuple(size) + (0.0,) * (3 - len(size)),
                tuple(sc.yaw_quat(yaw)),
                rgba,
                sc.CATEGORIES.index(category),
            )
        )

    def box(self, x, y, hx, hy, hz, category="building", rgba=None, yaw=0.0, z0=0.0):
        self.add("box", (x, y, z0 + hz), (hx, hy, hz), category, rgba, yaw)

    def cylinder(self, x, y, r, hz, category, rgba=None, z0=0.0):
        self.add("cylinder", (x, y, z0 + hz), (r, hz), category, rgba)

    def facade(self):
        return FACADES[self.rng.integers(len(FACADES))] * self.rng.uniform(0.9, 1.05)

    def building(self, cx, cy, lx, ly, h, max_yaw=0.0, rgba=None):
        """A box building inside the lot of half-size (lx, ly) about (cx, cy), turned by up to max_yaw."""
        yaw = float(self.rng.uniform(-max_yaw, max_yaw)) if max_yaw > 0 else 0.0
        c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
        # Shrink so the turned footprint's bounding box stays inside the lot (streets stay clear).
        det = c * c - s * s
        hx, hy = lx, ly
        if det > 0.2:
            hx, hy = (c * lx - s * ly) / det, (c * ly - s * lx) / det
        if min(hx, hy) < 0.3 * min(lx, ly):
            yaw, hx, hy = 0.0, lx, ly
        self.box(cx, cy, hx, hy, h / 2, "building", self.facade() if rgba is None else rgba, yaw)

    def tree(self, x, y, height=None):
        h = height or float(self.rng.uniform(5.0, 11.0))
        r = float(self.rng.uniform(0.22, 0.35) * h / 4)
        crown = float(self.rng.uniform(0.25, 0.33) * h)
        trunk = h - 1.4 * crown
        self.cylinder(x, y, min(r, 0.5), trunk / 2, "tree", (0.35, 0.24, 0.14))
        green = np.array((0.18, 0.45, 0.15)) * self.rng.uniform(0.8, 1.2)
        self.add("sphere", (x, y, trunk + crown * 0.8), (crown,), "tree", green)

    def light(self, x, y, h=8.0):
        self.cylinder(x, y, 0.12, h / 2, "pole")

    def vehicle(self, x, y, yaw, large=False):
        hx, hy, hz = (5.0, 1.25, 1.6) if large else (2.2, 0.9, 0.75)
        paint = VEHICLE_PAINT[self.rng.integers(len(VEHICLE_PAINT))]
        self.box(x, y, hx, hy, hz, "vehicle", paint, yaw)

    def bench(self, x, y, yaw):
        self.box(x, y, 0.9, 0.3, 0.25, "furniture", (0.4, 0.3, 0.22), yaw)

    def bin(self, x, y):
        self.cylinder(x, y, 0.3, 0.5, "furniture", (0.3, 0.3, 0.3))

    def geoms(self) -> sc.Geoms:
        if not self.rows:
            return sc.Geoms.empty()
        t, p, s, q, c, k = zip(*self.rows, strict=True)
        return sc.Geoms.from_rows(type=t, pos=p, quat=q, size=s, rgba=c, category=k)


def street_lines(
    size: float, block: float, width: float, jitter: float, rng: np.random.Generator
) -> np.ndarray:
    """Street centre coordinates along one axis: the two border streets and jittered interior ones."""
    lo, hi = -size / 2 + width / 2, size / 2 - width / 2
    n = max(1, int(round((hi - lo) / (block + width))))
    lines = np.linspace(lo, hi, n + 1)
    step = (hi - lo) / n
    lines[1:-1] += rng.uniform(-jitter, jitter, n - 1) * step
    return lines
