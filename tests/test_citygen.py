"""Procedural cities, the committed maps and their registry, and malformed scene files.

The per-map tests are about the committed maps: they iterate over the committed registry (`scenes/maps/
index.json`) only. Maps of your own are checked by `ttsjax scene validate` (tests/test_own_world.py)."""

import json
import math

import mujoco
import numpy as np
import pytest
from scipy import ndimage

from ttsjax.world import citygen, maps
from ttsjax.world import scene as sc

ALL_MAPS = maps.committed().names()          # the committed registry, whatever else a user has
PROCEDURAL = [n for n in ALL_MAPS if maps.map_info(n)["style"] in citygen.STYLES]


def _aabbs_from_mujoco(scene: sc.Scene) -> tuple[np.ndarray, np.ndarray]:
    """(G, 3) world lower and upper corners of every scene geom's box, from MuJoCo's compiled model
    (independent of our size conventions)."""
    model = mujoco.MjModel.from_xml_string(sc.scene_to_mjcf(scene))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert model.ngeom == len(scene.geoms) + 1
    rot = data.geom_xmat[1:].reshape(-1, 3, 3)
    centre = data.geom_xpos[1:] + np.einsum("gij,gj->gi", rot, model.geom_aabb[1:, :3])
    half = np.einsum("gij,gj->gi", np.abs(rot), model.geom_aabb[1:, 3:])
    return centre - half, centre + half


def test_geom_type_constants_are_mujocos():
    """The world layer spells out mjtGeom values so it need not import MuJoCo; they must be MuJoCo's, and sim
    must use the same objects rather than its own copy."""
    from ttsjax.sim import collision

    assert (sc.SPHERE, sc.CAPSULE, sc.CYLINDER, sc.BOX) == (
        int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_CAPSULE),
        int(mujoco.mjtGeom.mjGEOM_CYLINDER), int(mujoco.mjtGeom.mjGEOM_BOX))
    assert sc.GEOM_TYPES == {"sphere": sc.SPHERE, "capsule": sc.CAPSULE, "cylinder": sc.CYLINDER, "box": sc.BOX}
    assert (collision.SPHERE, collision.CAPSULE, collision.CYLINDER, collision.BOX) == (
        sc.SPHERE, sc.CAPSULE, sc.CYLINDER, sc.BOX)


def test_registry_roles_and_styles():
    seen, unseen = maps.list_maps("seen"), maps.list_maps("unseen")
    assert set(seen) | set(unseen) == set(ALL_MAPS) and not set(seen) & set(unseen)
    seen_styles = [maps.map_info(n)["style"] for n in seen]
    assert len(seen) >= 8 and len(set(seen_styles)) >= 4
    assert set(seen_styles) <= set(citygen.SEEN_STYLES)
    unseen_styles = {maps.map_info(n)["style"] for n in unseen}
    assert set(citygen.UNSEEN_STYLES) <= unseen_styles and "osm_helsinki" in unseen_styles
    assert not unseen_styles & set(citygen.SEEN_STYLES)  # unseen maps have styles never seen
    assert maps.MAPS_DIR.name == "maps" and (maps.MAPS_DIR / "index.json").is_file()
    with pytest.raises(KeyError, match="downtown_0"):
        maps.load_map("atlantis")
    with pytest.raises(KeyError, match="downtown_0"):
        maps.map_info("atlantis")
    with pytest.raises(KeyError):
        maps.list_maps("training")


@pytest.mark.parametrize("name", ALL_MAPS)
def test_committed_map(name):
    info = maps.map_info(name)
    path = maps.MAPS_DIR / info["file"]
    assert path.stat().st_size < 300_000
    scene = maps.load_map(name)
    assert maps.load_map(name) is scene  # cached
    assert not scene.geoms.pos.flags.writeable
    assert scene.name == name and scene.style == info["style"]
    x0, y0, x1, y1 = scene.extent
    assert 300 <= x1 - x0 <= 600 and 300 <= y1 - y0 <= 600
    lo, hi = _aabbs_from_mujoco(scene)
    assert hi[:, 2].max() <= 110.0
    assert lo[:, 2].min() >= -1e-6  # nothing below the ground
    # Every geom lies inside the map (a few metres of overhang at most).
    assert np.all(lo[:, :2] > np.array([x0, y0]) - 5) and np.all(hi[:, :2] < np.array([x1, y1]) + 5)
    g = scene.geoms
    present = {sc.CATEGORIES[c] for c in np.unique(g.category)}
    assert not present & {"target", "distractor"}
    if scene.style in citygen.STYLES:
        assert 300 <= len(g) <= 1500
        assert set(citygen.STYLE_CATEGORIES[scene.style]) <= present
    elif scene.style.startswith("osm_"):        # footprints of real buildings only (ttsjax.world.osm)
        assert present == {"building"}


@pytest.mark.parametrize("name", PROCEDURAL)
def test_committed_procedural_map_is_reproducible(name):
    info = maps.map_info(name)
    regenerated = citygen.generate_city(info["style"], info["seed"], name=name)
    committed = json.loads((maps.MAPS_DIR / info["file"]).read_text())
    assert json.loads(json.dumps(regenerated.to_dict())) == committed


@pytest.mark.parametrize("name", ALL_MAPS)
def test_streets_connect_the_map(name):
    """At 10 m altitude, with 1 m clearance, nearly all free space is one connected region."""
    occ = citygen.occupancy_slice(maps.load_map(name), z=10.0, resolution=2.0, clearance=1.0)
    free = ~occ
    labels, _ = ndimage.label(free)
    largest = np.bincount(labels.ravel())[1:].max()
    assert largest / free.sum() > 0.9
    assert 0.02 < occ.mean() < 0.7


def test_generate_city_determinism_and_styles():
    assert len(citygen.STYLES) >= 6 and len(citygen.SEEN_STYLES) >= 4 and len(citygen.UNSEEN_STYLES) >= 2
    for style in citygen.STYLES:
        a, b = citygen.generate_city(style, 7), citygen.generate_city(style, 7)
        for f in ("type", "pos", "quat", "size", "rgba", "category"):
            np.testing.assert_array_equal(getattr(a.geoms, f), getattr(b.geoms, f))
        c = citygen.generate_city(style, 8)
        assert len(c.geoms) != len(a.geoms) or not np.array_equal(c.geoms.pos, a.geoms.pos)
        a.validate()
    small = citygen.generate_city("downtown", 3, size=320.0)
    assert small.extent == (-160.0, -160.0, 160.0, 160.0)
    with pytest.raises(KeyError, match="suburb"):
        citygen.generate_city("atlantis", 0)


def test_some_buildings_are_turned():
    scene = maps.load_map("downtown_0")
    b = scene.geoms.select(scene.geoms.category == sc.CATEGORIES.index("building"))
    yaw = 2 * np.arctan2(b.quat[:, 3], b.quat[:, 0])
    assert np.any(np.abs(yaw) > 0.05)
    assert np.allclose(b.quat[:, 1:3], 0)  # upright


def test_occupancy_slice_hand_built():
    box = sc.Geoms(
        type=np.array([6, 2], np.int32),
        pos=np.array([[0.0, 0.0, 5.0], [20.0, 0.0, 3.0]]),
        quat=np.array([sc.yaw_quat(math.pi / 4), [1.0, 0, 0, 0]]),
        size=np.array([[5.0, 1.0, 5.0], [2.0, 0, 0]]),
        rgba=np.ones((2, 4)),
        category=np.zeros(2, np.int32),
    )
    scene = sc.Scene(name="t", style="test", extent=(-50.0, -50.0, 50.0, 50.0), geoms=box)
    occ = citygen.occupancy_slice(scene, z=3.0, resolution=1.0)
    centre = lambda x, y: occ[int(x + 50), int(y + 50)]  # noqa: E731  cell whose centre is (x, y)
    assert centre(2.5, 2.5) and centre(-3.5, -3.5)  # along the box's turned long axis
    assert not centre(3.5, -3.5)  # across it, beyond the 1 m half-width
    assert centre(20.5, 0.5) and centre(21.5, 0.5) and not centre(22.5, 0.5)  # the sphere's equator, r = 2
    assert not citygen.occupancy_slice(scene, z=10.5, resolution=1.0).any()  # above both
    # Clearance grows the footprint: above the sphere by 0.5 m still counts within 1 m clearance.
    assert citygen.occupancy_slice(scene, z=5.5, resolution=1.0, clearance=1.0)[70, 50]


# ---- malformed scene files: the error names the file and the field --------------------------------------
def _good_scene_dict():
    return {
        "format": sc.SCENE_FORMAT,
        "name": "t",
        "style": "test",
        "extent": [-10, -10, 10, 10],
        "geoms": [
            {"type": "box", "pos": [0, 0, 1], "size": [1, 1, 1], "category": "building"},
            {"type": "sphere", "pos": [3, 0, 1], "size": [0.5], "category": "tree"},
        ],
    }


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d["geoms"][1].update(type="cone"), "type"),
        (lambda d: d["geoms"][0].pop("pos"), "pos"),
        (lambda d: d["geoms"][0].update(pos=[0, 0, float("nan")]), "pos"),
        (lambda d: d["geoms"][0].update(size=[1, 1, float("inf")]), "size"),
        (lambda d: d["geoms"][0].update(pos=[0, 0]), "pos"),
        (lambda d: d["geoms"][0].update(quat=[1, 0, 0]), "quat"),
        (lambda d: d["geoms"][0].update(size=[1, -1, 1]), "size"),
        (lambda d: d["geoms"][0].update(category="castle"), "category"),
        (lambda d: d.pop("geoms"), "geoms"),
        (lambda d: d.update(extent=[0, 0, 10]), "extent"),
        (lambda d: d.update(format="scene/0"), "format"),
    ],
)
def test_malformed_scene_file(tmp_path, mutate, field):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_good_scene_dict()))
    assert len(sc.load_scene(path).geoms) == 2  # the unmutated file is fine
    d = _good_scene_dict()
    mutate(d)
    path.write_text(json.dumps(d))
    with pytest.raises(sc.SceneFormatError) as err:
        sc.load_scene(path)
    assert str(path) in str(err.value) and f"'{field}'" in str(err.value)
