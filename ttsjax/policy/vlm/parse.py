"""Tolerant parsing of a waypoint reply, with counted failures.

A reply is read as the body-frame waypoint (x forward, y right, z up, metres, relative to the UAV), trying in
order: the whole reply as JSON (`{"x":..,"y":..,"z":..}`, also nested one level, e.g. `{"waypoint": {...}}`,
or `{"waypoint": [x, y, z]}`); the first JSON object embedded in the text (code fences included) that has
x, y, z; a `[x, y, z]` / `(x, y, z)` list of three numbers; `x=.. y=.. z=..` / `x: ..` patterns.
A waypoint is rejected when a coordinate is not finite or |v| > `cap` (50 m: a decision flies ~5-15 m).

Reasons (the counters' keys): "ok"; "empty" (no text, e.g. a failed request); "no_waypoint" (nothing
parsable); "non_finite"; "out_of_range"; "request_failed" (set by the proposer for calls that failed after
their retries). Every reason but "ok" gets the caller's fallback: hover (the current position) in the first
pass, the plan under review in refinement.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import threading

CAP = 50.0
REASONS = ("ok", "empty", "no_waypoint", "non_finite", "out_of_range", "request_failed")

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?(?:nan|inf(?:inity)?)"
_LIST = re.compile(rf"[\[(]\s*({_NUM})\s*,\s*({_NUM})\s*,\s*({_NUM})\s*[\])]", re.IGNORECASE)
_KV = {k: re.compile(rf"(?<![A-Za-z_]){k}\s*[\"']?\s*(?:=|:)\s*({_NUM})", re.IGNORECASE) for k in "xyz"}


@dataclasses.dataclass(frozen=True)
class ParseResult:
    """`xyz` (x, y, z) floats or None; `reason` one of REASONS."""

    xyz: tuple | None
    reason: str


def _from_obj(obj):
    if isinstance(obj, dict):
        low = {str(k).lower(): v for k, v in obj.items()}
        if all(k in low for k in "xyz"):
            return low["x"], low["y"], low["z"]
        for v in obj.values():
            got = _from_obj(v) if isinstance(v, (dict, list)) else None
            if got is not None:
                return got
    if isinstance(obj, list) and len(obj) == 3 and all(isinstance(v, (int, float, str)) for v in obj):
        return tuple(obj)
    return None


def _embedded_objects(text: str):
    """JSON objects embedded in text (balanced braces, outermost first)."""
    depth, start = 0, None
    for i, ch in enumerate(text):
        if ch == "{":
            if depth == 0:
                start = i
            depth += 1
        elif ch == "}" and depth:
            depth -= 1
            if depth == 0:
                try:
                    yield json.loads(text[start:i + 1])
                except (json.JSONDecodeError, ValueError):
                    continue


def _candidates(text: str):
    try:
        yield _from_obj(json.loads(text))
    except (json.JSONDecodeError, ValueError):
        pass
    for obj in _embedded_objects(text):
        yield _from_obj(obj)
    m = _LIST.search(text)
    if m:
        yield m.groups()
    found = [p.search(text) for p in _KV.values()]
    if all(found):
        yield tuple(f.group(1) for f in found)


def parse_waypoint(text, cap: float = CAP) -> ParseResult:
    """The body-frame waypoint in `text`, or None with the reason."""
    if not isinstance(text, str) or not text.strip():
        return ParseResult(None, "empty")
    bad = None
    for got in _candidates(text.strip()):
        if got is None:
            continue
        try:
            xyz = tuple(float(v) for v in got)
        except (TypeError, ValueError):
            continue
        if not all(math.isfinite(v) for v in xyz):
            bad = bad or "non_finite"
            continue
        if max(abs(v) for v in xyz) > cap:
            bad = bad or "out_of_range"
            continue
        return ParseResult(xyz, "ok")
    return ParseResult(None, bad or "no_waypoint")


class Counters:
    """Thread-safe counts of parse outcomes per reason (and per phase: "propose" / "refine")."""

    def __init__(self):
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}

    def add(self, reason: str, phase: str = "propose") -> None:
        with self._lock:
            for key in (reason, f"{phase}.{reason}"):
                self.counts[key] = self.counts.get(key, 0) + 1

    def failures(self) -> int:
        return sum(v for k, v in self.counts.items() if "." not in k and k != "ok")

    def as_dict(self) -> dict:
        with self._lock:
            return dict(sorted(self.counts.items()))
