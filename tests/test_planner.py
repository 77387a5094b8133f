"""Planner on hand-built scenes with known answers."""

import math

import numpy as np
import pytest

from ttsjax.world import planner as pl
from ttsjax.world import scene as sc


def boxes(specs, extent=(0.0, 0.0, 100.0, 100.0), name="hand"):
    """A scene of upright boxes, each ((cx, cy, cz), (hx, hy, hz))."""
    n = len(specs)
    geoms = sc.Geoms(
        type=np.full(n, sc.BOX, np.int32),
        pos=np.array([s[0] for s in specs], float).reshape(n, 3),
        quat=np.tile([1.0, 0, 0, 0], (n, 1)),
        size=np.array([s[1] for s in specs], float).reshape(n, 3),
        rgba=np.ones((n, 4)),
        category=np.zeros(n, np.int32),
    )
    return sc.Scene(name, "test", extent, geoms)


# A 40 m tall wall along x = 50 with one 10 m gap at y in [60, 70].
WALL = boxes([((50, 30, 20), (1, 30, 20)), ((50, 85, 20), (1, 15, 20))])


def test_path_goes_through_the_gap():
    path = pl.plan_reference_path(WALL, (10, 20, 5), (90, 20, 5))
    crossing = [
        a + (b - a) * (50 - a[0]) / (b[0] - a[0])
        for a, b in zip(path[:-1], path[1:], strict=True)
        if (a[0] - 50) * (b[0] - 50) < 0
    ]
    assert len(crossing) == 1 and 60 < crossing[0][1] < 70
    assert np.allclose(path[0], (10, 20, 5)) and np.allclose(path[-1], (90, 20, 5))
    assert pl.min_clearance(WALL.geoms, path, 0.1) >= 2.0  # the inflation is a guarantee, not a hope
    # about the shortest way through the gap: two straight legs to a point 2-7 m inside it, plus the climb
    assert 2 * math.hypot(40, 42) <= pl.path_length(path) <= 2 * math.hypot(40, 47) + 4


def test_wall_is_overflown_when_cruising_above_it():
    path = pl.plan_reference_path(WALL, (10, 20, 5), (90, 20, 5), cruise_alt=45.0)
    assert pl.path_length(path) == pytest.approx(80 + 2 * 40)
    assert path[:, 2].max() == pytest.approx(45.0)


def test_open_field_is_straight():
    field = sc.Scene("open", "test", (0.0, 0.0, 600.0, 600.0), sc.Geoms.empty())
    start, end = np.array([10.0, 20.0, 6.0]), np.array([500.0, 410.0, 6.0])
    path = pl.plan_reference_path(field, start, end, cruise_alt=6.0)
    assert pl.path_length(path) == pytest.approx(np.linalg.norm(end - start), abs=1e-6)
    assert len(path) == 2


def test_no_path_raises_a_clear_error():
    closed = boxes([((50, 50, 30), (1, 50, 30))])  # 60 m wall across the whole map
    with pytest.raises(pl.NoPathError, match="no reference path from"):
        pl.plan_reference_path(closed, (10, 20, 5), (90, 20, 5))
    with pytest.raises(pl.NoPathError, match="start .* is not in free space"):
        pl.plan_reference_path(WALL, (50.5, 20, 5), (90, 20, 5))


def test_geom_distance_matches_closed_forms():
    g = sc.Geoms(
        type=np.array([6, 5, 3, 2], np.int32),
        pos=np.zeros((4, 3)),
        quat=np.tile([1.0, 0, 0, 0], (4, 1)),
        size=np.array([[1, 2, 3], [1, 2, 0], [1, 2, 0], [1, 0, 0]], float),
        rgba=np.ones((4, 4)),
        category=np.zeros(4, np.int32),
    )
    p = np.array([[4.0, 0, 0], [0, 0, 6.0], [3.0, 0, 4.0]])
    d = pl.geom_distance(g, p)
    assert d[0] == pytest.approx([3.0, 3.0, 3.0, 3.0])
    assert d[1] == pytest.approx([3.0, 4.0, 3.0, 5.0])
    assert d[2, 0] == pytest.approx(math.hypot(2, 1))
    assert d[2, 1] == pytest.approx(math.hypot(2, 2))
    assert d[2, 2] == pytest.approx(math.hypot(3, 2) - 1)


def test_rotated_box_is_rasterised_by_its_footprint():
    yaw = math.pi / 4
    g = sc.Geoms(
        type=np.array([6], np.int32),
        pos=np.array([[50.0, 50.0, 5.0]]),
        quat=sc.yaw_quat([yaw]),
        size=np.array([[20.0, 1.0, 5.0]]),
        rgba=np.ones((1, 4)),
        category=np.zeros(1, np.int32),
    )
    grid = pl.height_grid(g, (0, 0, 100, 100), cell=1.0, clearance=2.0)
    along = np.array([50, 50]) + 15 * np.array([math.cos(yaw), math.sin(yaw)])
    across = np.array([50, 50]) + 15 * np.array([-math.sin(yaw), math.cos(yaw)])
    assert grid.top_at(along) == pytest.approx(10.0)
    assert grid.top_at(across) == 0.0


def test_every_third_party_import_is_declared():
    """The planner's scipy (and every other import of the package) must be a declared dependency, or the package
    installs and then fails at import. Optional extras count; shapely arrives with the `osm` extra's pyrosm."""
    import ast
    import re
    import sys
    from pathlib import Path

    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib

    root = Path(__file__).resolve().parents[1]
    project = tomllib.loads((root / "pyproject.toml").read_text())["project"]
    specs = project["dependencies"] + [s for extra in project["optional-dependencies"].values() for s in extra]
    declared = {re.match(r"[A-Za-z0-9_.\-]+", s).group(0).lower() for s in specs}
    distribution = {"yaml": "pyyaml", "shapely": "pyrosm"}  # import name -> the distribution that provides it
    imported = set()
    for f in (root / "ttsjax").rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                imported |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                imported.add(node.module.split(".")[0])
    third_party = {m for m in imported if m not in sys.stdlib_module_names and m != "ttsjax"}
    assert "scipy" in third_party
    missing = sorted(m for m in third_party if distribution.get(m, m) not in declared)
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"
