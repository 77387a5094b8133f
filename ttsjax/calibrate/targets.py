"""Calibration targets: the TOML file `ttsjax calibrate --targets` reads (docs/calibrate.md), its validation and
the tolerance each target is met within.

    format = "ttsjax.targets/1"
    name = "paper_single_pass"            # optional: name, description, floor (default 2.0)
    floor = 2.0                           # a target is met within max(its interval's half-width, floor)
    [fit]                                 # the row the fit simulates (the surrogate, `ttsjax calibrate`'s run)
    label = "TravelUAV (Par 1, Ser 1)"
    [fit.ts]                              # a split (`ttsjax.world.episodes.SPLITS`)
    n = 1418                              # optional: the split size the interval was derived at (a note)
    SR = { value = 22.94, interval = [20.83, 25.20], weight = 1.0 }   # a metric (`metrics.METRICS`)
    [check.random]                        # optional rows checked, not fitted: another proposer
    proposer = "random"                   # and optionally assistant = "none"
    [check.random.ts]
    SR = { value = 0.14, interval = [0.04, 0.51] }

Every target needs a finite value and an interval [lo, hi] with lo <= value <= hi (the paper gives none: the
default file derives them, `wilson_interval`, `ne_interval`); weight (default 1) is finite and >= 0. An unknown
split, metric, key or section, a NaN, a missing interval, ... are `TargetsError`s (a user error: one
`ttsjax: error: ...` line naming what is wrong), found before anything runs.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from ttsjax.evaluation.knobs import join_problems
from ttsjax.evaluation.options import SettingsError

try:
    import tomllib
except ImportError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

TARGETS_FORMAT = "ttsjax.targets/1"
DEFAULT_TARGETS = Path(__file__).resolve().parent / "data" / "paper_single_pass.toml"
DEFAULT_FLOOR = 2.0     # points for the rates, metres for NE
TOP_KEYS = ("format", "name", "description", "floor", "fit", "check")
ROW_KEYS = ("label",)                      # besides the split tables, in [fit]
CHECK_KEYS = ("label", "proposer", "assistant")
SPLIT_KEYS = ("n",)                        # besides the metrics, in a split table
ENTRY_KEYS = ("value", "interval", "weight", "note")
Z95 = 1.959963984540054


class TargetsError(SettingsError):
    """A targets file that cannot be used (unreadable, unknown split or metric, a NaN, a missing interval)."""


@dataclasses.dataclass(frozen=True)
class Target:
    """One target: `metric` on `split` is `value`, with interval [lo, hi], in the metric's unit."""

    row: str            # "fit", or the check's name
    split: str
    metric: str
    value: float
    lo: float
    hi: float
    weight: float = 1.0
    floor: float = DEFAULT_FLOOR

    @property
    def key(self) -> str:
        return f"{self.row}/{self.split}/{self.metric}"

    @property
    def tolerance(self) -> tuple[float, float]:
        """(below, above): how far under / over the value a simulated one may lie and still meet the target."""
        return max(self.value - self.lo, self.floor), max(self.hi - self.value, self.floor)

    def residual(self, simulated: float | None) -> float:
        """(simulated - value) / the tolerance on that side: |r| <= 1 is met. NaN where nothing was simulated."""
        if simulated is None or not math.isfinite(simulated):
            return math.nan
        below, above = self.tolerance
        d = simulated - self.value
        return d / (above if d > 0 else below)

    def met(self, simulated: float | None) -> bool:
        r = self.residual(simulated)
        return bool(math.isfinite(r) and abs(r) <= 1.0)


@dataclasses.dataclass(frozen=True)
class Check:
    """A row checked after the fit with another proposer (settings of a `ttsjax run`)."""

    name: str
    label: str
    proposer: str
    assistant: str | None
    targets: tuple[Target, ...]


@dataclasses.dataclass(frozen=True)
class Targets:
    name: str
    description: str
    floor: float
    label: str
    targets: tuple[Target, ...]     # the fitted row's
    checks: tuple[Check, ...]
    path: str
    text: str

    @property
    def splits(self) -> tuple[str, ...]:
        """The fitted row's splits, in file order."""
        return tuple(dict.fromkeys(t.split for t in self.targets))

    @property
    def metrics(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(t.metric for t in self.targets))


def wilson_interval(percent: float, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval (percent) of a rate of `percent` % observed on `n` episodes."""
    p = percent / 100.0
    d = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return 100.0 * max(centre - half, 0.0), 100.0 * min(centre + half, 1.0)


def ne_interval(ne: float, n: int, cv: float = 1.0, z: float = Z95) -> tuple[float, float]:
    """value +- z s / sqrt(n) for a mean NE over `n` episodes whose per-episode spread is s = cv * the mean."""
    half = z * cv * ne / math.sqrt(n)
    return ne - half, ne + half


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _metric_names():
    from ttsjax.evaluation.metrics import METRICS

    return METRICS


def _split_names():
    from ttsjax.world.episodes import SPLITS

    return SPLITS


def _entry(where: str, row: str, split: str, metric: str, entry, floor: float, problems: list) -> Target | None:
    if _number(entry):
        problems.append(f"{where}: give a table {{ value = {entry}, interval = [lo, hi] }}: the interval is required")
        return None
    if not isinstance(entry, dict):
        problems.append(f"{where} must be a table {{ value = ..., interval = [lo, hi] }}, got {entry!r}")
        return None
    ok = True
    for k in entry:
        if k not in ENTRY_KEYS:
            problems.append(f"{where}: unknown key {k!r}; a target has {', '.join(ENTRY_KEYS)}")
            ok = False
    value = entry.get("value")
    if value is None:
        problems.append(f"{where}: missing value")
        ok = False
    elif not _number(value) or not math.isfinite(value):
        problems.append(f"{where}.value must be a finite number, got {value!r}")
        ok = False
    interval = entry.get("interval")
    if interval is None:
        problems.append(f"{where}: missing interval (every target needs interval = [lo, hi]; docs/calibrate.md)")
        ok = False
    elif (not isinstance(interval, list) or len(interval) != 2 or not all(_number(x) for x in interval)
          or not all(math.isfinite(x) for x in interval)):
        problems.append(f"{where}.interval must be two finite numbers [lo, hi], got {interval!r}")
        ok = False
    elif ok and not (interval[0] <= value <= interval[1]):
        problems.append(f"{where}.interval {interval} must contain the value {value} (lo <= value <= hi)")
        ok = False
    weight = entry.get("weight", 1.0)
    if not _number(weight) or not math.isfinite(weight) or weight < 0:
        problems.append(f"{where}.weight must be a finite number >= 0, got {weight!r}")
        ok = False
    if "note" in entry and not isinstance(entry["note"], str):
        problems.append(f"{where}.note must be a string")
        ok = False
    if not ok:
        return None
    return Target(row, split, metric, float(value), float(interval[0]), float(interval[1]), float(weight), floor)


def _row(where: str, row: str, table, extra_keys: tuple, floor: float, problems: list) -> list[Target]:
    """The targets of a [fit] or [check.<name>] table."""
    out: list[Target] = []
    if not isinstance(table, dict):
        problems.append(f"{where} must be a table of splits")
        return out
    splits, metrics = _split_names(), _metric_names()
    for split, sub in table.items():
        if split in extra_keys:
            continue
        if split not in splits:
            problems.append(f"{where}: unknown split {split!r}; valid: {', '.join(splits)}")
            continue
        if not isinstance(sub, dict):
            problems.append(f"{where}.{split} must be a table of metric = {{ value, interval }}")
            continue
        for metric, entry in sub.items():
            if metric in SPLIT_KEYS:
                n = entry
                if not isinstance(n, int) or isinstance(n, bool) or n < 1:
                    problems.append(f"{where}.{split}.n must be a positive integer, got {n!r}")
                continue
            if metric not in metrics:
                problems.append(f"{where}.{split}: unknown metric {metric!r}; valid: {', '.join(metrics)}")
                continue
            t = _entry(f"{where}.{split}.{metric}", row, split, metric, entry, floor, problems)
            if t is not None:
                out.append(t)
    if not out and not problems:
        problems.append(f"{where} has no targets")
    return out


def parse_targets(doc: dict, path: str = "targets", text: str = "") -> Targets:
    """`Targets` of a parsed targets document; TargetsError names the problems found (all on one line)."""
    problems: list[str] = []
    if not isinstance(doc, dict):
        raise TargetsError(f"{path}: expected a table")
    if doc.get("format") != TARGETS_FORMAT:
        problems.append(f"format must be \"{TARGETS_FORMAT}\", got {doc.get('format')!r}")
    for k in doc:
        if k not in TOP_KEYS:
            problems.append(f"unknown key {k!r}; a targets file has {', '.join(TOP_KEYS)}")
    floor = doc.get("floor", DEFAULT_FLOOR)
    if not _number(floor) or not math.isfinite(floor) or floor < 0:
        problems.append(f"floor must be a finite number >= 0, got {floor!r}")
        floor = DEFAULT_FLOOR
    for k in ("name", "description"):
        if k in doc and not isinstance(doc[k], str):
            problems.append(f"{k} must be a string")
    fit = doc.get("fit")
    targets: list[Target] = []
    label = ""
    if fit is None:
        problems.append("missing [fit]: the targets the fit matches")
    else:
        targets = _row("fit", "fit", fit, ROW_KEYS, float(floor), problems)
        label = str(fit.get("label", "")) if isinstance(fit, dict) else ""
    checks: list[Check] = []
    raw_checks = doc.get("check", {})
    if not isinstance(raw_checks, dict):
        problems.append("check must be a table of [check.<name>] rows")
        raw_checks = {}
    from ttsjax.policy import registry
    from ttsjax.sim import assistant

    for name, table in raw_checks.items():
        where = f"check.{name}"
        if not isinstance(table, dict):
            problems.append(f"{where} must be a table")
            continue
        proposer = table.get("proposer")
        if proposer not in registry.PROPOSERS:
            problems.append(f"{where}.proposer must be one of {', '.join(sorted(registry.PROPOSERS))}, "
                            f"got {proposer!r}")
        level = table.get("assistant")
        if level is not None and level not in assistant.LEVELS:
            problems.append(f"{where}.assistant must be one of {', '.join(assistant.LEVELS)}, got {level!r}")
        rows = _row(where, name, table, CHECK_KEYS, float(floor), problems)
        checks.append(Check(name, str(table.get("label", name)), str(proposer), level, tuple(rows)))
    if problems:
        raise TargetsError(f"{path}: {join_problems(problems)}")
    return Targets(name=str(doc.get("name", Path(path).stem)), description=str(doc.get("description", "")),
                   floor=float(floor), label=label, targets=tuple(targets), checks=tuple(checks), path=str(path),
                   text=text)


def load_targets(path=None) -> Targets:
    """The targets of a TOML file (default: the paper's single pass, `DEFAULT_TARGETS`)."""
    path = Path(path) if path is not None else DEFAULT_TARGETS
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TargetsError(f"targets file {str(path)!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as e:
        raise TargetsError(f"cannot read targets file {str(path)!r} ({getattr(e, 'strerror', None) or e})") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise TargetsError(f"{path}: not valid TOML ({e})") from None
    return parse_targets(doc, str(path), text)
