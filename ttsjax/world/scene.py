"""Scenes: static obstacle geometry of one map, its file format, validation and MJCF export.

A scene is a flat list of primitive geoms on a ground plane at z = 0. Geom types use MuJoCo's `mjtGeom`
numbering and size conventions, so a scene exports one-to-one to MJCF and MuJoCo C can serve as the
independent reference for depth and collisions:

    sphere   (type 2): size = (radius, 0, 0)
    capsule  (type 3): size = (radius, half-length of the cylinder part, 0), axis = local z
    cylinder (type 5): size = (radius, half-height, 0), axis = local z
    box      (type 6): size = (half-x, half-y, half-z)

Orientation is a unit quaternion (w, x, y, z), MuJoCo's convention. Units: metres.

File format (`scenes/maps/<name>.json`, documented in `docs/formats.md`)::

    {"format": "ttsjax.scene/1", "name": "downtown_0", "style": "downtown",
     "extent": [xmin, ymin, xmax, ymax],
     "geoms": [{"type": "box", "pos": [x, y, z], "size": [hx, hy, hz],
                "quat": [w, x, y, z], "rgba": [r, g, b, a], "category": "building"}, ...]}

`quat` and `rgba` are optional (identity and the category's default colour).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from ttsjax.world import files

SCENE_FORMAT = "ttsjax.scene/1"

# MuJoCo `mjtGeom` values (mjGEOM_SPHERE, ...), spelled out so the world layer needs no MuJoCo import;
# tests/test_citygen.py checks them against `mujoco.mjtGeom`.
SPHERE, CAPSULE, CYLINDER, BOX = 2, 3, 5, 6
GEOM_TYPES = {"sphere": SPHERE, "capsule": CAPSULE, "cylinder": CYLINDER, "box": BOX}
GEOM_NAMES = {v: k for k, v in GEOM_TYPES.items()}

# Semantic categories of geoms; `target` and `distractor` are added per episode, never stored in a map.
CATEGORIES = (
    "building",
    "tree",
    "pole",
    "furniture",
    "vehicle",
    "wall",
    "misc",
    "target",
    "distractor",
)
RESERVED_CATEGORIES = ("target", "distractor")    # a map file may not hold them: they mark an episode's objects
# metres: the largest |coordinate| or size of a geom and of a map's extent. Far beyond any city (the committed
# maps span < 2 km); it keeps every distance finite in float32 (a size of 1e308 became inf on the device).
MAX_COORDINATE = 1e5
CATEGORY_RGBA = {
    "building": (0.62, 0.6, 0.57, 1.0),
    "tree": (0.2, 0.45, 0.15, 1.0),
    "pole": (0.35, 0.35, 0.38, 1.0),
    "furniture": (0.45, 0.3, 0.2, 1.0),
    "vehicle": (0.2, 0.3, 0.6, 1.0),
    "wall": (0.55, 0.5, 0.45, 1.0),
    "misc": (0.5, 0.5, 0.5, 1.0),
    "target": (1.0, 0.0, 0.0, 1.0),
    "distractor": (1.0, 0.0, 0.0, 1.0),
}


class SceneFormatError(ValueError):
    """A scene (or episode) file is malformed. The message names the file, the field and the problem."""


@dataclasses.dataclass(frozen=True)
class Geoms:
    """A set of G primitive geoms (host-side NumPy arrays).

    Attributes:
      type: (G,) int32 MuJoCo geom type (2 sphere, 3 capsule, 5 cylinder, 6 box).
      pos: (G, 3) float centre, metres.
      quat: (G, 4) float unit quaternion (w, x, y, z).
      size: (G, 3) float MuJoCo size parameters, metres.
      rgba: (G, 4) float colour.
      category: (G,) int32 index into `CATEGORIES`.
    """

    type: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    size: np.ndarray
    rgba: np.ndarray
    category: np.ndarray

    def __len__(self) -> int:
        return int(self.type.shape[0])

    @staticmethod
    def empty() -> "Geoms":
        return Geoms(
            type=np.zeros((0,), np.int32),
            pos=np.zeros((0, 3)),
            quat=np.zeros((0, 4)),
            size=np.zeros((0, 3)),
            rgba=np.zeros((0, 4)),
            category=np.zeros((0,), np.int32),
        )

    @staticmethod
    def from_rows(type, pos, quat, size, rgba, category) -> "Geoms":
        """Geoms from per-geom sequences (lists of numbers or arrays), converted and shaped."""
        return Geoms(type=np.asarray(type, np.int32).reshape(-1), pos=np.asarray(pos, float).reshape(-1, 3),
                     quat=np.asarray(quat, float).reshape(-1, 4), size=np.asarray(size, float).reshape(-1, 3),
                     rgba=np.asarray(rgba, float).reshape(-1, 4), category=np.asarray(category, np.int32).reshape(-1))

    @staticmethod
    def concatenate(parts: Sequence["Geoms"]) -> "Geoms":
        """One set of the geoms of `parts`, in order (e.g. a map's geoms and an episode's `object_geoms()`)."""
        parts = [p for p in parts if len(p)]
        if not parts:
            return Geoms.empty()
        return Geoms(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                        for f in dataclasses.fields(Geoms)})

    def select(self, index) -> "Geoms":
        return Geoms(**{f.name: getattr(self, f.name)[index] for f in dataclasses.fields(Geoms)})

    def rotation_matrices(self) -> np.ndarray:
        """(G, 3, 3) local-to-world rotation matrices."""
        return quat_to_mat(self.quat)

    def bounding_radius(self) -> np.ndarray:
        """(G,) radius of a sphere about `pos` that contains each geom (exact for culling)."""
        s = self.size
        r = np.where(self.type == BOX, np.linalg.norm(s, axis=-1), s[:, 0])
        r = np.where(self.type == CYLINDER, np.hypot(s[:, 0], s[:, 1]), r)
        r = np.where(self.type == CAPSULE, s[:, 0] + s[:, 1], r)
        return r

    def validate(self, where: str = "geoms") -> None:
        """Raise SceneFormatError with the first of `problems(where)`."""
        problems = self.problems(where)
        if problems:
            raise SceneFormatError(problems[0])

    def problems(self, where: str = "geoms", index=None) -> list[str]:
        """Every problem of the arrays: shapes, finiteness, magnitudes, colours, types, sizes, quaternions,
        categories; one message per geom and check, naming `where[i]` and the field (`index[i]`: the number
        shown for geom i, e.g. its position in a file where some geoms did not parse)."""
        g = len(self)
        label = (lambda i: int(i)) if index is None else (lambda i: int(index[i]))
        for name, shape in (("pos", (g, 3)), ("quat", (g, 4)), ("size", (g, 3)), ("rgba", (g, 4)),
                            ("category", (g,)), ("type", (g,))):
            arr = getattr(self, name)
            if arr.shape != shape:
                return [f"{where}: field '{name}' has shape {arr.shape}, expected {shape}"]
        out: list[tuple[int, int, str]] = []          # (geom, check, message)

        def add(check, bad, message):
            for i in np.flatnonzero(bad):
                out.append((int(i), check, f"{where}[{label(i)}]: " + message(int(i))))

        finite = {name: np.isfinite(getattr(self, name)).reshape(g, -1).all(-1) if g else np.zeros(0, bool)
                  for name in ("pos", "quat", "size", "rgba", "category", "type")}
        for check, name in enumerate(("pos", "quat", "size", "rgba", "category", "type")):
            add(check, ~finite[name], lambda i, name=name: f"field '{name}' is not finite")
        ok = np.logical_and.reduce(list(finite.values())) if g else np.zeros(0, bool)
        for check, name in ((6, "pos"), (7, "size")):
            arr = getattr(self, name)
            add(check, ok & (np.abs(arr) > MAX_COORDINATE).any(-1),
                lambda i, arr=arr, name=name: f"field '{name}' = {arr[i].tolist()} exceeds {MAX_COORDINATE:g} m")
        add(8, ok & ((self.rgba < 0) | (self.rgba > 1)).any(-1),
            lambda i: f"field 'rgba' = {self.rgba[i].tolist()} must be in 0..1")
        known = np.isin(self.type, list(GEOM_NAMES))
        add(9, ok & ~known, lambda i: f"field 'type' = {self.type[i]} is not one of {sorted(GEOM_NAMES)}")
        need = np.where(self.type == BOX, 3, np.where(self.type == SPHERE, 1, 2))
        pos_sizes = self.size > 0
        sized = np.where(need == 3, pos_sizes.all(-1), np.where(need == 1, pos_sizes[:, 0], pos_sizes[:, :2].all(-1)))
        add(10, ok & known & ~sized, lambda i: f"field 'size' = {self.size[i].tolist()} must be positive "
                                               f"for a {GEOM_NAMES[int(self.type[i])]}")
        norms = np.linalg.norm(self.quat, axis=-1)
        add(11, ok & (np.abs(norms - 1) > 1e-3),
            lambda i: f"field 'quat' has norm {norms[i]:.4f}, expected a unit quaternion")
        add(12, ok & ((self.category < 0) | (self.category >= len(CATEGORIES))),
            lambda i: f"field 'category' = {self.category[i]} is out of range")
        return [m for _, _, m in sorted(out, key=lambda t: (t[1], t[0]))]   # check by check, as validate reports


@dataclasses.dataclass(frozen=True)
class Scene:
    """One map: its name, style, extent (xmin, ymin, xmax, ymax) in metres and its static geoms."""

    name: str
    style: str
    extent: tuple[float, float, float, float]
    geoms: Geoms
    source: str = "procedural"

    def validate(self, where: str | None = None) -> None:
        """Raise SceneFormatError with the first of `problems(where)`."""
        problems = self.problems(where)
        if problems:
            raise SceneFormatError(problems[0])

    def problems(self, where: str | None = None, index=None) -> list[str]:
        """Every problem of the extent and the geoms (`Geoms.problems`), one message each."""
        where = where or f"scene '{self.name}'"
        x0, y0, x1, y1 = self.extent
        out = []
        if max(abs(v) for v in self.extent) > MAX_COORDINATE:
            out.append(f"{where}: field 'extent' = {list(self.extent)} exceeds {MAX_COORDINATE:g} m")
        elif not (x1 > x0 and y1 > y0):
            out.append(f"{where}: field 'extent' = {list(self.extent)} must have xmax > xmin, ymax > ymin")
        return out + self.geoms.problems(f"{where}: geoms", index)

    def to_dict(self) -> dict:
        g = self.geoms
        geoms = []
        for i in range(len(g)):
            item = {
                "type": GEOM_NAMES[int(g.type[i])],
                "pos": _round(g.pos[i]),
                "size": _round(g.size[i]),
                "category": CATEGORIES[int(g.category[i])],
            }
            if not np.allclose(g.quat[i], (1, 0, 0, 0)):
                item["quat"] = _round(g.quat[i], 6)
            if not np.allclose(g.rgba[i], CATEGORY_RGBA[item["category"]]):
                item["rgba"] = _round(g.rgba[i], 3)
            geoms.append(item)
        return {"format": SCENE_FORMAT, "name": self.name, "style": self.style, "source": self.source,
                "extent": [float(v) for v in self.extent], "geoms": geoms}

    @staticmethod
    def from_dict(d: dict, where: str = "<scene>") -> "Scene":
        """The scene of a parsed file; SceneFormatError with its first problem (`parse_scene` has them all)."""
        scene, problems = parse_scene(d, where)
        if problems:
            raise SceneFormatError(problems[0])
        return scene


# the size numbers each geom type reads (MuJoCo's conventions); the rest must be 0 or left out
SIZE_FIELDS = {"sphere": ("radius",), "capsule": ("radius", "half-length"), "cylinder": ("radius", "half-height"),
               "box": ("half-x", "half-y", "half-z")}


def parse_geom(item, at: str) -> tuple[dict | None, list[str]]:
    """(one geom's columns, []) or (None, its problems) for a file's geom object; messages start with `at`."""
    if not isinstance(item, dict):
        return None, [f"{at}: must be an object"]
    problems = []
    t = item.get("type")
    if t not in GEOM_TYPES:
        problems.append(f"{at}: field 'type' = {t!r} is not one of {sorted(GEOM_TYPES)}")
    cat = item.get("category", "misc")
    if not isinstance(cat, str) or cat not in CATEGORIES or cat in RESERVED_CATEGORIES:
        allowed = [c for c in CATEGORIES if c not in RESERVED_CATEGORIES]
        reserved = " (reserved for an episode's objects)" if cat in RESERVED_CATEGORIES else ""
        problems.append(f"{at}: field 'category' = {cat!r}{reserved} is not one of {allowed}")
        cat = "misc"
    row = {"type": GEOM_TYPES.get(t, 0), "category": CATEGORIES.index(cat)}
    for key, n, default in (("pos", 3, None), ("size", 3, None), ("quat", 4, (1.0, 0, 0, 0)),
                            ("rgba", 4, CATEGORY_RGBA[cat])):
        v = item.get(key, default)
        if v is None:
            problems.append(f"{at}: missing field '{key}'")
            continue
        if key == "size" and isinstance(v, list) and 1 <= len(v) < 3:
            v = list(v) + [0.0] * (3 - len(v))
        if not (isinstance(v, (list, tuple)) and len(v) == n and all(_is_number(x) for x in v)):
            problems.append(f"{at}: field '{key}' must be a list of {n} numbers, got {v!r}"[:300])
            continue
        if key == "size" and t in GEOM_TYPES:
            used = SIZE_FIELDS[t]
            if any(float(x) != 0.0 for x in v[len(used):]):
                problems.append(f"{at}: field 'size' = {list(v)}: a {t} takes {len(used)} number"
                                f"{'s' if len(used) > 1 else ''} [{', '.join(used)}]; the rest would be ignored "
                                "(leave them out or make them 0)")
        row[key] = [float(x) for x in v]
    return (None, problems) if problems else (row, [])


def parse_scene(d, where: str = "<scene>") -> tuple["Scene | None", list[str]]:
    """(scene, problems) of a parsed scene file: every problem found, one message each, naming `where`, the
    geom and the field; the scene is None when a problem keeps it from being built or any problem is found."""
    if not isinstance(d, dict):
        return None, [f"{where}: top level must be a JSON object"]
    problems = []
    if d.get("format") != SCENE_FORMAT:
        problems.append(f"{where}: field 'format' = {d.get('format')!r}, expected {SCENE_FORMAT!r}")
    problems += [f"{where}: missing field '{key}'" for key in ("name", "style", "extent", "geoms") if key not in d]
    extent = d.get("extent")
    if "extent" in d and not (isinstance(extent, list) and len(extent) == 4 and all(_is_number(v) for v in extent)):
        problems.append(f"{where}: field 'extent' must be a list of 4 numbers [xmin, ymin, xmax, ymax]")
        extent = None
    items = d.get("geoms")
    if "geoms" in d and not isinstance(items, list):
        problems.append(f"{where}: field 'geoms' must be a list")
    items = items if isinstance(items, list) else []
    rows, index = [], []
    for i, item in enumerate(items):
        row, bad = parse_geom(item, f"{where}: geoms[{i}]")
        problems += bad
        if row is not None:
            rows.append(row)
            index.append(i)
    cols = {k: [r[k] for r in rows] for k in ("type", "pos", "quat", "size", "rgba", "category")}
    geoms = Geoms.from_rows(**cols)
    if problems and extent is None:
        return None, problems
    scene = Scene(name=str(d.get("name")), style=str(d.get("style")),
                  extent=tuple(float(v) for v in extent or (0.0, 0.0, 1.0, 1.0)), geoms=geoms,
                  source=str(d.get("source", "procedural")))
    problems += scene.problems(where, index)
    return (None if problems else scene), problems


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _round(a, nd: int = 4) -> list:
    return [round(float(x), nd) for x in a]


def save_scene(scene: Scene, path: str | os.PathLike) -> None:
    """Write a scene file atomically (`ttsjax.world.files.atomic_write`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    files.atomic_write_text(path, json.dumps(scene.to_dict(), separators=(",", ":")))


def load_scene(path: str | os.PathLike) -> Scene:
    """Read and validate a scene file; a malformed file raises `SceneFormatError` naming file and field."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise SceneFormatError(f"{path}: no such scene file") from None
    except json.JSONDecodeError as e:
        raise SceneFormatError(f"{path}: not valid JSON ({e})") from None
    return Scene.from_dict(d, where=str(path))


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices."""
    q = np.asarray(quat, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def yaw_quat(yaw) -> np.ndarray:
    """(...,) yaw angles (radians, about +z) -> (..., 4) quaternions."""
    yaw = np.asarray(yaw, float)
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], -1)


def geoms_to_mjcf_xml(geoms: Geoms, prefix: str = "g") -> str:
    """MJCF `<geom>` lines for the worldbody. Obstacles collide with the UAV (contype/conaffinity 1)."""
    lines = []
    for i in range(len(geoms)):
        t = GEOM_NAMES[int(geoms.type[i])]
        n = {"sphere": 1, "capsule": 2, "cylinder": 2, "box": 3}[t]
        size = " ".join(f"{v:.9g}" for v in geoms.size[i][:n])
        pos = " ".join(f"{v:.9g}" for v in geoms.pos[i])
        quat = " ".join(f"{v:.9g}" for v in geoms.quat[i])
        rgba = " ".join(f"{v:.4g}" for v in geoms.rgba[i])
        cat = CATEGORIES[int(geoms.category[i])]
        lines.append(f'    <geom name="{prefix}{i}_{cat}" type="{t}" size="{size}" pos="{pos}" quat="{quat}" '
                     f'rgba="{rgba}" group="1"/>')
    return "\n".join(lines)


def scene_to_mjcf(scene: Scene, extra: Geoms | None = None, uav_xml: str = "", ground_size: float | None = None,
                  model_name: str | None = None) -> str:
    """A complete MJCF document: ground plane, the scene's geoms, optional extra geoms (episode objects)
    and an optional UAV body (`uav_xml`, a `<body>` element placed in the worldbody)."""
    x0, y0, x1, y1 = scene.extent
    half = ground_size or 0.5 * max(x1 - x0, y1 - y0) + 50.0
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    body = geoms_to_mjcf_xml(scene.geoms, "g")
    if extra is not None and len(extra):
        body += "\n" + geoms_to_mjcf_xml(extra, "o")
    return f"""<mujoco model="{model_name or scene.name}">
  <compiler angle="radian"/>
  <option timestep="0.01" gravity="0 0 -9.81"/>
  <visual><global offwidth="1024" offheight="1024"/><map zfar="2000"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="512" height="512"
             rgb1="0.32 0.34 0.3" rgb2="0.3 0.32 0.28"/>
    <material name="ground" texture="grid" texrepeat="200 200"/>
  </asset>
  <worldbody>
    <light directional="true" pos="0 0 500" dir="0.3 0.2 -1" diffuse="0.8 0.8 0.8"/>
    <geom name="ground" type="plane" size="{half:.6g} {half:.6g} 1" pos="{cx:.6g} {cy:.6g} 0" material="ground"
          group="0"/>
{body}
{uav_xml}
  </worldbody>
</mujoco>
"""
