"""Reference paths: a height grid of a scene, shortest paths on it, smoothing, and a checked 3-D path.

The reference path of an episode is built in four steps:

1. `HeightGrid`: the scene is rasterised onto a 2-D grid of square cells (`cell` metres). Each cell holds
   the highest top (z, metres) of any geom whose footprint lies within `clearance` metres of the cell,
   so the grid is the obstacle map already inflated by the clearance. Footprints are exact for upright geoms
   (rotated rectangles, circles) and the xy bounding box for tilted ones; a geom blocks its whole column from
   the ground to its top (nothing is flown under).
2. At a cruise altitude `h` a cell is free when its top is below `h - vertical_margin`: lower obstacles are
   overflown, taller ones block. Shortest paths on the 8-connected free cells (no corner cutting) come from
   Dijkstra (`scipy.sparse.csgraph`, in C). One search from the goal gives the path length to every cell,
   which is also what episode generation needs to draw starts at a given path distance; A* would only speed
   up a single query, and a single query here takes tens of milliseconds.
3. The cell path is shortened by line-of-sight shortcuts on the same free grid.
4. The 3-D path is: start -> vertical climb (or descent) to `h` -> the horizontal path -> vertical descent
   to the end point. It is checked against the exact geoms (analytic distance, samples every `sample_step`
   metres): every sample must keep `min_clearance` metres from every geom.

Units: metres. Points are world (x, y, z) with z up.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import numpy as np

from ttsjax.world import scene as sc

if TYPE_CHECKING:  # scipy is imported where a graph is built (planning), not when episodes are loaded
    from scipy.sparse import csr_matrix

UAV_RADIUS = 0.3


class NoPathError(ValueError):
    """No collision-free reference path exists between the given points under the planner's settings."""


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Planner settings (metres). `clearance` is the horizontal inflation, >= the UAV radius plus safety."""

    cell: float = 1.5
    clearance: float = 2.0
    vertical_margin: float = 2.0
    min_clearance: float = 1.0
    sample_step: float = 0.5


# --------------------------------------------------------------------------------------------------------
# Exact distances


def geom_distance(geoms: sc.Geoms, points: np.ndarray) -> np.ndarray:
    """(N, G) signed distance (metres, negative inside) from each of N points (N, 3) to each geom."""
    p = np.asarray(points, float).reshape(-1, 1, 3)
    rot = geoms.rotation_matrices()  # (G, 3, 3) local-to-world
    q = np.einsum("gji,ngj->ngi", rot, p - geoms.pos[None])  # local coordinates
    s = geoms.size[None]
    t = geoms.type[None]
    # box
    e = np.abs(q) - s
    d_box = np.linalg.norm(np.maximum(e, 0), axis=-1) + np.minimum(e.max(-1), 0)
    # cylinder (axis local z)
    dr = np.hypot(q[..., 0], q[..., 1]) - s[..., 0]
    dz = np.abs(q[..., 2]) - s[..., 1]
    d_cyl = np.minimum(np.maximum(dr, dz), 0) + np.hypot(np.maximum(dr, 0), np.maximum(dz, 0))
    # capsule (segment along local z) and sphere
    zc = np.clip(q[..., 2], -s[..., 1], s[..., 1])
    d_cap = np.sqrt(q[..., 0] ** 2 + q[..., 1] ** 2 + (q[..., 2] - zc) ** 2) - s[..., 0]
    d_sph = np.linalg.norm(q, axis=-1) - s[..., 0]
    return np.select([t == sc.BOX, t == sc.CYLINDER, t == sc.CAPSULE], [d_box, d_cyl, d_cap], d_sph)


def sample_polyline(path: np.ndarray, step: float) -> np.ndarray:
    """(S, 3) points along a polyline (P, 3), at most `step` metres apart, including every vertex."""
    path = np.asarray(path, float)
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def path_length(path: np.ndarray) -> float:
    """Length (metres) of a polyline (P, 3)."""
    return float(np.linalg.norm(np.diff(np.asarray(path, float), axis=0), axis=-1).sum())


def min_clearance(geoms: sc.Geoms, path: np.ndarray, step: float = 0.5) -> float:
    """Smallest distance (metres) from a polyline, sampled every `step` metres, to any geom (inf if none)."""
    pts = sample_polyline(path, step)
    if not len(geoms):
        return math.inf
    lo, hi = pts.min(0), pts.max(0)
    r = geoms.bounding_radius()
    near = np.all((geoms.pos > lo - r[:, None] - 5.0) & (geoms.pos < hi + r[:, None] + 5.0), axis=-1)
    g = geoms.select(np.flatnonzero(near))
    if not len(g):
        return math.inf
    best = math.inf
    for chunk in np.array_split(pts, max(1, len(pts) * len(g) // 200_000 + 1)):
        best = min(best, float(geom_distance(g, chunk).min()))
    return best


# --------------------------------------------------------------------------------------------------------
# Height grid


@dataclasses.dataclass(frozen=True)
class HeightGrid:
    """Inflated top heights of a scene on a grid.

    Attributes:
      origin: (2,) world xy of the centre of cell (0, 0).
      cell: cell size, metres.
      top: (ny, nx) highest geom top (metres) within `clearance` of the cell; 0 where there is none.
      clearance: the horizontal inflation used, metres.
    """

    origin: np.ndarray
    cell: float
    top: np.ndarray
    clearance: float

    @property
    def shape(self) -> tuple[int, int]:
        return self.top.shape

    def to_cell(self, xy) -> np.ndarray:
        """(..., 2) world xy -> (..., 2) integer (row, col) = (iy, ix); may be outside the grid."""
        ij = np.rint((np.asarray(xy, float)[..., :2] - self.origin) / self.cell).astype(np.int64)
        return ij[..., ::-1]

    def to_world(self, rc) -> np.ndarray:
        """(..., 2) (row, col) -> (..., 2) world xy of the cell centres."""
        rc = np.asarray(rc)
        return self.origin + rc[..., ::-1] * self.cell

    def top_at(self, xy) -> np.ndarray:
        """(...,) inflated top height at world xy; +inf outside the grid."""
        rc = self.to_cell(xy)
        ny, nx = self.shape
        inside = (rc[..., 0] >= 0) & (rc[..., 0] < ny) & (rc[..., 1] >= 0) & (rc[..., 1] < nx)
        rc = np.clip(rc, 0, [ny - 1, nx - 1])
        return np.where(inside, self.top[rc[..., 0], rc[..., 1]], np.inf)

    def with_geoms(self, geoms: sc.Geoms) -> "HeightGrid":
        """A copy with more geoms (an episode's objects) rasterised in."""
        top = self.top.copy()
        _rasterise(top, self.origin, self.cell, self.clearance, geoms)
        return dataclasses.replace(self, top=top)


def height_grid(geoms: sc.Geoms, extent, cell: float = 1.5, clearance: float = 2.0) -> HeightGrid:
    """Rasterise `geoms` over `extent` (xmin, ymin, xmax, ymax). Cells are inflated by `clearance` plus half a
    cell diagonal, so any point of a free cell is at least `clearance` from every footprint."""
    x0, y0, x1, y1 = extent
    nx = int(math.floor((x1 - x0) / cell)) + 1
    ny = int(math.floor((y1 - y0) / cell)) + 1
    origin = np.array([x0, y0], float)
    top = np.zeros((ny, nx))
    _rasterise(top, origin, cell, clearance, geoms)
    return HeightGrid(origin=origin, cell=float(cell), top=top, clearance=float(clearance))


def _rasterise(top: np.ndarray, origin: np.ndarray, cell: float, clearance: float, geoms: sc.Geoms) -> None:
    if not len(geoms):
        return
    inflate = clearance + cell * math.sqrt(0.5)
    rot = geoms.rotation_matrices()
    s, t = geoms.size, geoms.type
    ax = np.abs(rot)
    # vertical and horizontal half extents of each geom's axis-aligned bounding box
    ext_box = np.einsum("gij,gj->gi", ax, s)
    radial = np.sqrt(np.clip(1 - rot[:, :, 2] ** 2, 0, 1)) * s[:, :1]  # cylinder/capsule disc extent per axis
    ext_cyl = ax[:, :, 2] * s[:, 1:2] + radial
    ext_cap = ax[:, :, 2] * s[:, 1:2] + s[:, :1]
    ext_sph = np.repeat(s[:, :1], 3, axis=1)
    tc = t[:, None]
    ext = np.select([tc == sc.BOX, tc == sc.CYLINDER, tc == sc.CAPSULE], [ext_box, ext_cyl, ext_cap], ext_sph)
    tops = geoms.pos[:, 2] + ext[:, 2]
    upright = np.abs(rot[:, 2, 2]) > 1 - 1e-6
    ny, nx = top.shape
    for g in range(len(geoms)):
        if tops[g] <= 0:
            continue
        c = geoms.pos[g, :2]
        reach = ext[g, :2] + inflate
        i0, j0 = np.floor((c - reach - origin) / cell).astype(int)
        i1, j1 = np.ceil((c + reach - origin) / cell).astype(int)
        i0, j0, i1, j1 = max(i0, 0), max(j0, 0), min(i1, nx - 1), min(j1, ny - 1)
        if i1 < i0 or j1 < j0:
            continue
        xs = origin[0] + cell * np.arange(i0, i1 + 1)
        ys = origin[1] + cell * np.arange(j0, j1 + 1)
        dx = xs[None, :] - c[0]
        dy = ys[:, None] - c[1]
        if upright[g] and t[g] == sc.BOX:
            lx = rot[g, 0, 0] * dx + rot[g, 1, 0] * dy
            ly = rot[g, 0, 1] * dx + rot[g, 1, 1] * dy
            d = np.hypot(np.maximum(np.abs(lx) - s[g, 0], 0), np.maximum(np.abs(ly) - s[g, 1], 0))
        elif upright[g] or t[g] == sc.SPHERE:
            d = np.maximum(np.hypot(dx, dy) - s[g, 0], 0)
        else:  # tilted: conservative axis-aligned footprint
            d = np.hypot(np.maximum(np.abs(dx) - ext[g, 0], 0), np.maximum(np.abs(dy) - ext[g, 1], 0))
        win = top[j0 : j1 + 1, i0 : i1 + 1]
        np.maximum(win, np.where(d <= inflate, tops[g], 0.0), out=win)


# --------------------------------------------------------------------------------------------------------
# Shortest paths on the free grid


def free_mask(grid: HeightGrid, cruise_alt: float, vertical_margin: float) -> np.ndarray:
    """(ny, nx) bool: cells flyable at `cruise_alt` (every obstacle there is `vertical_margin` below)."""
    return grid.top <= cruise_alt - vertical_margin


def grid_graph(free: np.ndarray, cell: float) -> csr_matrix:
    """Sparse 8-connected graph of free cells (diagonals need both side cells free), weights in metres."""
    from scipy.sparse import csr_matrix

    ny, nx = free.shape
    idx = np.arange(ny * nx).reshape(ny, nx)
    rows, cols, wts = [], [], []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = (slice(0, ny - dy), slice(max(0, -dx), nx - max(0, dx)))
        b = (slice(dy, ny), slice(max(0, dx), nx + min(0, dx)))
        ok = free[a] & free[b]
        if dy and dx:  # no corner cutting
            ok &= free[(slice(0, ny - dy), b[1])] & free[(slice(dy, ny), a[1])]
        rows.append(idx[a][ok])
        cols.append(idx[b][ok])
        wts.append(np.full(int(ok.sum()), cell * math.hypot(dy, dx)))
    return csr_matrix(
        (np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(ny * nx, ny * nx)
    )


@dataclasses.dataclass(frozen=True)
class DistanceField:
    """Shortest free-grid path length (metres) from every cell to a goal cell, with predecessors."""

    grid: HeightGrid
    free: np.ndarray
    goal: tuple[int, int]
    dist: np.ndarray  # (ny, nx), inf where unreachable
    pred: np.ndarray  # (ny * nx,) predecessor toward the goal, -9999 at the goal / unreachable

    def cell_path(self, rc) -> np.ndarray:
        """(K, 2) cells from `rc` to the goal; raises NoPathError if unreachable."""
        ny, nx = self.free.shape
        node = int(rc[0]) * nx + int(rc[1])
        if not (0 <= rc[0] < ny and 0 <= rc[1] < nx) or not np.isfinite(self.dist.flat[node]):
            raise NoPathError(f"cell {tuple(int(v) for v in rc)} cannot reach goal cell {self.goal}")
        out = [node]
        while self.pred[node] >= 0:
            node = int(self.pred[node])
            out.append(node)
        out = np.asarray(out)
        return np.stack([out // nx, out % nx], -1)


def distance_field(
    grid: HeightGrid,
    goal_xy,
    cruise_alt: float,
    vertical_margin: float = 2.0,
    limit: float = np.inf,
    graph: csr_matrix | None = None,
) -> DistanceField:
    """Dijkstra from the goal over the cells free at `cruise_alt`, up to `limit` metres of path."""
    from scipy.sparse.csgraph import dijkstra

    free = free_mask(grid, cruise_alt, vertical_margin)
    rc = grid.to_cell(goal_xy)
    ny, nx = free.shape
    if not (0 <= rc[0] < ny and 0 <= rc[1] < nx) or not free[rc[0], rc[1]]:
        raise NoPathError(
            f"goal {np.round(goal_xy, 2).tolist()} is not in free space at altitude {cruise_alt} m"
        )
    graph = grid_graph(free, grid.cell) if graph is None else graph
    dist, pred = dijkstra(
        graph, directed=False, indices=int(rc[0] * nx + rc[1]), return_predecessors=True, limit=limit
    )
    return DistanceField(
        grid=grid, free=free, goal=(int(rc[0]), int(rc[1])), dist=dist.reshape(ny, nx), pred=pred
    )


def _visible(free: np.ndarray, grid: HeightGrid, a: np.ndarray, bs: np.ndarray) -> np.ndarray:
    """(M,) bool: the straight segments a -> bs[m] (world xy) stay on free cells (sampled every cell/4)."""
    lengths = np.linalg.norm(bs - a, axis=-1)
    n = int(math.ceil(lengths.max() / (grid.cell / 4))) + 1 if len(bs) else 1
    u = np.linspace(0.0, 1.0, n)
    pts = a + (bs - a)[:, None, :] * u[None, :, None]  # (M, n, 2)
    rc = grid.to_cell(pts)
    ny, nx = free.shape
    inside = (rc[..., 0] >= 0) & (rc[..., 0] < ny) & (rc[..., 1] >= 0) & (rc[..., 1] < nx)
    rc = np.clip(rc, 0, [ny - 1, nx - 1])
    return np.all(inside & free[rc[..., 0], rc[..., 1]], axis=1)


def shortcut(free: np.ndarray, grid: HeightGrid, xy: np.ndarray) -> np.ndarray:
    """Line-of-sight smoothing of a 2-D polyline (K, 2): from each kept point jump to the farthest visible."""
    keep = [0]
    i = 0
    while i < len(xy) - 1:
        vis = _visible(free, grid, xy[i], xy[i + 1 :])
        j = i + 1 + (int(np.flatnonzero(vis).max()) if vis.any() else 0)
        keep.append(j)
        i = j
    return xy[keep]


# --------------------------------------------------------------------------------------------------------
# The reference path


def path_from_field(field: DistanceField, start, end, cruise_alt: float) -> np.ndarray:
    """(P, 3) start -> climb to `cruise_alt` -> smoothed horizontal path -> descend to `end`."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    cells = field.cell_path(field.grid.to_cell(start[:2]))
    xy = field.grid.to_world(cells).astype(float)
    xy[0], xy[-1] = start[:2], end[:2]
    xy = shortcut(field.free, field.grid, xy)
    pts = [start]
    if abs(cruise_alt - start[2]) > 1e-6:
        pts.append(np.array([start[0], start[1], cruise_alt]))
    pts += [np.array([x, y, cruise_alt]) for x, y in xy[1:-1]]
    if len(xy) > 1 or abs(cruise_alt - end[2]) > 1e-6:
        pts.append(np.array([end[0], end[1], cruise_alt]))
    pts.append(end)
    path = np.stack(pts)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=-1) > 1e-6])
    return path[keep]


def plan_reference_path(
    scene: sc.Scene,
    start,
    end,
    *,
    extra_geoms: sc.Geoms | None = None,
    cruise_alt: float | None = None,
    cruise_levels=(6.0, 10.0, 15.0, 20.0, 30.0, 45.0),
    config: PlannerConfig = PlannerConfig(),
    grid: HeightGrid | None = None,
) -> np.ndarray:
    """A collision-free reference path (P, 3) from `start` (3,) to `end` (3,) through `scene`.

    The path climbs vertically from `start` to a cruise altitude, flies the shortest smoothed horizontal path
    there, and descends vertically to `end`. With `cruise_alt=None` the lowest of `cruise_levels` at or above
    both end points that connects them is used. `extra_geoms` (an episode's objects) are obstacles too.
    `grid` may pass a precomputed `height_grid` of the scene (and extra geoms) to skip rasterising.

    Raises NoPathError naming the reason when no path satisfies the clearances in `config`.
    """
    start, end = np.asarray(start, float).reshape(3), np.asarray(end, float).reshape(3)
    geoms = scene.geoms if extra_geoms is None else sc.Geoms.concatenate([scene.geoms, extra_geoms])
    if grid is None:
        grid = height_grid(geoms, scene.extent, config.cell, config.clearance)
    low = max(start[2], end[2])
    levels = [cruise_alt] if cruise_alt is not None else [h for h in cruise_levels if h >= low] or [low]
    for name, p in (("start", start), ("end", end)):
        if grid.top_at(p[:2]) > p[2] - config.vertical_margin:
            raise NoPathError(
                f"{name} {np.round(p, 2).tolist()} is not in free space: an obstacle within "
                f"{config.clearance} m of it reaches {float(grid.top_at(p[:2])):.1f} m"
            )
    reasons = []
    for h in levels:
        try:
            field = distance_field(grid, end[:2], h, config.vertical_margin)
            path = path_from_field(field, start, end, h)
        except NoPathError as e:
            reasons.append(f"at {h} m: {e}")
            continue
        clear = min_clearance(geoms, path, config.sample_step)
        if clear >= config.min_clearance:
            return path
        reasons.append(f"at {h} m: path clearance {clear:.2f} m < {config.min_clearance} m")
    raise NoPathError(
        "no reference path from "
        f"{np.round(start, 2).tolist()} to {np.round(end, 2).tolist()}: " + "; ".join(reasons)
    )
