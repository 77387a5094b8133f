"""Tolerant parsing of a server's response and of the waypoint in each reply, with counted failures.

Three layers, none of which raises on any input but the one documented error:
  - `read_body(bytes) -> dict`: the HTTP body as a JSON object with a `choices` list, else `MalformedResponse`
    (the client turns it into a counted `request_failed` call). Non-UTF-8 bytes are replaced, not fatal.
  - `response_texts(response) -> list[str]` and `parse_usage(usage) -> Usage`: the reply texts of the choices
    ("" where a choice has no text content) and the validated token counts (`USAGE_STATUSES`).
  - `parse_waypoint(text) -> ParseResult`: the waypoint of one reply text.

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
# Per HTTP response: "ok" (both counts valid), "missing" (no usage object or neither count: the response
# counts 0 tokens), "malformed" (a count that is not an integer in [0, USAGE_MAX], or usage not an object:
# the response counts 0 tokens rather than a made-up number).
USAGE_STATUSES = ("ok", "missing", "malformed")
# Tokens of one count in one response at most. Above any model's context window, yet so small that the
# evaluator's per-decision int32 sums (at most Par x Ser responses of 2 counts) cannot wrap while Par x Ser < 64.
USAGE_MAX = 2 ** 24
_NEST = 3  # how deep _from_obj looks for {x, y, z} (a reply nests it one level, e.g. {"waypoint": {...}})

_NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?|[-+]?(?:nan|inf(?:inity)?)"
_LIST = re.compile(rf"[\[(]\s*({_NUM})\s*,\s*({_NUM})\s*,\s*({_NUM})\s*[\])]", re.IGNORECASE)
_KV = {k: re.compile(rf"(?<![A-Za-z_]){k}\s*[\"']?\s*(?:=|:)\s*({_NUM})", re.IGNORECASE) for k in "xyz"}


@dataclasses.dataclass(frozen=True)
class ParseResult:
    """`xyz` (x, y, z) floats or None; `reason` one of REASONS."""

    xyz: tuple | None
    reason: str


class MalformedResponse(ValueError):
    """A 200 response whose body is not a JSON object with a `choices` list."""


@dataclasses.dataclass(frozen=True)
class Usage:
    """Validated token counts of one HTTP response: `prompt`, `completion` (ints in [0, USAGE_MAX], 0 unless
    status is "ok"); `status` one of USAGE_STATUSES; `problem` says what was wrong ("" when ok)."""

    prompt: int
    completion: int
    status: str
    problem: str = ""

    @property
    def total(self) -> int:
        return self.prompt + self.completion


def _count(value) -> int | None:
    """A token count as an int in [0, USAGE_MAX] (integral floats such as 100.0 accepted), else None."""
    if isinstance(value, bool):  # JSON true is not a count
        return None
    if isinstance(value, float):
        if not math.isfinite(value) or not value.is_integer():
            return None
        value = int(value)
    if isinstance(value, int) and 0 <= value <= USAGE_MAX:
        return value
    return None


def _show(value) -> str:
    if isinstance(value, int) and abs(value) > 10 ** 18:  # repr of a huge int may exceed Python's digit limit
        return f"<an integer of {value.bit_length()} bits>"
    return repr(value)[:40]


def parse_usage(usage) -> Usage:
    """The `usage` member of a response (any JSON value, or None when absent) as validated counts."""
    if usage is None or usage == {}:
        return Usage(0, 0, "missing", "no usage")
    if not isinstance(usage, dict):
        return Usage(0, 0, "malformed", f"usage is a {type(usage).__name__}, not an object")
    raw = (usage.get("prompt_tokens"), usage.get("completion_tokens"))
    if raw == (None, None):
        return Usage(0, 0, "missing", "usage has no prompt_tokens / completion_tokens")
    p, c = (_count(v) for v in raw)
    if p is None or c is None:
        return Usage(0, 0, "malformed", f"prompt_tokens={_show(raw[0])}, completion_tokens={_show(raw[1])}: "
                                        f"counts must be integers in [0, {USAGE_MAX}]")
    return Usage(p, c, "ok")


def read_body(body) -> dict:
    """A 200 response's body (bytes or str) as a dict with a `choices` list; else `MalformedResponse`."""
    text = body.decode("utf-8", "replace") if isinstance(body, (bytes, bytearray)) else str(body)
    try:
        out = json.loads(text)
    except (ValueError, RecursionError) as e:  # JSONDecodeError is a ValueError; RecursionError: deep nesting
        raise MalformedResponse(f"response is not JSON ({type(e).__name__}): {text[:200]}") from None
    if not isinstance(out, dict) or not isinstance(out.get("choices"), list):
        raise MalformedResponse(f"response has no 'choices' list: {text[:200]}")
    return out


def _content_text(content) -> str:
    if isinstance(content, str):
        return content
    if isinstance(content, list):  # content parts: [{"type": "text", "text": ...}, ...]
        return "".join(p["text"] for p in content
                       if isinstance(p, dict) and p.get("type") == "text" and isinstance(p.get("text"), str))
    return ""


def response_texts(response: dict) -> list:
    """One text per entry of `response["choices"]` (its message content; "" when it has none)."""
    texts = []
    for ch in response.get("choices") or []:
        msg = ch.get("message") if isinstance(ch, dict) else None
        texts.append(_content_text(msg.get("content")) if isinstance(msg, dict) else "")
    return texts


def _from_obj(obj):
    """The waypoint in a decoded JSON value: an object with x, y, z keys at any depth first (so a 3-number list
    elsewhere in the reply, e.g. {"why": [0, 0, 0], "waypoint": {...}}, does not hide it), else the first
    3-element list, depth first."""
    keyed = _keyed(obj, 0)
    return keyed if keyed is not None else _triple(obj, 0)


def _keyed(obj, depth: int):
    if depth > _NEST or not isinstance(obj, dict):
        return None
    low = {str(k).lower(): v for k, v in obj.items()}
    if all(k in low for k in "xyz"):
        return low["x"], low["y"], low["z"]
    for v in obj.values():
        got = _keyed(v, depth + 1)
        if got is not None:
            return got
    return None


def _triple(obj, depth: int):
    if depth > _NEST:
        return None
    if isinstance(obj, list) and len(obj) == 3 and all(isinstance(v, (int, float, str)) for v in obj):
        return tuple(obj)
    if isinstance(obj, dict):
        for v in obj.values():
            got = _triple(v, depth + 1)
            if got is not None:
                return got
    return None


_DECODER = json.JSONDecoder()


def _embedded_objects(text: str):
    """JSON objects embedded in text, left to right: one decoded at each "{" not inside an earlier one (so an
    unbalanced brace in the prose before it does not hide it)."""
    i = text.find("{")
    while i >= 0:
        try:
            obj, end = _DECODER.raw_decode(text, i)
        except (ValueError, RecursionError):
            i = text.find("{", i + 1)
            continue
        yield obj
        i = text.find("{", end)


def _candidates(text: str):
    try:
        yield _from_obj(json.loads(text))
    except (ValueError, RecursionError):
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
        except OverflowError:  # an integer beyond float range
            bad = bad or "out_of_range"
            continue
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
