"""The object catalogue: sizes, splits, lookalike rules, geometry against MuJoCo."""

import itertools
import math

import mujoco
import numpy as np
import pytest

from ttsjax.world import objects
from ttsjax.world import scene as sc


def _mujoco_model(geoms: sc.Geoms):
    s = sc.Scene(name="objects", style="test", extent=(-20.0, -20.0, 20.0, 20.0), geoms=geoms)
    model = mujoco.MjModel.from_xml_string(sc.scene_to_mjcf(s))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def _world_aabb(model, data, ids):
    """(lo, hi) world bounding box of the given MuJoCo geoms, from MuJoCo's own local AABBs."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for i in ids:
        centre_local, half = model.geom_aabb[i, :3], model.geom_aabb[i, 3:]
        rot = data.geom_xmat[i].reshape(3, 3)
        c = data.geom_xpos[i] + rot @ centre_local
        e = np.abs(rot) @ half
        lo, hi = np.minimum(lo, c - e), np.maximum(hi, c + e)
    return lo, hi


def test_catalogue_size_and_splits():
    cat = objects.CATALOGUE
    assert len(cat) >= 30
    assert 8 <= len(objects.UNSEEN_TYPES) <= 13
    assert set(objects.SEEN_TYPES) | set(objects.UNSEEN_TYPES) == set(cat)
    assert not set(objects.SEEN_TYPES) & set(objects.UNSEEN_TYPES)
    assert all(t.split in ("seen", "unseen") for t in cat.values())
    assert all(cat[n].name == n for n in cat)


def test_types_are_distinguishable_and_described_by_colour_and_noun():
    cat = objects.CATALOGUE.values()
    assert len({(t.colour, t.shape) for t in cat}) == len(cat)
    assert len({t.description for t in cat}) == len(cat)
    for t in cat:
        assert t.description.startswith(t.colour + " "), t
        assert len(t.description.split()) <= 4
        assert t.rgba == objects.COLOURS[t.colour] and len(t.rgba) == 4
    # Colours differ clearly in RGB.
    rgb = np.array([c[:3] for c in objects.COLOURS.values()])
    d = [np.linalg.norm(a - b) for a, b in itertools.combinations(rgb, 2)]
    assert min(d) > 0.25
    # Unseen objects have shapes never seen among the seen types.
    seen_shapes = {objects.CATALOGUE[n].shape for n in objects.SEEN_TYPES}
    assert seen_shapes.isdisjoint({objects.CATALOGUE[n].shape for n in objects.UNSEEN_TYPES})


def test_lookalikes_rules():
    for name, t in objects.CATALOGUE.items():
        look = objects.lookalikes(name)
        own = objects.lookalikes(name, same_split=True)
        assert name not in look and len(set(look)) == len(look)
        assert len(look) >= 2 and len(own) >= 2, name
        assert all(objects.CATALOGUE[o].split == t.split for o in own)
        assert look[: len(own)] == own  # own split first
        for o in look:
            other = objects.CATALOGUE[o]
            assert other.colour == t.colour or other.shape == t.shape
            assert name in objects.lookalikes(o)  # symmetric
    # Every type sharing colour or shape is listed (brute force).
    hydrant = objects.CATALOGUE["red_fire_hydrant"]
    expected = {
        n
        for n, t in objects.CATALOGUE.items()
        if n != hydrant.name and (t.colour == "red" or t.shape == "fire hydrant")
    }
    assert set(objects.lookalikes("red_fire_hydrant")) == expected
    assert {"red_trash_bin", "red_traffic_cone", "yellow_fire_hydrant"} <= expected


def test_unknown_type_raises_with_valid_names():
    with pytest.raises(KeyError, match="red_fire_hydrant"):
        objects.object_geoms("unicorn", (0, 0, 0), 0.0)
    with pytest.raises(KeyError, match="white_sheep"):
        objects.lookalikes("unicorn")
    with pytest.raises(KeyError):
        objects.object_centre("unicorn", (0, 0, 0))
    with pytest.raises(ValueError):
        objects.object_geoms("white_sheep", (0, 0, 0), 0.0, role="building")


def test_every_object_validates_and_matches_mujoco_extent():
    names = list(objects.CATALOGUE)
    parts, spans = [], []
    for k, name in enumerate(names):
        base = np.array([(k % 6) * 6.0 - 15, (k // 6) * 6.0 - 15, 0.0])
        g = objects.object_geoms(name, base, yaw=0.3 * k, role="target" if k % 2 else "distractor")
        g.validate(name)
        assert np.all(g.category == sc.CATEGORIES.index("target" if k % 2 else "distractor"))
        assert np.any(np.all(np.isclose(g.rgba, objects.CATALOGUE[name].rgba), axis=1))  # main colour shows
        spans.append((len(g), base))
        parts.append(g)
    model, data = _mujoco_model(sc.Geoms.concatenate(parts))
    assert model.ngeom == 1 + sum(n for n, _ in spans)
    start = 1  # geom 0 is the ground plane
    for name, (n, base) in zip(names, spans, strict=True):
        lo, hi = _world_aabb(model, data, range(start, start + n))
        start += n
        t = objects.CATALOGUE[name]
        assert lo[2] == pytest.approx(0.0, abs=1e-6), name  # stands on the ground
        assert hi[2] == pytest.approx(t.height, abs=1e-6), name
        assert 0.5 <= t.height <= 3.2, name
        centre = objects.object_centre(name, base)
        np.testing.assert_allclose(centre, base + [0, 0, t.height / 2])
        # The base centre lies inside the object's footprint, well within its extent.
        assert np.all(lo[:2] < base[:2]) and np.all(base[:2] < hi[:2]), name
        assert np.max(hi[:2] - lo[:2]) < 6.0


def test_yaw_turns_the_object_about_its_base():
    base = np.array([3.0, -2.0, 0.0])
    g0 = objects.object_geoms("red_fire_hydrant", base, 0.0)
    g1 = objects.object_geoms("red_fire_hydrant", base, math.pi / 2)
    # The side outlet at +x (local) points along +y after a quarter turn.
    outlet = int(np.argmax(g0.pos[:, 0]))
    np.testing.assert_allclose(g0.pos[outlet] - base, [0.22, 0, 0.55], atol=1e-9)
    np.testing.assert_allclose(g1.pos[outlet] - base, [0, 0.22, 0.55], atol=1e-9)
    # The sheep's capsule body lies along local x: world x at yaw 0, world y at yaw pi/2 (MuJoCo's xmat).
    for yaw, axis in ((0.0, [1, 0, 0]), (math.pi / 2, [0, 1, 0])):
        g = objects.object_geoms("white_sheep", (0, 0, 0), yaw)
        model, data = _mujoco_model(g)
        body = 1 + int(np.argmax(g.type == sc.GEOM_TYPES["capsule"]))
        np.testing.assert_allclose(np.abs(data.geom_xmat[body].reshape(3, 3)[:, 2]), axis, atol=1e-9)
    # Turning keeps the shape: pairwise distances between part centres are unchanged.
    d0 = np.linalg.norm(g0.pos[:, None] - g0.pos[None], axis=-1)
    d1 = np.linalg.norm(g1.pos[:, None] - g1.pos[None], axis=-1)
    np.testing.assert_allclose(d0, d1, atol=1e-9)
