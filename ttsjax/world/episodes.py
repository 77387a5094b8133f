"""Episodes: one navigation task each (map, start pose, target, distractors, instruction, reference path),
the benchmark split registry, validation and the file format (`docs/formats.md`, "Episode files").

Splits mirror the baseline benchmark: `ts` (seen maps, seen objects), `uo` (seen maps, unseen target types),
`um` (unseen maps, seen objects), small `ci_*` subsets of those, and `train` (seen maps and objects, its own
ids and seed). Their generation is `ttsjax.world.splits`.
"""

from __future__ import annotations

import dataclasses
import functools
import gzip
import io
import json
import math
from pathlib import Path

import numpy as np

from ttsjax.world import files, objects, planner
from ttsjax.world import maps as maps_lib
from ttsjax.world import scene as sc
from ttsjax.world.paths import SCENES_DIR

EPISODE_FORMAT = "ttsjax.episode/1"
EPISODES_DIR = SCENES_DIR / "episodes"      # the committed splits (your own files: `load_episodes(path)`)
EASY_MAX_LENGTH = 250.0  # metres; easy iff reference_length <= this (the baseline's split)
STOP_RANGE = 18.0  # metres; the baseline's stop detector fires below this depth to the target
# distractors of one episode at most: the evaluator's static object slots (`EvalConfig.max_distractors`); a
# fifth would be dropped from the flight without a word, so a file holding one is refused
MAX_DISTRACTORS = 4

INSTRUCTION_TEMPLATE = (
    "There is a target in the {orientation} of uav. "
    "Using your front as the x-axis and your right as the y-axis, "
    "The target is at a yaw angle of {angle} degrees from you. "
    "{description} Please control the drone and find the target."
)


class EpisodeFormatError(sc.SceneFormatError):
    """An episode file or record is malformed; the message names file, line/episode, field and problem."""


HOW_TO_RUN_A_FILE = ("to run episodes of your own, pass their file (--episodes FILE.jsonl[.gz], with --maps "
                     "DIR_OR_FILE for maps of your own; docs/formats.md, 'Bring your own world')")


class UnknownSplitError(sc.SceneFormatError, KeyError):
    """A split name that is not a built-in split (a user error: the message lists the valid names and says how
    to run a file of your own). A KeyError too, as `load_split` raised before."""

    __str__ = ValueError.__str__


# split names a file may not use: "all" is the metrics' overall group, and "/" joins a split and a difficulty
RESERVED_SPLIT_NAMES = ("all",)


@dataclasses.dataclass(frozen=True)
class ObjectInstance:
    """An object placed in a map: catalogue type, centre of its base on the ground `pos` (3,), yaw (rad)."""

    type: str
    pos: np.ndarray
    yaw: float

    def geoms(self, role: str) -> sc.Geoms:
        return objects.object_geoms(self.type, self.pos, self.yaw, role=role)

    def to_dict(self) -> dict:
        return {"type": self.type, "pos": _r(self.pos), "yaw": round(float(self.yaw), 4)}


@dataclasses.dataclass(frozen=True)
class Episode:
    """One episode (host-side).

    Attributes:
      episode_id: unique id, e.g. "ts-00012".
      split: the split it belongs to.
      scene: map name (`maps.load_map`).
      start_pos: (3,) start position, metres (in the air).
      start_yaw: start heading, radians about +z from +x.
      target: the target object.
      distractors: look-alike objects near the target.
      instruction: the natural-language instruction (the baseline's template).
      reference_path: (P, 3) polyline from start_pos to near the target, metres.
      reference_length: its length, metres.
      difficulty: "easy" iff reference_length <= 250 m, else "hard".
      source: the file it was read from (None if built in memory); not part of the record.
      map_file: the scene file of its map when that is not the committed map of the name (an episode read
        with `load_episodes(path, maps=...)`; `maps.episode_map`); not part of the record.
    """

    episode_id: str
    split: str
    scene: str
    start_pos: np.ndarray
    start_yaw: float
    target: ObjectInstance
    distractors: tuple[ObjectInstance, ...]
    instruction: str
    reference_path: np.ndarray
    reference_length: float
    difficulty: str
    source: str | None = dataclasses.field(default=None, compare=False, repr=False)
    map_file: str | None = dataclasses.field(default=None, compare=False, repr=False)

    @property
    def target_position(self) -> np.ndarray:
        """(3,) centre of the target object (what the metrics measure to)."""
        return objects.object_centre(self.target.type, self.target.pos)

    def object_geoms(self) -> sc.Geoms:
        """Target and distractor geoms, categories "target" and "distractor"."""
        return sc.Geoms.concatenate(
            [self.target.geoms("target")] + [d.geoms("distractor") for d in self.distractors]
        )

    def to_dict(self) -> dict:
        return {
            "format": EPISODE_FORMAT,
            "episode_id": self.episode_id,
            "split": self.split,
            "scene": self.scene,
            "start_pos": _r(self.start_pos),
            "start_yaw": round(float(self.start_yaw), 4),
            "target": self.target.to_dict(),
            "distractors": [d.to_dict() for d in self.distractors],
            "instruction": self.instruction,
            "reference_path": [_r(p) for p in self.reference_path],
            "reference_length": round(float(self.reference_length), 2),
            "difficulty": self.difficulty,
        }

    def validate(self, where: str | None = None, known_scenes=None) -> None:
        """Raise EpisodeFormatError naming the field and the problem."""
        where = where or f"episode {self.episode_id!r}"

        def fail(field, problem):
            raise EpisodeFormatError(f"{where}: field '{field}' {problem}")

        for name in ("episode_id", "split", "scene", "instruction"):
            v = getattr(self, name)
            if not (isinstance(v, str) and v):
                fail(name, f"must be a non-empty string, got {v!r}")
        if self.split in RESERVED_SPLIT_NAMES or "/" in self.split:
            fail("split", f"= {self.split!r} is reserved (metrics group episodes by split: 'all' is every "
                 "episode, '/' joins a split and a difficulty)")
        if known_scenes is not None and self.scene not in known_scenes:
            fail("scene", f"= {self.scene!r} is not a known map; known: {sorted(known_scenes)}; "
                 f"{maps_lib.HOW_TO_ADD}")
        _check_vec(fail, "start_pos", self.start_pos, 3)
        if not math.isfinite(self.start_yaw):
            fail("start_yaw", "is not finite")
        if len(self.distractors) > MAX_DISTRACTORS:
            fail("distractors", f"has {len(self.distractors)} objects; at most {MAX_DISTRACTORS}")
        for name, obj in [("target", self.target)] + [
            (f"distractors[{i}]", d) for i, d in enumerate(self.distractors)
        ]:
            if obj.type not in objects.CATALOGUE:
                fail(
                    f"{name}.type",
                    f"= {obj.type!r} is not an object type; valid: {sorted(objects.CATALOGUE)}",
                )
            _check_vec(fail, f"{name}.pos", obj.pos, 3)
            if not math.isfinite(obj.yaw):
                fail(f"{name}.yaw", "is not finite")
        path = np.asarray(self.reference_path)
        if path.ndim != 2 or path.shape[0] < 2 or path.shape[1] != 3:
            fail("reference_path", f"has shape {path.shape}, expected (P >= 2, 3)")
        if not np.all(np.isfinite(path)):
            fail("reference_path", "is not finite")
        if np.linalg.norm(path[0] - self.start_pos) > 0.05:
            fail("reference_path", f"starts at {path[0].tolist()}, not at start_pos {list(self.start_pos)}")
        length = planner.path_length(path)
        if not (
            math.isfinite(self.reference_length)
            and abs(self.reference_length - length) <= 0.05 + 1e-4 * length
        ):
            fail(
                "reference_length", f"= {self.reference_length} does not match the path's length {length:.2f}"
            )
        expected = difficulty_of(self.reference_length)
        if self.difficulty != expected:
            fail(
                "difficulty",
                f"= {self.difficulty!r} is inconsistent with reference_length "
                f"{self.reference_length:.2f} m (expected {expected!r}; easy iff <= {EASY_MAX_LENGTH} m)",
            )


def _r(v, nd: int = 2) -> list:
    return [round(float(x), nd) + 0.0 for x in np.asarray(v).reshape(-1)]


def _check_vec(fail, name, v, n):
    a = np.asarray(v)
    if a.shape != (n,):
        fail(name, f"has shape {a.shape}, expected ({n},)")
    if not np.all(np.isfinite(a)):
        fail(name, "is not finite")


def difficulty_of(reference_length: float) -> str:
    return "easy" if reference_length <= EASY_MAX_LENGTH else "hard"


# --------------------------------------------------------------------------------------------------------
# Instruction


def instruction_bearing(start_pos, start_yaw: float, end_pos) -> tuple[str, float]:
    """(orientation words, yaw angle in degrees) of `end_pos` seen from the start pose, in the UAV's body
    frame (x forward, y right): a point to the right has a positive angle. As in the baseline, a side
    word is used when its body-axis component exceeds 0.4 of the 3-D distance ("right front", "left")."""
    d = np.asarray(end_pos, float) - np.asarray(start_pos, float)
    c, s = math.cos(start_yaw), math.sin(start_yaw)
    fwd, right = d[0] * c + d[1] * s, d[0] * s - d[1] * c
    angle = math.degrees(math.atan2(right, fwd))
    norm = float(np.linalg.norm(d))
    side = "right" if right > 0.4 * norm else "left" if right < -0.4 * norm else ""
    ahead = "front" if fwd > 0.4 * norm else "back" if fwd < -0.4 * norm else ""
    words = " ".join(w for w in (side, ahead) if w)
    if not words:  # nearly vertical displacement: the baseline leaves this empty; name the larger component
        words = (
            ("right" if right > 0 else "left") if abs(right) >= abs(fwd) else ("front" if fwd > 0 else "back")
        )
    return words, angle


def object_sentence(type_name: str) -> str:
    desc = objects.get_type(type_name).description
    article = "an" if desc[:1].lower() in "aeiou" else "a"
    return f"The target is {article} {desc}."


def make_instruction(start_pos, start_yaw: float, end_pos, target_type: str) -> str:
    words, angle = instruction_bearing(start_pos, start_yaw, end_pos)
    return INSTRUCTION_TEMPLATE.format(
        orientation=words, angle=f"{float(round(angle)) + 0.0:.1f}", description=object_sentence(target_type)
    )


def episode_bearing(episode: Episode) -> float:
    """The instruction's yaw angle (degrees) for an episode: start pose -> end of the reference path."""
    return instruction_bearing(episode.start_pos, episode.start_yaw, episode.reference_path[-1])[1]


# --------------------------------------------------------------------------------------------------------
# File format


def episode_from_dict(d: dict, where: str = "<episode>", known_scenes=None) -> Episode:
    def fail(field, problem):
        raise EpisodeFormatError(f"{where}: field '{field}' {problem}")

    if not isinstance(d, dict):
        raise EpisodeFormatError(f"{where}: must be a JSON object")
    if "episode_id" in d:
        where = f"{where} (episode {d['episode_id']!r})"
    if d.get("format", EPISODE_FORMAT) != EPISODE_FORMAT:
        fail("format", f"= {d.get('format')!r}, expected {EPISODE_FORMAT!r}")
    for key in (
        "episode_id",
        "split",
        "scene",
        "start_pos",
        "start_yaw",
        "target",
        "distractors",
        "instruction",
        "reference_path",
        "reference_length",
        "difficulty",
    ):
        if key not in d:
            raise EpisodeFormatError(f"{where}: missing field '{key}'")

    def number(field, v):
        if not (isinstance(v, (int, float)) and not isinstance(v, bool)):
            fail(field, f"must be a number, got {v!r}")
        if not math.isfinite(v):
            fail(field, "is not finite")
        return float(v)

    def vec(field, v, n):
        if not (isinstance(v, list) and len(v) == n):
            fail(field, f"must be a list of {n} numbers, got {v!r}"[:200])
        return np.array([number(field, x) for x in v])

    def obj(field, v):
        if not isinstance(v, dict):
            fail(field, "must be an object {type, pos, yaw}")
        for k in ("type", "pos", "yaw"):
            if k not in v:
                raise EpisodeFormatError(f"{where}: missing field '{field}.{k}'")
        if v["type"] not in objects.CATALOGUE:
            fail(
                f"{field}.type", f"= {v['type']!r} is not an object type; valid: {sorted(objects.CATALOGUE)}"
            )
        return ObjectInstance(
            type=v["type"], pos=vec(f"{field}.pos", v["pos"], 3), yaw=number(f"{field}.yaw", v["yaw"])
        )

    if not isinstance(d["distractors"], list):
        fail("distractors", "must be a list")
    path = d["reference_path"]
    if not (isinstance(path, list) and len(path) >= 2):
        fail("reference_path", "must be a list of at least 2 points [x, y, z]")
    ep = Episode(
        episode_id=d["episode_id"],
        split=d["split"],
        scene=d["scene"],
        start_pos=vec("start_pos", d["start_pos"], 3),
        start_yaw=number("start_yaw", d["start_yaw"]),
        target=obj("target", d["target"]),
        distractors=tuple(obj(f"distractors[{i}]", v) for i, v in enumerate(d["distractors"])),
        instruction=d["instruction"],
        reference_path=np.stack([vec(f"reference_path[{i}]", p, 3) for i, p in enumerate(path)]),
        reference_length=number("reference_length", d["reference_length"]),
        difficulty=d["difficulty"],
    )
    ep.validate(where, known_scenes=known_scenes)
    return ep


def read_lines(path) -> list[tuple[int, str]]:
    """(line number, text) of the non-blank lines of an episode file (gzip or plain UTF-8)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise EpisodeFormatError(f"{path}: no such episode file") from None
    except IsADirectoryError:
        raise EpisodeFormatError(f"{path}: is a folder, not an episode file") from None
    try:
        text = (gzip.decompress(raw) if raw[:2] == b"\x1f\x8b" else raw).decode("utf-8")
    except (OSError, EOFError, UnicodeDecodeError) as e:
        raise EpisodeFormatError(f"{path}: cannot be read as gzip/UTF-8 text ({e})") from None
    return [(n, line) for n, line in enumerate(text.splitlines(), start=1) if line.strip()]


def load_episodes(path, check_scenes: bool = True, maps: maps_lib.MapSource | None = None) -> list[Episode]:
    """Read an episode file (`.jsonl.gz` or `.jsonl`, one JSON object per line) and validate every record.

    With `check_scenes`, each episode's scene must be a committed map or one of `maps` (a
    `maps.open_maps(...)` source); an episode whose map comes from `maps` keeps that map's file
    (`Episode.map_file`). Each episode keeps the file it was read from (`Episode.source`)."""
    path = Path(path)
    known = set(maps_lib.combined(maps).names()) if check_scenes else None
    episodes, seen = [], {}
    source = str(path.resolve())
    for n, line in read_lines(path):
        where = f"{path}: line {n}"
        try:
            d = json.loads(line)
        except json.JSONDecodeError as e:
            raise EpisodeFormatError(f"{where}: not valid JSON ({e})") from None
        ep = episode_from_dict(d, where, known_scenes=known)
        if ep.episode_id in seen:
            raise EpisodeFormatError(
                f"{where}: field 'episode_id' = {ep.episode_id!r} repeats line {seen[ep.episode_id]}"
            )
        seen[ep.episode_id] = n
        map_file = str(maps.path(ep.scene)) if maps is not None and ep.scene in maps else None
        episodes.append(dataclasses.replace(ep, source=source, map_file=map_file))
    if not episodes:
        raise EpisodeFormatError(f"{path}: holds no episodes")
    return episodes


def save_episodes(path, episodes) -> None:
    """Write episodes as gzip JSON lines, atomically and byte-reproducibly (no timestamp in the header)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = "".join(json.dumps(e.to_dict(), separators=(",", ":")) + "\n" for e in episodes).encode("utf-8")
    buf = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=buf, mtime=0, compresslevel=9) as f:
        f.write(body)
    files.atomic_write_bytes(path, buf.getvalue())


def split_path(name: str) -> Path:
    return EPISODES_DIR / f"{name}.jsonl.gz"


@functools.lru_cache(maxsize=None)
def _load_split_cached(path: Path) -> tuple[Episode, ...]:
    # keyed by the file, not the split name: pointing EPISODES_DIR elsewhere reads the other files
    return tuple(load_episodes(path))


def load_split(name: str) -> list[Episode]:
    """The committed episodes of split `name` (cached). Unknown names raise UnknownSplitError (a KeyError)
    listing the valid ones."""
    if name not in SPLITS:
        raise unknown_split(name)
    return list(_load_split_cached(split_path(name)))


def unknown_split(name: str, aliases=()) -> UnknownSplitError:
    return UnknownSplitError(f"unknown split {name!r}; valid splits: {', '.join(list(SPLITS) + list(aliases))}; "
                             f"{HOW_TO_RUN_A_FILE}")


# --------------------------------------------------------------------------------------------------------
# The split registry (generation: `ttsjax.world.splits`)


@dataclasses.dataclass(frozen=True)
class SplitSpec:
    """How a split is drawn: its size, map role ("seen"/"unseen"), target object split and default seed.
    A CI split (`parent` set) takes `size` episodes of its parent, half easy and half hard."""

    size: int
    maps: str = "seen"
    targets: str = "seen"
    seed: int = 0
    parent: str | None = None


SPLITS: dict[str, SplitSpec] = {
    "ts": SplitSpec(1418, "seen", "seen", seed=1418),
    "uo": SplitSpec(629, "seen", "unseen", seed=629),
    "um": SplitSpec(958, "unseen", "seen", seed=958),
    "train": SplitSpec(2000, "seen", "seen", seed=2000),
    "ci_ts": SplitSpec(8, parent="ts"),
    "ci_uo": SplitSpec(8, parent="uo"),
    "ci_um": SplitSpec(8, parent="um"),
}
