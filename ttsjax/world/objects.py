"""Target objects: a catalogue of object types built from MuJoCo primitives.

Each type is a (colour, shape) pair with a short description in the baseline's style ("red fire hydrant").
No two types share both colour and shape, so every type is distinguishable by one of them. Types marked
`split="unseen"` appear only in the unseen-object split; their shapes (cow, telephone booth, ball, parasol,
vending machine) never occur among the seen types, as in the baseline's "objects never seen in training".

An object is placed by the centre of its base on the ground (`pos`, z = ground) and a yaw about +z.
Geoms follow scene.py's size conventions; local part positions below are in the object's frame (x forward).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from ttsjax.world import scene as sc


@dataclasses.dataclass(frozen=True)
class ObjectType:
    """One target object type. `height` (metres) is the top of the object above its base."""

    name: str
    description: str
    colour: str
    shape: str
    rgba: tuple
    split: str
    height: float


COLOURS = {
    "red": (0.85, 0.08, 0.08, 1.0),
    "yellow": (0.95, 0.82, 0.08, 1.0),
    "green": (0.1, 0.62, 0.2, 1.0),
    "blue": (0.1, 0.3, 0.88, 1.0),
    "orange": (1.0, 0.5, 0.05, 1.0),
    "white": (0.95, 0.95, 0.95, 1.0),
    "black": (0.07, 0.07, 0.07, 1.0),
    "brown": (0.5, 0.3, 0.12, 1.0),
    "purple": (0.55, 0.18, 0.72, 1.0),
    "pink": (1.0, 0.48, 0.75, 1.0),
    "grey": (0.55, 0.55, 0.57, 1.0),
}
# Secondary part colours (wheels, posts, legs, pedestals); "main" means the type's own colour.
_PART_RGBA = {
    "dark": (0.12, 0.12, 0.12, 1.0),
    "stone": (0.6, 0.6, 0.6, 1.0),
    "light": (0.92, 0.92, 0.92, 1.0),
}

# Axis quaternions (w, x, y, z) that turn a capsule/cylinder's local z onto the object's x or y axis.
_AXIS_QUAT = {
    "z": (1.0, 0.0, 0.0, 0.0),
    "x": (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0),
    "y": (math.sqrt(0.5), -math.sqrt(0.5), 0.0, 0.0),
}

# A part: (geom type, local centre (x, y, z above base), size, axis, colour key).
_Part = tuple


def _cone() -> list[_Part]:
    parts = [("box", (0, 0, 0.025), (0.36, 0.36, 0.025), "z", "main")]
    for k, r in enumerate((0.3, 0.24, 0.18, 0.12, 0.07)):
        parts.append(
            ("cylinder", (0, 0, 0.05 + 0.1 + 0.2 * k), (r, 0.1, 0), "z", "light" if k == 2 else "main")
        )
    return parts


def _car(taxi: bool = False) -> list[_Part]:
    parts = [
        ("box", (0, 0, 0.65), (2.1, 0.9, 0.35), "z", "main"),
        ("box", (-0.2, 0, 1.25), (1.1, 0.8, 0.25), "z", "main"),
    ]
    parts += [
        ("cylinder", (sx * 1.35, sy * 0.85, 0.33), (0.33, 0.12, 0), "y", "dark")
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    if taxi:
        parts.append(("box", (-0.2, 0, 1.58), (0.25, 0.4, 0.08), "z", "light"))
    return parts


def _quadruped(body_half, body_z, head_r_or_half, head_x, head_z, leg_r, leg_half, leg_dx, leg_dy, capsule):
    if capsule:  # sheep: woolly rounded body and head
        parts = [
            ("capsule", (0, 0, body_z), (body_half[2], body_half[0] - body_half[2], 0), "x", "main"),
            ("sphere", (head_x, 0, head_z), (head_r_or_half, 0, 0), "z", "main"),
        ]
    else:  # cow: boxy body and head
        parts = [
            ("box", (0, 0, body_z), body_half, "z", "main"),
            ("box", (head_x, 0, head_z), head_r_or_half, "z", "main"),
        ]
    parts += [
        ("cylinder", (sx * leg_dx, sy * leg_dy, leg_half), (leg_r, leg_half, 0), "z", "dark")
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    return parts


SHAPES: dict[str, list[_Part]] = {
    "fire hydrant": [
        ("cylinder", (0, 0, 0.05), (0.24, 0.05, 0), "z", "main"),
        ("cylinder", (0, 0, 0.45), (0.18, 0.35, 0), "z", "main"),
        ("sphere", (0, 0, 0.8), (0.2, 0, 0), "z", "main"),
        ("capsule", (0, 0, 0.55), (0.08, 0.2, 0), "y", "main"),
        ("cylinder", (0.22, 0, 0.55), (0.1, 0.06, 0), "x", "main"),
    ],
    "trash bin": [
        ("cylinder", (0, 0, 0.5), (0.35, 0.5, 0), "z", "main"),
        ("cylinder", (0, 0, 1.04), (0.39, 0.04, 0), "z", "main"),
        ("box", (0, 0, 1.12), (0.15, 0.03, 0.04), "z", "dark"),
    ],
    "traffic cone": _cone(),
    "mailbox": [
        ("box", (0, 0, 0.45), (0.07, 0.07, 0.45), "z", "dark"),
        ("box", (0, 0, 1.1), (0.32, 0.24, 0.2), "z", "main"),
        ("cylinder", (0, 0, 1.3), (0.24, 0.32, 0), "x", "main"),
    ],
    "sheep": _quadruped((0.72, 0.36, 0.36), 0.8, 0.22, 0.82, 1.0, 0.06, 0.25, 0.35, 0.18, capsule=True),
    "car": _car(),
    "taxi": _car(taxi=True),
    "bench": [
        ("box", (0, 0, 0.46), (0.95, 0.26, 0.04), "z", "main"),
        ("box", (0, -0.24, 0.82), (0.95, 0.04, 0.2), "z", "main"),
        ("box", (-0.85, 0, 0.21), (0.05, 0.26, 0.21), "z", "dark"),
        ("box", (0.85, 0, 0.21), (0.05, 0.26, 0.21), "z", "dark"),
    ],
    "statue": [
        ("box", (0, 0, 0.5), (0.6, 0.6, 0.5), "z", "stone"),
        ("capsule", (0, 0, 1.75), (0.32, 0.43, 0), "z", "main"),
        ("sphere", (0, 0, 2.75), (0.27, 0, 0), "z", "main"),
        ("capsule", (0, 0, 2.0), (0.1, 0.55, 0), "y", "main"),
    ],
    "barrel": [
        ("cylinder", (0, 0, 0.5), (0.34, 0.5, 0), "z", "main"),
        ("cylinder", (0, 0, 0.22), (0.36, 0.03, 0), "z", "dark"),
        ("cylinder", (0, 0, 0.78), (0.36, 0.03, 0), "z", "dark"),
    ],
    "crate": [
        ("box", (0, 0, 0.6), (0.6, 0.6, 0.6), "z", "main"),
        ("box", (0, 0, 0.6), (0.62, 0.62, 0.06), "z", "dark"),
    ],
    "cow": _quadruped(
        (0.9, 0.4, 0.38), 1.12, (0.28, 0.2, 0.2), 1.12, 1.4, 0.09, 0.37, 0.68, 0.26, capsule=False
    ),
    "telephone booth": [
        ("box", (0, 0, 1.15), (0.55, 0.55, 1.15), "z", "main"),
        ("box", (0, 0, 2.38), (0.6, 0.6, 0.08), "z", "main"),
        ("box", (0.56, 0, 1.3), (0.02, 0.4, 0.7), "z", "light"),
    ],
    "ball": [("sphere", (0, 0, 0.75), (0.75, 0, 0), "z", "main")],
    "parasol": [
        ("cylinder", (0, 0, 0.05), (0.35, 0.05, 0), "z", "dark"),
        ("cylinder", (0, 0, 1.15), (0.04, 1.1, 0), "z", "stone"),
        ("cylinder", (0, 0, 2.2), (1.3, 0.07, 0), "z", "main"),
        ("sphere", (0, 0, 2.3), (0.12, 0, 0), "z", "main"),
    ],
    "vending machine": [
        ("box", (0, 0, 0.95), (0.45, 0.5, 0.95), "z", "main"),
        ("box", (0.46, 0, 1.2), (0.02, 0.35, 0.5), "z", "light"),
    ],
}

# (name, colour, shape-builder key, noun, split); description is "<colour> <noun>".
_TYPES = (
    ("red_fire_hydrant", "red", "fire hydrant", "fire hydrant", "seen"),
    ("yellow_fire_hydrant", "yellow", "fire hydrant", "fire hydrant", "seen"),
    ("red_trash_bin", "red", "trash bin", "trash bin", "seen"),
    ("green_trash_bin", "green", "trash bin", "trash bin", "seen"),
    ("blue_trash_bin", "blue", "trash bin", "trash bin", "seen"),
    ("orange_traffic_cone", "orange", "traffic cone", "traffic cone", "seen"),
    ("red_traffic_cone", "red", "traffic cone", "traffic cone", "seen"),
    ("blue_mailbox", "blue", "mailbox", "mailbox", "seen"),
    ("red_mailbox", "red", "mailbox", "mailbox", "seen"),
    ("white_sheep", "white", "sheep", "sheep", "seen"),
    ("black_sheep", "black", "sheep", "sheep", "seen"),
    ("yellow_taxi", "yellow", "taxi", "car", "seen"),
    ("red_car", "red", "car", "car", "seen"),
    ("white_car", "white", "car", "car", "seen"),
    ("green_bench", "green", "bench", "bench", "seen"),
    ("brown_bench", "brown", "bench", "bench", "seen"),
    ("black_bench", "black", "bench", "bench", "seen"),
    ("white_statue", "white", "statue", "statue", "seen"),
    ("orange_barrel", "orange", "barrel", "barrel", "seen"),
    ("blue_barrel", "blue", "barrel", "barrel", "seen"),
    ("brown_crate", "brown", "crate", "crate", "seen"),
    ("yellow_crate", "yellow", "crate", "crate", "seen"),
    ("brown_cow", "brown", "cow", "cow", "unseen"),
    ("black_cow", "black", "cow", "cow", "unseen"),
    ("white_cow", "white", "cow", "cow", "unseen"),
    ("red_telephone_booth", "red", "telephone booth", "telephone booth", "unseen"),
    ("blue_telephone_booth", "blue", "telephone booth", "telephone booth", "unseen"),
    ("purple_ball", "purple", "ball", "ball", "unseen"),
    ("pink_ball", "pink", "ball", "ball", "unseen"),
    ("yellow_parasol", "yellow", "parasol", "parasol", "unseen"),
    ("red_parasol", "red", "parasol", "parasol", "unseen"),
    ("pink_parasol", "pink", "parasol", "parasol", "unseen"),
    ("blue_vending_machine", "blue", "vending machine", "vending machine", "unseen"),
    ("purple_vending_machine", "purple", "vending machine", "vending machine", "unseen"),
)
_BUILDER = {name: key for name, _, key, _, _ in _TYPES}
_DESCRIPTION_NOUN = {"yellow_taxi": "taxi"}


def _parts_top(parts: list[_Part]) -> float:
    top = 0.0
    for t, (_, _, z), size, axis, _ in parts:
        if t == "box":
            half = size[2]
        elif t == "sphere" or axis != "z":
            half = size[0]
        else:
            half = size[1] + (size[0] if t == "capsule" else 0.0)
        top = max(top, z + half)
    return round(top, 4)


CATALOGUE: dict[str, ObjectType] = {
    name: ObjectType(
        name=name,
        description=f"{colour} {_DESCRIPTION_NOUN.get(name, noun)}",
        colour=colour,
        shape=noun,
        rgba=COLOURS[colour],
        split=split,
        height=_parts_top(SHAPES[key]),
    )
    for name, colour, key, noun, split in _TYPES
}
SEEN_TYPES: tuple[str, ...] = tuple(n for n, t in CATALOGUE.items() if t.split == "seen")
UNSEEN_TYPES: tuple[str, ...] = tuple(n for n, t in CATALOGUE.items() if t.split == "unseen")


def get_type(type_name: str) -> ObjectType:
    """The catalogue entry; an unknown name raises KeyError listing the valid ones."""
    try:
        return CATALOGUE[type_name]
    except KeyError:
        raise KeyError(f"unknown object type {type_name!r}; valid types: {sorted(CATALOGUE)}") from None


def _quat_mul(a, b) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def object_geoms(type_name: str, pos, yaw: float, role: str = "target") -> sc.Geoms:
    """The geoms of one object whose base centre is at `pos` (x, y, ground z), turned by `yaw` radians.

    role: "target" or "distractor" (the geoms' category)."""
    obj = get_type(type_name)
    if role not in ("target", "distractor"):
        raise ValueError(f"role must be 'target' or 'distractor', got {role!r}")
    parts = SHAPES[_BUILDER[type_name]]
    base = np.asarray(pos, float).reshape(3)
    c, s = math.cos(yaw), math.sin(yaw)
    qyaw = sc.yaw_quat(yaw)
    types, centres, quats, sizes, rgbas = [], [], [], [], []
    for t, (x, y, z), size, axis, colour in parts:
        types.append(sc.GEOM_TYPES[t])
        centres.append(base + (c * x - s * y, s * x + c * y, z))
        quats.append(_quat_mul(qyaw, _AXIS_QUAT[axis]))
        sizes.append(size)
        rgbas.append(obj.rgba if colour == "main" else _PART_RGBA[colour])
    return sc.Geoms.from_rows(type=types, pos=centres, quat=quats, size=sizes, rgba=rgbas,
                              category=[sc.CATEGORIES.index(role)] * len(parts))


def object_centre(type_name: str, pos) -> np.ndarray:
    """(3,) the object's geometric centre: half its height above the base centre `pos`."""
    obj = get_type(type_name)
    return np.asarray(pos, float).reshape(3) + np.array([0.0, 0.0, 0.5 * obj.height])


def lookalikes(type_name: str, same_split: bool = False) -> tuple[str, ...]:
    """Other types sharing the colour or the shape of `type_name` (candidates for distractors).

    Types of the same split come first; with `same_split=True` only those are returned."""
    obj = get_type(type_name)
    similar = [
        n for n, t in CATALOGUE.items() if n != type_name and (t.colour == obj.colour or t.shape == obj.shape)
    ]
    own = [n for n in similar if CATALOGUE[n].split == obj.split]
    return tuple(own) if same_split else tuple(own + [n for n in similar if n not in own])


# ---- facts the stop detector reads (ttsjax.sim.detector, detector="baseline") ---------------------------------

SAMPLE_POINTS = 12  # S: sample points per object (the most parts a type has is 7; the rest is padding)


def sample_points(type_name: str, pos, yaw: float, count: int = SAMPLE_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """The object's sample points for visibility tests: the centre of each of its parts (geoms), in world
    coordinates (metres), for the object's base centre `pos` (x, y, ground z) turned by `yaw` radians; the
    same centres `object_geoms` places its geoms at.

    Returns (points (count, 3) float32, valid (count,) bool): the part centres in the order of the type's
    parts, then padding rows (the last part centre repeated, valid False). A type with more than `count`
    parts keeps its first `count` (no catalogue type has more than 7; count defaults to `SAMPLE_POINTS`)."""
    get_type(type_name)
    parts = SHAPES[_BUILDER[type_name]][:count]
    base = np.asarray(pos, float).reshape(3)
    c, s = math.cos(yaw), math.sin(yaw)
    pts = np.array([base + (c * x - s * y, s * x + c * y, z) for _, (x, y, z), _, _, _ in parts])
    out = np.repeat(pts[-1:], count, 0)
    out[: len(pts)] = pts
    return out.astype(np.float32), np.arange(count) < len(pts)


def _footprint_discs(parts: list[_Part]) -> list[tuple[float, float, float]]:
    """The object's horizontal footprint (object frame) as discs (x, y, radius) whose union's convex hull is
    the footprint's: a box's four corners (radius 0), a sphere or upright cylinder/capsule a disc, a lying
    cylinder its rectangle's corners, a lying capsule the discs at its two ends."""
    discs = []
    for t, (x, y, _), size, axis, _ in parts:
        if t == "box":
            discs += [(x + sx * size[0], y + sy * size[1], 0.0) for sx in (-1, 1) for sy in (-1, 1)]
        elif t == "sphere" or axis == "z":
            discs.append((x, y, size[0]))
        else:
            r, half = size[0], size[1]
            ax = (1.0, 0.0) if axis == "x" else (0.0, 1.0)
            if t == "capsule":
                discs += [(x + k * half * ax[0], y + k * half * ax[1], r) for k in (-1, 1)]
            else:
                along = [(k * half * ax[0], k * half * ax[1]) for k in (-1, 1)]
                across = [(j * r * ax[1], j * r * ax[0]) for j in (-1, 1)]
                discs += [(x + a[0] + b[0], y + a[1] + b[1], 0.0) for a in along for b in across]
    return discs


@functools.lru_cache(maxsize=None)
def object_size(type_name: str) -> tuple[float, float]:
    """(width, height) in metres: width = the largest horizontal extent of the object (the diameter of its
    footprint, i.e. the largest distance between two points of it, the same for every yaw: for a car the
    diagonal of its body, 4.57 m), height = the top of the object above its base (`ObjectType.height`).
    Exact for the catalogue's primitives: the largest of |c_i - c_j| + r_i + r_j over the footprint's discs.
    Cached per type (the catalogue is fixed)."""
    obj = get_type(type_name)
    discs = _footprint_discs(SHAPES[_BUILDER[type_name]])
    width = max(math.hypot(a[0] - b[0], a[1] - b[1]) + a[2] + b[2] for a in discs for b in discs)
    return round(width, 4), obj.height


# Shape classes for look-alike similarity: what an open-vocabulary detector prompted with one shape's name
# would most plausibly also box. Every catalogue shape is in exactly one class.
SHAPE_CLASSES: dict[str, tuple[str, ...]] = {
    "vehicle": ("car",),
    "container": ("trash bin", "barrel", "crate"),
    "animal": ("sheep", "cow"),
    "street furniture": ("fire hydrant", "traffic cone", "mailbox", "bench", "telephone booth",
                         "vending machine", "parasol"),
    "statue": ("statue",),
    "ball": ("ball",),
}
_SHAPE_CLASS = {shape: cls for cls, shapes in SHAPE_CLASSES.items() for shape in shapes}
SIMILARITY_COLOUR = 0.3  # weight of a shared colour
SIMILARITY_SHAPE = 0.7   # weight of a shared shape (half of it for a shared shape class only)


def shape_class(type_name: str) -> str:
    """The shape class (a key of `SHAPE_CLASSES`) of a type."""
    return _SHAPE_CLASS[get_type(type_name).shape]


def similarity(a: str, b: str) -> float:
    """Look-alike similarity of type `b` to type `a`, in [0, 1], symmetric:

        1                                    a == b
        0.3 * [same colour] + 0.7 * shape    otherwise, shape = 1 same shape, 0.5 same shape class, else 0.

    So a same-shape other-colour type scores 0.7 (a white car for "red car": the category a detector is
    prompted with), a same-colour type of the same class 0.65 (a blue barrel for "blue trash bin"), a
    same-colour unrelated type 0.3, an unrelated type 0. No two
    catalogue types share both colour and shape, so only a == b reaches 1."""
    ta, tb = get_type(a), get_type(b)
    if a == b:
        return 1.0
    if ta.shape == tb.shape:
        shape = 1.0
    elif _SHAPE_CLASS[ta.shape] == _SHAPE_CLASS[tb.shape]:
        shape = 0.5
    else:
        shape = 0.0
    return round(SIMILARITY_COLOUR * (ta.colour == tb.colour) + SIMILARITY_SHAPE * shape, 6)
