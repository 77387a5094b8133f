"""The traced knobs of the surrogate VLM and of the stop detector under one namespace, and the knob file that
`ttsjax calibrate` writes and `ttsjax run --surrogate-params FILE` reads (docs/calibrate.md).

Names: `surrogate.<field>` for every `SurrogateParams` field (`ttsjax.policy.proposers`), `detector.<field>`
for every `DetectorParams` field (`ttsjax.sim.detector`) plus `detector.detect_prob` and
`detector.false_stop_prob` (the detector's two peak probabilities, `EvalParams` fields). Each name has its valid
range (the fields' metadata; probabilities [0, 1]); `apply_knobs` sets them on an `EvalParams`.

The knob file (JSON, or TOML with the same tables):

    {"format": "ttsjax.knobs/1",
     "surrogate": {"p_follow_hint": 0.31, ...},       # SurrogateParams fields
     "detector": {"detect_prob": 0.8, "px50": 20.0},  # DetectorParams fields, detect_prob, false_stop_prob
     ...}                                             # any other top-level key (e.g. "fit") is read as a note

Knobs the file does not name keep their built-in values (a file replaces the protocol's knob set,
`ttsjax.evaluation.protocol`). Built-in knob sets are named instead of a path (`builtin_knob_sets`, shipped in
ttsjax/evaluation/data/knobs/): "paper_single_pass", the baseline protocol's default (fitted to the paper's single
pass, results/calibration/README.md), and "handset" (no knob changed: the built-in field defaults, the baseline
protocol's default before 2026-12-22). A path that exists wins over a name.

An unknown name, a value that is not a finite number or is out of its range, an unknown section and a missing
or different "format" are `KnobFileError`s (a user error: one `ttsjax: error: ...` line), found before anything
runs.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

from ttsjax.evaluation.options import SettingsError, range_problem

KNOB_FORMAT = "ttsjax.knobs/1"
SECTIONS = ("surrogate", "detector")
# EvalParams fields that belong to the detector's namespace (the "baseline" detector's peak probabilities)
STOP_FIELDS = ("detect_prob", "false_stop_prob")
# keys a knob file may carry besides the sections: read as notes, never applied
NOTE_KEYS = ("format", "fit", "description", "notes", "source")
BUILTIN_DIR = Path(__file__).resolve().parent / "data" / "knobs"


def builtin_knob_sets() -> dict[str, Path]:
    """{name: path} of the shipped knob files (`--surrogate-params NAME`)."""
    return {p.stem: p for p in sorted(BUILTIN_DIR.glob("*.json"))}


def knob_path(spec) -> Path:
    """The file a `--surrogate-params` value names: an existing path, else a built-in knob set's file."""
    path = Path(spec)
    return path if path.exists() else builtin_knob_sets().get(str(spec), path)


class KnobFileError(SettingsError):
    """A knob file that cannot be applied (unreadable, unknown name, bad value): the CLI prints it and exits 2."""


@functools.lru_cache(maxsize=1)
def knob_ranges() -> dict[str, dict]:
    """{"surrogate.<field>" | "detector.<field>": valid range (low, high, low_open; None: unbounded)}."""
    from ttsjax.policy import proposers
    from ttsjax.sim import detector

    out = {f"surrogate.{k}": dict(v) for k, v in proposers.knob_ranges().items()}
    out.update({f"detector.{k}": dict(low=0.0, high=1.0) for k in STOP_FIELDS})
    out.update({f"detector.{k}": dict(v) for k, v in detector.detector_knob_ranges().items()})
    return out


def knob_names() -> tuple[str, ...]:
    return tuple(knob_ranges())


def knob_problem(name: str, value) -> str | None:
    """What is wrong with `name = value` (unknown name, not a finite number, out of range), or None."""
    import difflib

    if name not in knob_ranges():
        near = difflib.get_close_matches(name, knob_names(), n=1)
        hint = f"; did you mean {near[0]}?" if near else f"; known: {', '.join(knob_names())}"
        return f"unknown knob {name!r}{hint}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"{name} must be a number, got {value!r}"
    if not math.isfinite(value):
        return f"{name} must be finite, got {value}"
    return range_problem(float(value), name, **knob_ranges()[name])


def get_knob(params, name: str) -> float:
    """The value of knob `name` in an `EvalParams` (one configuration)."""
    section, field = name.split(".", 1)
    if section == "surrogate":
        if params.proposer is None:
            raise ValueError(f"{name}: this evaluator's proposer has no surrogate knobs")
        return float(getattr(params.proposer, field))
    if field in STOP_FIELDS:
        return float(getattr(params, field))
    return float(getattr(params.detector, field))


def apply_knobs(params, knobs: dict):
    """`params` (an `EvalParams`) with the knobs {name: value} set (float32, as the defaults are stacked)."""
    import jax.numpy as jnp

    surrogate = {k.split(".", 1)[1]: jnp.float32(v) for k, v in knobs.items() if k.startswith("surrogate.")}
    stops = {k.split(".", 1)[1]: jnp.float32(v) for k, v in knobs.items()
             if k.startswith("detector.") and k.split(".", 1)[1] in STOP_FIELDS}
    detector = {k.split(".", 1)[1]: jnp.float32(v) for k, v in knobs.items()
                if k.startswith("detector.") and k.split(".", 1)[1] not in STOP_FIELDS}
    unknown = [k for k in knobs if k not in knob_ranges()]
    if unknown:
        raise KnobFileError(knob_problem(unknown[0], 0.0))
    if surrogate:
        if params.proposer is None:
            raise KnobFileError(f"{', '.join(sorted('surrogate.' + k for k in surrogate))}: knobs of the surrogate "
                                "VLM; they need --proposer surrogate")
        params = params.replace(proposer=params.proposer.replace(**surrogate))
    return params.replace(**stops, detector=params.detector.replace(**detector))


def knobs_of(params, names=None) -> dict[str, float]:
    """{name: value} of `params` for `names` (default: every knob the params carry)."""
    names = knob_names() if names is None else names
    return {n: get_knob(params, n) for n in names if params.proposer is not None or not n.startswith("surrogate.")}


# ---- the knob file ---------------------------------------------------------------------------------------

def parse_knob_document(doc, where: str = "knob file") -> dict[str, float]:
    """{name: value} of a knob document (the parsed JSON / TOML); KnobFileError names every problem found."""
    if not isinstance(doc, dict):
        raise KnobFileError(f"{where}: expected a table with \"format\": \"{KNOB_FORMAT}\", got "
                            f"{type(doc).__name__}")
    problems = []
    if doc.get("format") != KNOB_FORMAT:
        problems.append(f"\"format\" must be \"{KNOB_FORMAT}\", got {doc.get('format')!r}")
    knobs: dict[str, float] = {}
    for key, value in doc.items():
        if key in NOTE_KEYS:
            continue
        if key not in SECTIONS:
            problems.append(f"unknown section {key!r}; knob sections: {', '.join(SECTIONS)}")
            continue
        if not isinstance(value, dict):
            problems.append(f"{key} must be a table of knob = value, got {type(value).__name__}")
            continue
        for field, v in value.items():
            name = f"{key}.{field}"
            if problem := knob_problem(name, v):
                problems.append(problem)
            else:
                knobs[name] = float(v)
    if problems:
        raise KnobFileError(f"{where}: {join_problems(problems)}")
    return knobs


def read_knob_file(path) -> dict[str, float]:
    """{name: value} of a knob file (.json, or .toml) or built-in knob set (`knob_path`); KnobFileError for
    anything that cannot be applied."""
    path = knob_path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise KnobFileError(f"knob file {str(path)!r} does not exist (built-in knob sets: "
                            f"{', '.join(builtin_knob_sets())})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise KnobFileError(f"cannot read knob file {str(path)!r} ({getattr(e, 'strerror', None) or e})") from None
    try:
        if path.suffix.lower() == ".toml":
            try:
                import tomllib
            except ImportError:  # pragma: no cover - Python 3.10
                import tomli as tomllib
            doc = tomllib.loads(text)
        else:
            doc = json.loads(text)
    except ValueError as e:
        kind = "TOML" if path.suffix.lower() == ".toml" else "JSON"
        raise KnobFileError(f"{path}: not valid {kind} ({str(e).splitlines()[0]})") from None
    return parse_knob_document(doc, str(path))


def knob_document(knobs: dict, **notes) -> dict:
    """The knob file's content for {name: value} (sections in knob order), with note keys (e.g. fit=...)."""
    bad = [k for k in notes if k not in NOTE_KEYS or k == "format"]
    if bad:
        raise ValueError(f"note keys must be among {NOTE_KEYS[1:]}, got {bad}")
    doc: dict = {"format": KNOB_FORMAT}
    for name in knob_names():
        if name in knobs:
            section, field = name.split(".", 1)
            doc.setdefault(section, {})[field] = float(knobs[name])
    doc.update(notes)
    return doc


def write_knob_file(path, knobs: dict, **notes) -> None:
    """Write {name: value} as a knob file (JSON, atomically); every value is checked first."""
    problems = [p for k, v in knobs.items() if (p := knob_problem(k, v))]
    if problems:
        raise ValueError(problems[0])
    from ttsjax.world.files import atomic_write_text

    atomic_write_text(path, json.dumps(knob_document(knobs, **notes), indent=2) + "\n")


def join_problems(problems: list[str], shown: int = 3) -> str:
    """Problems on one line: the first `shown`, then how many more."""
    more = f" (and {len(problems) - shown} more)" if len(problems) > shown else ""
    return "; ".join(problems[:shown]) + more
