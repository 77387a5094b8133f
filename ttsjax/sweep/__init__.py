"""`ttsjax sweep <grid file>`: expand a grid of `ttsjax run` configurations, run every group of configurations
that share a compiled program through one `Evaluator.run_many` call, write one results folder per
configuration plus a summary table, and resume an interrupted sweep (docs/sweep.md).

    sweep = load_sweep("grid.toml")          # parse, expand and validate (GridError lists every problem)
    result = run_sweep("grid.toml", out="results/sweeps/x")

Key classes (`ROLES`): a *static* key selects the compiled program (an `EvalConfig` field, or what picks one:
the proposer, `no_safety_notice`, `p_max`, ...); configurations that differ in one are in different groups.
`seed` is a *run* key (one `run_many` call takes one seed): a group each, the compiled program shared.
A *host* key (`vlm`, `model`, ...) selects a host proposer: such a configuration runs alone. `split` and
`episodes` choose the episodes (items of the call). Everything else is *traced* (an `EvalParams` field or what
sets one: par, ser, weights, alpha, roi, reflection, max_speed, false_stop_prob, detect_prob,
`surrogate.<field>`): a batch axis of one compiled program.

The second half of this module turns `ttsjax run`'s options into an `EvalConfig`, `EvalParams` and the
config.json dict; `cli.cmd_run` uses the same functions, so a sweep configuration is exactly the run of the
same settings.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import difflib
import functools
import io
import itertools
import json
import math
import re
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from ttsjax.cli import app as cli

try:
    import tomllib
except ImportError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

SWEEP_LEVEL = ("out", "resume", "overwrite", "quiet")       # `ttsjax run` options a grid cannot set
STATIC_KEYS = ("proposer", "safety", "goal_mode", "assistant", "no_safety_notice", "depth_backend", "resolution",
               "engine", "decision_time", "max_decisions", "batch_size", "p_max", "s_max")
RUN_KEYS = ("seed",)
EPISODE_KEYS = ("split", "episodes")
TRACED_KEYS = ("par", "ser", "weights", "alpha", "roi", "reflection", "max_speed", "false_stop_prob", "detect_prob")
TOP_LEVEL = ("name", "description", "fixed", "grid", "include")
# config.json keys that do not change any episode's result: not compared when a configuration resumes
RESUME_IGNORED = frozenset({"resume", "overwrite", "out_dir", "notes", "sweep", "eval.batch_size"})
MAX_LISTED = 40                 # problems printed at most (GridError.problems has all)
SUMMARY_METRICS = (("SR", "SR %"), ("OSR", "OSR %"), ("NE", "NE m"), ("SPL", "SPL %"),
                   ("collision", "collision %"), ("tokens", "tokens/episode"))


class SweepError(Exception):
    """A user error of `ttsjax sweep` (the CLI prints it and exits 2)."""


class GridError(SweepError):
    """An invalid grid file: every problem found, each naming where it is."""

    def __init__(self, problems, source=None):
        self.problems = list(problems)
        self.source = source
        where = f"{source}: " if source is not None else ""
        if len(self.problems) == 1:
            super().__init__(f"{where}invalid grid: {self.problems[0]}")
        else:
            shown = self.problems[:MAX_LISTED] + ([f"... and {len(self.problems) - MAX_LISTED} more"]
                                                  if len(self.problems) > MAX_LISTED else [])
            super().__init__(f"{where}invalid grid ({len(self.problems)} problems):\n" +
                             "\n".join(f"  - {p}" for p in shown))


class SweepMismatchError(SweepError):
    """--out holds a sweep that the grid no longer describes (resuming it would mix different settings)."""


# ---- the keys a grid may set ---------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Option:
    """One settable key: kind bool | posint | int | float | weights | str; nullable: None is its default."""

    name: str
    kind: str
    default: Any
    role: str
    choices: tuple | None = None
    nullable: bool = False


def _kind(action) -> str:
    if isinstance(action, argparse._StoreTrueAction):
        return "bool"
    if action.dest == "weights":
        return "weights"
    if action.type is cli._positive_int:
        return "posint"
    return {int: "int", float: "float"}.get(action.type, "str")


@functools.lru_cache(maxsize=1)
def run_options() -> dict[str, Option]:
    """Every key a grid may set: `ttsjax run`'s options (read from its parser, so the two never drift), then
    p_max, s_max and detect_prob. `surrogate.<field>` keys are handled apart (`SURROGATE_FIELDS`)."""
    from ttsjax.cli.vlm_args import add_vlm_arguments

    sub = argparse.ArgumentParser(add_help=False).add_subparsers()
    run = cli.add_run_parser(sub)
    vlm = argparse.ArgumentParser(add_help=False)
    add_vlm_arguments(vlm)
    host = {a.dest for a in vlm._actions}
    roles = {**dict.fromkeys(STATIC_KEYS, "static"), **dict.fromkeys(RUN_KEYS, "run"),
             **dict.fromkeys(EPISODE_KEYS, "episodes"), **dict.fromkeys(TRACED_KEYS, "traced")}
    opts = {}
    for a in run._actions:
        if a.dest in ("help", "func") or a.dest in SWEEP_LEVEL:
            continue
        # an option added to `ttsjax run` without a class here is treated as static (a group of its own)
        role = "host" if a.dest in host else roles.get(a.dest, "unclassified")
        default = list(a.default) if isinstance(a.default, list) else a.default
        opts[a.dest] = Option(a.dest, _kind(a), default, role, tuple(a.choices) if a.choices else None,
                              nullable=a.default is None)
    opts["p_max"] = Option("p_max", "posint", None, "static", nullable=True)
    opts["s_max"] = Option("s_max", "posint", None, "static", nullable=True)
    opts["detect_prob"] = Option("detect_prob", "float", None, "traced", nullable=True)
    return opts


@functools.lru_cache(maxsize=1)
def surrogate_fields() -> tuple[str, ...]:
    from ttsjax.policy import proposers

    return tuple(f.name for f in dataclasses.fields(proposers.SurrogateParams))


def role_of(key: str) -> str:
    if key.startswith("surrogate."):
        return "traced"
    return run_options()[key].role


def _suggest(key: str) -> str:
    if key.startswith("surrogate."):
        near = difflib.get_close_matches(key[len("surrogate."):], surrogate_fields(), n=1)
        if near:
            return f"; did you mean surrogate.{near[0]}?"
        return f"; SurrogateParams fields: {', '.join(surrogate_fields())}"
    candidates = list(run_options()) + [f"surrogate.{f}" for f in surrogate_fields()]
    near = difflib.get_close_matches(key.replace("-", "_"), candidates, n=1, cutoff=0.6)
    return f"; did you mean {near[0]}?" if near else ""


def _key_problem(key) -> str | None:
    if not isinstance(key, str):
        return f"key {key!r} is not a string"
    if key in SWEEP_LEVEL:
        return f"{key} is an option of the sweep itself, not of a configuration (give it on the command line)"
    if key in run_options():
        return None
    if key.startswith("surrogate.") and key[len("surrogate."):] in surrogate_fields():
        return None
    return f"unknown key {key!r}{_suggest(key)}"


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _type_name(v) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
            dict: "a table", type(None): "null"}.get(type(v), type(v).__name__)


def _coerce(key: str, v):
    """(value in canonical form, None) or (None, what is wrong)."""
    if key.startswith("surrogate."):
        if not _number(v) or not math.isfinite(v):
            return None, f"expected a finite number, got {v!r} ({_type_name(v)})"
        return float(v), None
    opt = run_options()[key]
    if v is None:
        return (None, None) if opt.nullable else (None, f"expected {_expected(opt)}, got null")
    kind = opt.kind
    if kind == "bool":
        ok = isinstance(v, bool)
    elif kind in ("posint", "int"):
        ok = isinstance(v, int) and not isinstance(v, bool)
        if ok and kind == "posint" and v < 1:
            return None, f"{key} must be an integer >= 1, got {v}"
    elif kind == "float":
        ok = _number(v)
        if ok and not math.isfinite(v):
            return None, f"{key} must be finite, got {v}"
        v = float(v) if ok else v
    elif kind == "weights":
        if not (isinstance(v, (list, tuple)) and len(v) == 3 and all(_number(x) for x in v)):
            return None, f"weights must be 3 numbers [w_obs, w_tar, w_prog], got {v!r}"
        if not all(math.isfinite(x) and x >= 0 for x in v):
            return None, f"weights must be finite and non-negative, got {list(v)}"
        return [float(x) for x in v], None
    else:
        ok = isinstance(v, str)
    if not ok:
        hint = ""
        if isinstance(v, str) and kind == "float" and re.fullmatch(r"[-+]?[\d.]+[eE][-+]?\d+", v.strip()):
            hint = " (YAML reads an exponent without a decimal point as text: write e.g. 1.0e-3)"
        return None, f"expected {_expected(opt)}, got {v!r} ({_type_name(v)}){hint}"
    if opt.choices is not None and v not in opt.choices:
        return None, f"{key} must be one of {list(opt.choices)}, got {v!r}"
    return v, None


def _expected(opt: Option) -> str:
    return {"bool": "true or false", "posint": "an integer >= 1", "int": "an integer", "float": "a number",
            "weights": "3 numbers", "str": "a string"}[opt.kind]


# ---- `ttsjax run`'s settings -> episodes, EvalConfig, EvalParams, config.json (shared with cli.cmd_run) ----

def load_episodes(args) -> tuple[list[str], list]:
    """(split names, episodes): every split of `args.split`, the first `args.episodes` of each."""
    from ttsjax.world import episodes as E

    splits = cli._resolve_splits(args.split)
    eps = []
    for s in splits:
        chosen = E.load_split(s)
        eps += chosen[: args.episodes] if args.episodes else chosen
    return splits, eps


def eval_config(args, n_items: int, p_max: int | None = None, s_max: int | None = None):
    """The static `EvalConfig` of the options (p_max / s_max default to par / ser); its validators raise
    ValueError (or KeyError) naming the bad value."""
    from ttsjax.evaluation import loop as EV

    return EV.EvalConfig(
        proposer=args.proposer, p_max=p_max or args.par, s_max=s_max or args.ser, safety=args.safety,
        goal_mode=args.goal_mode, assistant=args.assistant, safety_notice=not args.no_safety_notice,
        depth_backend=args.depth_backend, resolution=args.resolution, engine=args.engine,
        decision_time=args.decision_time, max_decisions=args.max_decisions,
        batch_size=min(args.batch_size, max(n_items, 1)))


def value_problems(args, cli_names: bool = True) -> list[str]:
    """Range checks of the traced values (option names as `--max-speed`, or as grid keys `max_speed`)."""
    name = (lambda d: "--" + d.replace("_", "-")) if cli_names else (lambda d: d)
    out = []
    if not (0 < args.roi <= 1):
        out.append(f"{name('roi')} must be in (0, 1], got {args.roi}")
    for key in ("alpha", "max_speed", "decision_time"):
        if getattr(args, key) <= 0:
            out.append(f"{name(key)} must be positive, got {getattr(args, key)}")
    for key in ("false_stop_prob", "detect_prob"):
        v = getattr(args, key, None)
        if v is not None and not (0 <= v <= 1):
            out.append(f"{name(key)} must be in [0, 1], got {v}")
    return out


def eval_params(ev, args):
    """The traced `EvalParams` of the options for evaluator `ev` (reflection regime, score, speed, detector;
    `args.surrogate` {field: value} and `args.detect_prob` when a sweep sets them)."""
    import jax.numpy as jnp

    from ttsjax.policy import proposers as P

    params = ev.default_params(args.par, args.ser)
    prop = params.proposer
    if args.proposer == "surrogate" and args.reflection == "neutral" and prop is not None:
        prop = prop.replace(**P.REFLECTION_NEUTRAL)
    knobs = getattr(args, "surrogate", None) or {}
    if knobs:
        prop = prop.replace(**{k: jnp.float32(v) for k, v in knobs.items()})
    detect = getattr(args, "detect_prob", None)
    return params.replace(
        proposer=prop, max_speed=jnp.float32(args.max_speed), false_stop_prob=jnp.float32(args.false_stop_prob),
        detect_prob=params.detect_prob if detect is None else jnp.float32(detect),
        score=params.score.replace(weights=jnp.asarray(args.weights, jnp.float32), alpha=jnp.float32(args.alpha),
                                   roi=jnp.float32(args.roi)))


def run_config(args, splits, eps, config, ev, host, params, out, command: str = "ttsjax run") -> dict:
    """config.json of a run: everything needed to rerun it (docs/results.md)."""
    return {
        "command": command, "splits": splits, "episodes_per_split": args.episodes,
        "episode_ids_hash": cli._ids_hash([e.episode_id for e in eps]), "par": args.par, "ser": args.ser,
        "weights": args.weights, "alpha": args.alpha, "roi": args.roi, "reflection": args.reflection,
        "max_speed": args.max_speed, "false_stop_prob": args.false_stop_prob, "seed": args.seed,
        "eval": dataclasses.asdict(config), "proposer_params": cli._params_dict(params.proposer),
        "vlm": host.settings() if host is not None and hasattr(host, "settings") else None,
        "checkpoint": cli._checkpoint_info(ev.proposer),
        "resume": args.resume, "overwrite": args.overwrite, "out_dir": str(out),
    }


def close_host(host, out) -> None:
    """Write a host proposer's statistics next to its results and close it."""
    if host is None:
        return
    if hasattr(host, "stats"):
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "vlm_stats.json").write_text(json.dumps(host.stats(), indent=1, default=str))
    if hasattr(host, "close"):
        host.close()


# ---- grid files ----------------------------------------------------------------------------------------

def read_grid_file(path) -> tuple[dict, str, str]:
    """(content, text, format) of a .toml / .yaml / .yml grid file; GridError names the file and the parser's
    message when it does not parse."""
    path = Path(path)
    fmt = {".toml": "toml", ".yaml": "yaml", ".yml": "yaml"}.get(path.suffix.lower())
    if fmt is None:
        raise GridError([f"unknown grid file type {path.suffix or '(none)'!r}: use .toml, .yaml or .yml"], path)
    try:
        text = path.read_text()
    except OSError as e:
        raise GridError([f"cannot read the file: {e.strerror or e}"], path) from None
    if fmt == "toml":
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise GridError([f"cannot parse as TOML: {e}"], path) from None
    else:
        import yaml

        try:
            raw = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise GridError([f"cannot parse as YAML: {' '.join(str(e).split())}"], path) from None
        raw = {} if raw is None else raw
    if not isinstance(raw, dict):
        raise GridError([f"the top level must be a table of keys, got {_type_name(raw)}"], path)
    return raw, text, fmt


@dataclasses.dataclass
class Configuration:
    """One expanded configuration: settings holds every key (defaults resolved), varied the sweep's varied
    keys only; name is its results folder."""

    index: int
    origin: str
    settings: dict
    varied: dict
    name: str = ""
    splits: list = dataclasses.field(default_factory=list)
    episodes: list = dataclasses.field(default_factory=list, repr=False)
    group: str = ""
    status: str = "new"          # new | partial | done (after `plan`)
    done: int = 0                # episodes already in its folder
    stored_max: tuple | None = None

    def args(self, **extra) -> argparse.Namespace:
        """The settings as a `ttsjax run` argument namespace (what the shared builders take)."""
        plain = {k: v for k, v in self.settings.items() if not k.startswith("surrogate.")}
        knobs = {k[len("surrogate."):]: v for k, v in self.settings.items() if k.startswith("surrogate.")}
        return argparse.Namespace(**plain, surrogate=knobs, out=None, resume=True, overwrite=False, quiet=True,
                                  **extra)


@dataclasses.dataclass
class Group:
    """Configurations that share one compiled program and one seed: one `run_many` call."""

    id: str
    configs: list
    config: Any                  # EvalConfig
    seed: int
    host: bool
    static: dict

    def describe(self) -> dict:
        return {"id": self.id, "configurations": [c.name for c in self.configs], "static": self.static,
                "seed": self.seed, "host_proposer": self.host, "p_max": self.config.p_max,
                "s_max": self.config.s_max, "batch_size": self.config.batch_size,
                "eval": dataclasses.asdict(self.config)}


@dataclasses.dataclass
class Sweep:
    name: str
    grid_file: str
    format: str
    text: str
    raw: dict
    configs: list
    varied_keys: list
    out: Path | None = None
    groups: list = dataclasses.field(default_factory=list)
    old: dict | None = None      # the sweep.json found in `out`
    overwrite: bool = False
    renames: dict = dataclasses.field(default_factory=dict)   # existing folder -> its configuration's new name


def _defaults() -> dict:
    return {k: (list(o.default) if isinstance(o.default, list) else o.default) for k, o in run_options().items()}


def _section(raw, name, problems, want_list=False):
    v = raw.get(name)
    if v is None:
        return [] if want_list else {}
    if want_list:
        if isinstance(v, dict):
            v = [v]
        if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
            problems.append(f"[[{name}]] must be a list of tables of settings, got {_type_name(v)}")
            return []
        return v
    if not isinstance(v, dict):
        problems.append(f"[{name}] must be a table of settings, got {_type_name(v)}")
        return {}
    return v


def _flat(entries) -> dict:
    """TOML reads `surrogate.p_correct = 0.4` as a table {"surrogate": {"p_correct": 0.4}}: flatten it."""
    flat = {}
    for key, value in (entries if isinstance(entries, dict) else {}).items():
        if key == "surrogate" and isinstance(value, dict):
            flat.update({f"surrogate.{k}": v for k, v in value.items()})
        else:
            flat[key] = value
    return flat


def _check_entries(entries: dict, where: str, problems: list, lists: bool = False) -> dict:
    """Keys and value types of a section; returns {key: canonical value (or list of them)} for the valid ones."""
    out = {}
    for key, value in _flat(entries).items():
        p = _key_problem(key)
        if p:
            problems.append(f"{where}: {p}")
            continue
        if lists:
            if not isinstance(value, list):
                example = " (a list of weight triples, e.g. [[0.5, 0.3, 0.2]])" if key == "weights" else ""
                problems.append(f"{where}.{key}: a grid key takes a list of values{example}, got {value!r}")
                continue
            if not value:
                problems.append(f"{where}.{key}: the list of values is empty")
                continue
            if key == "weights" and all(_number(x) for x in value):
                problems.append(f"{where}.weights: a grid key takes a list of weight triples, e.g. "
                                f"[[0.5, 0.3, 0.2], [0.2, 0.3, 0.5]]; got one triple {value!r}")
                continue
            vals, ok = [], True
            for i, v in enumerate(value):
                c, err = _coerce(key, v)
                if err:
                    problems.append(f"{where}.{key}[{i}]: {err}")
                    ok = False
                vals.append(c)
            if ok:
                seen = [json.dumps(v) for v in vals]
                dups = sorted({v for v in seen if seen.count(v) > 1})
                if dups:
                    problems.append(f"{where}.{key}: repeated values {', '.join(dups)}")
                else:
                    out[key] = vals
        else:
            c, err = _coerce(key, value)
            if err:
                problems.append(f"{where}.{key}: {err}")
            else:
                out[key] = c
    return out


def _value_problems_of(settings: dict) -> list[str]:
    """What the existing validators say about one configuration's settings (EvalConfig, splits, ranges)."""
    cfg = Configuration(0, "", settings, {})
    args = cfg.args()
    out = []
    try:
        cli._resolve_splits(args.split)
    except cli.CliError as e:
        out.append(str(e).replace("--split", "split"))
    try:
        eval_config(args, 1, max(args.p_max or 1, args.par), max(args.s_max or 1, args.ser))
    except (ValueError, KeyError) as e:
        out.append(str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e))
    out += value_problems(args, cli_names=False)
    return out


def _combination_problems(settings: dict) -> list[str]:
    """Problems of a combination of valid values."""
    out = []
    for key, top in (("par", "p_max"), ("ser", "s_max")):
        if settings[top] is not None and settings[key] > settings[top]:
            out.append(f"{key}={settings[key]} exceeds {top}={settings[top]}")
    knobs = [k for k in settings if k.startswith("surrogate.")]
    host = settings.get("vlm") is not None
    if settings["reflection"] == "neutral" and (settings["proposer"] != "surrogate" or host):
        out.append("reflection='neutral' is a regime of the surrogate VLM; it needs proposer='surrogate' and no vlm")
    if knobs and (settings["proposer"] != "surrogate" or host):
        out.append(f"{', '.join(knobs)}: knobs of the surrogate VLM; they need proposer='surrogate' and no vlm")
    if knobs and settings["reflection"] == "neutral":
        from ttsjax.policy import proposers as P

        clash = [k for k in knobs if k[len("surrogate."):] in P.REFLECTION_NEUTRAL]
        if clash:
            out.append(f"reflection='neutral' sets {', '.join(sorted(P.REFLECTION_NEUTRAL))}; "
                       f"{', '.join(clash)} contradicts it (set one or the other)")
    if not host:
        defaults = _defaults()
        unused = [k for k in settings if role_of(k) == "host" and settings[k] != defaults[k]]
        if unused:
            out.append(f"{', '.join(unused)} configure a real VLM; they need vlm = 'openai' or 'replay'")
    if settings.get("vlm") == "openai" and not settings.get("model"):
        out.append("vlm='openai' needs model (the model name the server serves)")
    if settings.get("vlm") == "replay":
        if not settings.get("replay"):
            out.append("vlm='replay' needs replay (a record written with record)")
        elif not Path(settings["replay"]).exists():
            out.append(f"replay file {settings['replay']!r} does not exist")
    if settings["proposer"] in ("cma", "cma_greedy") and not host:
        problem = _proposer_problem(settings["proposer"])
        if problem:
            out.append(problem)
    return out


@functools.lru_cache(maxsize=8)
def _proposer_problem(name: str) -> str | None:
    from ttsjax.policy import registry

    try:
        registry.make_proposer(name)
    except Exception as e:  # noqa: BLE001 - e.g. a missing checkpoint; reported as the reason
        return f"proposer {name!r} cannot be built: {e}"
    return None


def _where(settings: dict, varied: list) -> str:
    shown = ", ".join(f"{k}={_fmt_value(settings[k])}" for k in varied if k in settings)
    return f" ({shown})" if shown else ""


def expand(raw: dict, source=None) -> tuple[str, list[Configuration], list[str]]:
    """(name, configurations, varied keys) of a parsed grid; GridError lists every problem found."""
    problems: list[str] = []
    for key in raw:
        if key not in TOP_LEVEL:
            near = difflib.get_close_matches(str(key), TOP_LEVEL, n=1)
            what = f"; did you mean {near[0]}?" if near else (
                "; settings go in [fixed] or [grid]" if isinstance(key, str) and _key_problem(key) is None else "")
            problems.append(f"unknown top-level key {key!r}{what} (valid: {', '.join(TOP_LEVEL)})")
    stem = re.sub(r"[^A-Za-z0-9._-]+", "-", Path(source).stem).strip("-") if source is not None else ""
    name = raw.get("name", stem or "sweep")
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9._-]+", name or ""):
        problems.append(f"name must be a non-empty string of letters, digits, '.', '_', '-'; got {name!r}")
    if "description" in raw and not isinstance(raw["description"], str):
        problems.append("description must be a string")
    fixed = _check_entries(_section(raw, "fixed", problems), "fixed", problems)
    grid = _check_entries(_section(raw, "grid", problems), "grid", problems, lists=True)
    includes = [_check_entries(e, f"include[{i}]", problems)
                for i, e in enumerate(_section(raw, "include", problems, want_list=True))]
    for key in sorted(set(_flat(raw.get("fixed"))) & set(_flat(raw.get("grid")))):
        problems.append(f"{key} is in both [fixed] and [grid]: give it in one place")
    # each value on its own, through the existing validators (EvalConfig, splits, ranges)
    base = {**_defaults(), **fixed}
    seen: set[str] = set()

    def check_values(where, entries):
        for key, vals in entries.items():
            for i, v in enumerate(vals if where == "grid" else [vals]):
                for p in _value_problems_of({**_defaults(), key: v}):
                    label = f"{where}.{key}[{i}]" if where == "grid" else f"{where}.{key}"
                    if p not in seen:
                        seen.add(p)
                        problems.append(f"{label}: {p}")

    check_values("fixed", fixed)
    check_values("grid", grid)
    for i, inc in enumerate(includes):
        check_values(f"include[{i}]", inc)
    if problems:
        raise GridError(problems, source)
    varied = list(grid)
    for inc in includes:
        varied += [k for k in inc if k not in varied]
    entries: list[tuple[str, dict]] = []
    if grid or not includes:
        keys = list(grid)
        for combo in itertools.product(*(grid[k] for k in keys)):
            entries.append(("grid", {**base, **dict(zip(keys, combo))}))
    entries += [(f"include[{i}]", {**base, **inc}) for i, inc in enumerate(includes)]
    configs = []
    first: dict[str, int] = {}
    for index, (origin, settings) in enumerate(entries):
        settings = {**settings, "split": ",".join(cli._resolve_splits(settings["split"]))}
        for p in _value_problems_of(settings) + _combination_problems(settings):
            msg = f"{p}{_where(settings, varied)}"
            if msg not in seen:
                seen.add(msg)
                problems.append(f"configuration {index} ({origin}): {msg}")
        ident = json.dumps(settings, sort_keys=True)
        if ident in first:
            j = first[ident]
            problems.append(f"configuration {index} ({origin}) duplicates configuration {j} "
                            f"({entries[j][0]}){_where(settings, varied)}")
        else:
            first[ident] = index
        configs.append(Configuration(index, origin, settings, {k: settings[k] for k in varied}))
    if problems:
        raise GridError(problems, source)
    width = max(3, len(str(len(configs) - 1)))
    for c in configs:
        c.name = config_name(c.index, c.varied, width)
    return name, configs, varied


def _fmt_value(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, list):
        return ",".join(_fmt_value(x) for x in v)
    return str(v)


def config_name(index: int, varied: dict, width: int = 3) -> str:
    """Results folder of a configuration: `c007_par3_ser2_safety-corridor` (index, then the varied values)."""
    parts = []
    for key, v in varied.items():
        k = key.split(".")[-1]
        s = f"{k}{_fmt_value(v)}" if _number(v) else f"{k}-{_fmt_value(v).replace(',', '-')}"
        parts.append(re.sub(r"[^A-Za-z0-9._-]+", "-", s))
    slug = "_".join(parts)[:96].rstrip("-_.")
    return f"c{index:0{width}d}" + (f"_{slug}" if slug else "")


def load_sweep(path) -> Sweep:
    """Parse, expand and validate a grid file (no compile, no physics, nothing written)."""
    raw, text, fmt = read_grid_file(path)
    name, configs, varied = expand(raw, path)
    for c in configs:
        c.splits, c.episodes = load_episodes(c.args())
    return Sweep(name=name, grid_file=str(path), format=fmt, text=text, raw=raw, configs=configs,
                 varied_keys=varied)


# ---- planning: statuses, resume checks, groups ---------------------------------------------------------

def _done_ids(folder: Path) -> set[str]:
    import pyarrow.parquet as pq

    from ttsjax.evaluation import results as R

    ids: set[str] = set()
    for p in [folder / "episodes.parquet", *R._parts(folder / "episodes")]:
        if p.exists():
            ids.update(pq.read_table(p, columns=["episode_id"]).column("episode_id").to_pylist())
    return ids


def default_out(name: str) -> Path:
    return Path("results") / "sweeps" / name


def plan(sweep: Sweep, out=None, overwrite: bool = False) -> Sweep:
    """Where each configuration stands in `out` (new / partial / done), refusals of a changed grid, and the
    groups. Reads only."""
    from ttsjax.evaluation import results as R

    sweep.out = Path(out) if out is not None else default_out(sweep.name)
    sweep.overwrite = overwrite
    old_path = sweep.out / "sweep.json"
    sweep.old = json.loads(old_path.read_text()) if old_path.exists() else None
    sweep.renames = {}
    if not overwrite:
        if sweep.old is None and (sweep.out / "config.json").exists():
            raise SweepMismatchError(f"{sweep.out} holds a `ttsjax run` results folder, not a sweep; "
                                     "choose another --out")
        problems = []
        ident = lambda settings: json.dumps(R._jsonable(settings), sort_keys=True)  # noqa: E731
        by_settings = {ident(c.settings): c for c in sweep.configs}
        # an existing configuration is found by its settings: one whose name changed (values inserted in a
        # list, a new varied key) keeps its results under the new name; one the grid lost is refused
        for old in (sweep.old or {}).get("configurations", []):
            if not (sweep.out / old["name"]).is_dir():
                continue
            new = by_settings.get(ident(old["settings"]))
            if new is None:
                varied = old.get("varied", {})        # sweep.json is written with sorted keys
                shown = ", ".join(f"{k}={_fmt_value(varied[k])}" for k in sweep.old.get("varied_keys", varied)
                                  if k in varied)
                problems.append(f"{old['name']}{f' ({shown})' if shown else ''} is no longer in the grid")
            elif new.name != old["name"]:
                sweep.renames[old["name"]] = new.name
        source = {v: k for k, v in sweep.renames.items()}
        for c in sweep.configs:
            if c.name not in source and c.name in sweep.renames:
                continue                      # this folder holds another configuration, which moves away
            folder = sweep.out / source.get(c.name, c.name)
            if c.name in source and (sweep.out / c.name).exists() and c.name not in sweep.renames:
                problems.append(f"{c.name} exists and {folder.name} holds the same configuration")
                continue
            cfg_path = folder / "config.json"
            if not cfg_path.exists():
                continue
            stored = json.loads(cfg_path.read_text())
            if "settings" not in stored:
                problems.append(f"{folder} holds a run that is not part of a sweep")
                continue
            diff = R.config_differences(stored["settings"], c.settings, ())
            if diff:
                problems.append(f"{folder.name} holds other settings than the grid's {c.name}: " + ", ".join(
                    f"{k}={_fmt_value(c.settings.get(k))} (was {_fmt_value(stored['settings'].get(k))})"
                    for k in diff))
                continue
            ids = {e.episode_id for e in c.episodes}
            done = _done_ids(folder) & ids
            c.done = len(done)
            mpath = folder / "metrics.json"
            metrics_ok = mpath.exists() and json.loads(mpath.read_text()).get("all", {}).get("n") == len(ids)
            c.status = "done" if done == ids and metrics_ok else "partial" if done else "new"
            if c.status == "partial":
                c.stored_max = (stored["eval"]["p_max"], stored["eval"]["s_max"])
        if problems:
            raise SweepMismatchError(
                f"{sweep.out} holds a sweep the grid no longer describes:\n" + "\n".join(f"  - {p}" for p in problems)
                + "\nrun the original grid, choose another --out, or pass --overwrite to replace it")
    sweep.groups = make_groups(sweep.configs)
    return sweep


def make_groups(configs) -> list[Group]:
    """Configurations with equal static settings and seed share a group (a host proposer's run alone);
    p_max / s_max are the group's largest par / ser unless set. A partly finished configuration keeps the
    maxima it started with (its decisions table stays one shape)."""
    keyed: dict[tuple, list] = {}
    for c in configs:
        s = c.settings
        static = tuple((k, json.dumps(s[k])) for k in s if role_of(k) in ("static", "unclassified", "host"))
        key = (static, s["seed"], c.index if s.get("vlm") is not None else None)
        keyed.setdefault(key, []).append(c)
    subgroups: list[tuple[list, int, int]] = []
    for members in keyed.values():
        s0 = members[0].settings
        p_max = s0["p_max"] or max(c.settings["par"] for c in members)
        s_max = s0["s_max"] or max(c.settings["ser"] for c in members)
        by_max: dict[tuple, list] = {}
        for c in members:
            by_max.setdefault(c.stored_max or (p_max, s_max), []).append(c)
        subgroups += [(m, pm, sm) for (pm, sm), m in by_max.items()]
    subgroups.sort(key=lambda g: g[0][0].index)
    groups = []
    for i, (members, p_max, s_max) in enumerate(subgroups):
        s0 = members[0].settings
        n_items = sum(len(c.episodes) for c in members)
        config = eval_config(members[0].args(), n_items, p_max, s_max)
        static = {k: s0[k] for k in s0 if role_of(k) in ("static", "unclassified")}
        group = Group(f"g{i}", members, config, int(s0["seed"]), s0.get("vlm") is not None, static)
        for c in members:
            c.group = group.id
        groups.append(group)
    return groups


def describe(sweep: Sweep) -> str:
    """The expanded configurations and groups (what --dry-run prints)."""
    lines = [f"sweep {sweep.name}: {len(sweep.configs)} configurations in {len(sweep.groups)} groups "
             f"-> {sweep.out}/" + (" (replacing what is there)" if sweep.overwrite else "")]
    header = ["configuration"] + sweep.varied_keys + ["episodes", "group", "status"]
    rows = [[c.name] + [_fmt_value(c.varied[k]) for k in sweep.varied_keys] +
            [str(len(c.episodes)), c.group, c.status if c.status != "partial" else f"partial {c.done}"]
            for c in sweep.configs]
    widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]
    lines += ["  " + "  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in [header] + rows]
    lines += [f"  (the folder {old} becomes {new})" for old, new in sweep.renames.items()]
    lines.append("groups (one compiled program and one run_many call each):")
    varied_static = [k for k in sweep.varied_keys if role_of(k) in ("static", "unclassified", "run", "host")]
    for g in sweep.groups:
        todo = sum(len(c.episodes) - c.done for c in g.configs if c.status != "done")
        what = ", ".join(f"{k}={_fmt_value(g.configs[0].settings[k])}" for k in varied_static)
        lines.append(f"  {g.id}: {what + ', ' if what else ''}p_max={g.config.p_max}, s_max={g.config.s_max}, "
                     f"batch {g.config.batch_size}, seed {g.seed}{', host proposer' if g.host else ''}: "
                     f"{len(g.configs)} configurations, {todo} episodes to run")
    return "\n".join(lines)


# ---- running -------------------------------------------------------------------------------------------

class SweepProgress(cli.Progress):
    """One line on stderr: configurations done / total, the running group's episodes, elapsed time."""

    def __init__(self, n_configs: int, n_done: int, n_groups: int, enabled: bool):
        super().__init__(1, enabled)
        self.enabled = enabled
        self.n_configs, self.configs_done, self.n_groups = n_configs, n_done, n_groups
        self.group_label, self.offset = "", 0

    def start_group(self, index: int, total: int, done: int):
        self.group_label, self.total, self.offset = f"group {index + 1}/{self.n_groups}", max(total, 1), done

    def __call__(self, done, decision, active):
        if self.enabled:
            sys.stderr.write(f"\rconfigurations {self.configs_done}/{self.n_configs} | {self.group_label} "
                             + self.text(self.offset + done, decision, active))
            sys.stderr.flush()


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=str))


def _write_sweep_json(sweep: Sweep, sessions: list, complete: bool, argv) -> None:
    from ttsjax.evaluation import results as R

    doc = {"name": sweep.name, "grid_file": sweep.grid_file, "grid_format": sweep.format, "grid_text": sweep.text,
           "grid": _jsonable(sweep.raw), "command": argv, "varied_keys": sweep.varied_keys,
           "configurations": [{"index": c.index, "name": c.name, "origin": c.origin, "group": c.group,
                               "varied": c.varied, "settings": c.settings, "splits": c.splits,
                               "episodes": len(c.episodes)} for c in sweep.configs],
           "groups": [g.describe() for g in sweep.groups], "sessions": sessions, "complete": complete}
    R._write_json(sweep.out / "sweep.json", _jsonable(doc))


def _apply_renames(sweep: Sweep) -> None:
    """Move the folders of configurations whose name changed (two steps: the names may be swapped)."""
    for old, new in sweep.renames.items():
        (sweep.out / old).rename(sweep.out / f".renaming-{new}")
    for new in sweep.renames.values():
        (sweep.out / f".renaming-{new}").rename(sweep.out / new)


def _replace_old(sweep: Sweep) -> None:
    """--overwrite: delete the results folders of the sweep in `out` (and this grid's), its summary."""
    names = {c.name for c in sweep.configs} | {c["name"] for c in (sweep.old or {}).get("configurations", [])}
    for name in sorted(names):
        folder = sweep.out / name
        if folder.is_dir() and ((folder / "config.json").exists() or (folder / "episodes").is_dir()):
            shutil.rmtree(folder)
    for f in ("sweep.json", "summary.csv", "summary.md"):
        (sweep.out / f).unlink(missing_ok=True)
    for c in sweep.configs:
        c.status, c.done, c.stored_max = "new", 0, None


def run_sweep(grid, out=None, *, overwrite: bool = False, quiet: bool = True, argv=None,
              evaluators: dict | None = None, flush_every: int | None = None) -> dict:
    """Run (or continue) the sweep of grid file `grid` (or a `Sweep` from `plan`, whose out and overwrite
    then apply) in `out` (default results/sweeps/<name>). Returns
    {"out", "rows" (the summary), "metrics" {name: metrics}, "groups" (timings of this session)}.
    `evaluators`: a dict {EvalConfig: Evaluator} to reuse compiled programs across calls (tests);
    `flush_every`: write finished episodes every this many (default: the group's batch size)."""
    if isinstance(grid, Sweep):
        sweep, overwrite = grid, grid.overwrite
    else:
        sweep = plan(load_sweep(grid), out, overwrite)
    if overwrite:
        _replace_old(sweep)
        sweep.groups = make_groups(sweep.configs)
    sweep.out.mkdir(parents=True, exist_ok=True)
    _apply_renames(sweep)
    sessions = list((sweep.old or {}).get("sessions", [])) if not overwrite else []
    session = {"started": datetime.datetime.now().isoformat(timespec="seconds"), "command": argv, "groups": [],
               "interrupted": False}
    sessions.append(session)
    _write_sweep_json(sweep, sessions, False, argv)
    evaluators = {} if evaluators is None else evaluators
    metrics: dict[str, dict] = {}
    for c in sweep.configs:
        if c.status == "done":
            metrics[c.name] = json.loads((sweep.out / c.name / "metrics.json").read_text())
    progress = SweepProgress(len(sweep.configs), len(metrics), len(sweep.groups), not quiet)
    t_start = time.perf_counter()
    try:
        for gi, group in enumerate(sweep.groups):
            todo = [c for c in group.configs if c.status != "done"]
            if not todo:
                continue
            timing = _run_group(sweep, gi, group, todo, evaluators, metrics, progress, flush_every)
            session["groups"].append(timing)
            _write_sweep_json(sweep, sessions, False, argv)
            write_summary(sweep, metrics)
    except BaseException:
        session["interrupted"] = True
        session["wall_s"] = time.perf_counter() - t_start
        _write_sweep_json(sweep, sessions, False, argv)
        progress.close()
        raise
    progress.close()
    session["wall_s"] = time.perf_counter() - t_start
    _write_sweep_json(sweep, sessions, True, argv)
    rows = write_summary(sweep, metrics)
    return {"out": sweep.out, "rows": rows, "metrics": metrics, "groups": session["groups"], "sweep": sweep}


def _run_group(sweep, gi, group, todo, evaluators, metrics, progress, flush_every) -> dict:
    """One group: one `run_many` call over every missing episode of its unfinished configurations."""
    from ttsjax.evaluation import loop as EV
    from ttsjax.evaluation import results as R

    host = None
    if group.host:
        from ttsjax.cli.vlm_args import host_proposer_from_args

        host = host_proposer_from_args(todo[0].args(), run_dir=sweep.out / todo[0].name)
        ev = EV.Evaluator(group.config, host_proposer=host)
    else:
        ev = evaluators.get(group.config)
        if ev is None:
            ev = evaluators[group.config] = EV.Evaluator(group.config)
    try:
        # every configuration of the group keeps its slot in the stacked parameters (the same compiled
        # program as an uninterrupted run); only the missing episodes of unfinished ones are queued
        members = group.configs if not group.host else todo
        params = [eval_params(ev, c.args()) for c in members]
        union: dict[tuple, int] = {}          # (split, episode id) -> position in `episodes`
        episodes: list = []
        writers, remaining, items = {}, {}, []
        for ci, c in enumerate(members):
            if c.status == "done":
                continue
            folder = sweep.out / c.name
            rc = run_config(c.args(), c.splits, c.episodes, group.config, ev, host, params[ci], folder,
                            command="ttsjax sweep")
            detect = c.settings["detect_prob"]
            rc.update({"detect_prob": round(float(params[ci].detect_prob), 6) if detect is None else detect,
                       "settings": c.settings,
                       "sweep": {"name": sweep.name, "configuration": c.name, "index": c.index,
                                 "group": group.id, "out_dir": str(sweep.out)}})
            writers[ci] = R.RunWriter(folder, rc, resume=True, ignore_keys=RESUME_IGNORED, consolidate_every=0)
            done = writers[ci].done_episode_ids()
            for k, e in enumerate(c.episodes):  # random stream: the position in its run, as `ttsjax run` has it
                if e.episode_id in done:
                    continue
                u = union.setdefault((e.split, e.episode_id), len(episodes))
                if u == len(episodes):
                    episodes.append(e)
                items.append((u, ci, k))
            remaining[ci] = len(c.episodes) - len(done & {e.episode_id for e in c.episodes})
        total = sum(len(c.episodes) for c in todo)
        progress.start_group(gi, total, total - len(items))
        t0 = time.perf_counter()
        first = {}

        def on_decision(d, active, finished):
            first.setdefault("s", time.perf_counter() - t0)
            progress(finished, d, active)

        def finish(ci):
            metrics[members[ci].name] = writers.pop(ci).finalize()
            members[ci].status = "done"
            progress.configs_done += 1

        for ci in [ci for ci, n in remaining.items() if n == 0]:
            finish(ci)
        if items:
            for ci, records, table in ev.run_many(episodes, params, items, group.seed, on_decision, flush_every):
                writers[ci].append(records, table)
                remaining[ci] -= len(records)
                if remaining[ci] == 0:
                    finish(ci)
        progress(total - progress.offset, None, None)
        return {"id": group.id, "configurations": [c.name for c in todo], "episodes": len(items),
                "wall_s": time.perf_counter() - t0, "first_decision_s": first.get("s", 0.0)}
    finally:
        if host is not None:
            close_host(host, sweep.out / todo[0].name)


# ---- summary -------------------------------------------------------------------------------------------

def _split_metrics(metrics: dict, split: str) -> dict:
    return metrics.get(split) or metrics.get(split.upper()) or {}


def summary_rows(sweep: Sweep, metrics: dict) -> tuple[list[str], list[dict]]:
    """(splits, rows): one row per configuration, its varied settings then per split the metrics."""
    splits: list[str] = []
    for c in sweep.configs:
        splits += [s for s in c.splits if s not in splits]
    rows = []
    for c in sweep.configs:
        row: dict[str, Any] = {"configuration": c.name, **{k: c.varied[k] for k in sweep.varied_keys}}
        m_all = metrics.get(c.name)
        for s in splits:
            m = _split_metrics(m_all, s) if m_all is not None and s in c.splits else {}
            for key, _ in SUMMARY_METRICS:
                row[f"{s}_{key}"] = m.get(key)
            ci = m.get("SR_ci") or [None, None]
            row[f"{s}_SR_lo"], row[f"{s}_SR_hi"] = ci[0], ci[1]
            row[f"{s}_n"] = m.get("n")
        rows.append(row)
    return splits, rows


def write_summary(sweep: Sweep, metrics: dict) -> list[dict]:
    """summary.csv (full precision) and summary.md (the results/README.md style); rows of unfinished
    configurations are empty."""
    from ttsjax.evaluation import results as R

    splits, rows = summary_rows(sweep, metrics)
    keys = ["configuration", *sweep.varied_keys]
    for s in splits:
        keys += [f"{s}_{k}" for k, _ in SUMMARY_METRICS[:1]] + [f"{s}_SR_lo", f"{s}_SR_hi"]
        keys += [f"{s}_{k}" for k, _ in SUMMARY_METRICS[1:]] + [f"{s}_n"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(keys)
    for r in rows:
        w.writerow(["" if r[k] is None else _fmt_value(r[k]) if k in sweep.varied_keys else r[k] for k in keys])
    R.atomic_write(sweep.out / "summary.csv", lambda tmp: tmp.write_text(buf.getvalue()))
    R.atomic_write(sweep.out / "summary.md", lambda tmp: tmp.write_text(format_summary(sweep, splits, rows) + "\n"))
    return rows


def _md(v, digits: int = 1) -> str:
    return "" if v is None else f"{v:.{digits}f}"


def format_summary(sweep: Sweep, splits, rows) -> str:
    """The Markdown table: varied settings, then per split SR % [95 % CI], OSR, NE, SPL, collision, tokens."""
    multi = len(splits) > 1
    head = ["configuration", *sweep.varied_keys]
    for s in splits:
        p = f"{s.upper()} " if multi else ""
        head += [f"{p}SR % [95 % CI]", f"{p}OSR %", f"{p}NE m", f"{p}SPL %", f"{p}collision %",
                 f"{p}tokens/episode", f"{p}episodes"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["configuration"], *(_fmt_value(r[k]) for k in sweep.varied_keys)]
        for s in splits:
            sr = "" if r[f"{s}_SR"] is None else (
                f"{r[f'{s}_SR']:.1f} [{_md(r[f'{s}_SR_lo'])}, {_md(r[f'{s}_SR_hi'])}]")
            cells += [sr, _md(r[f"{s}_OSR"]), _md(r[f"{s}_NE"]), _md(r[f"{s}_SPL"]), _md(r[f"{s}_collision"]),
                      _md(r[f"{s}_tokens"], 0), "" if r[f"{s}_n"] is None else str(r[f"{s}_n"])]
        lines.append("| " + " | ".join(cells) + " |")
    c0 = sweep.configs[0].settings
    lines.append(f"\nSweep `{sweep.name}` ({sweep.grid_file}): {len(sweep.configs)} configurations in "
                 f"{len(sweep.groups)} groups; physics `{c0['engine']}`, {c0['resolution']}² views, seed "
                 f"{c0['seed']} unless varied. Intervals are bootstrap 95 % (1,000 resamples).")
    return "\n".join(lines)


# ---- the command ---------------------------------------------------------------------------------------

def cmd_sweep(args) -> int:
    """`ttsjax sweep GRID [--out DIR] [--overwrite] [--dry-run] [--quiet]` (wired in cli.py)."""
    from ttsjax.evaluation.results import ConfigMismatchError
    from ttsjax.policy import proposers as P

    argv = ["ttsjax", "sweep", str(args.grid)] + (["--out", str(args.out)] if args.out else []) + [
        f"--{k.replace('_', '-')}" for k in ("overwrite", "dry_run", "quiet") if getattr(args, k)]
    sweep = None
    try:
        sweep = plan(load_sweep(args.grid), args.out, args.overwrite)
        if args.dry_run:
            print(describe(sweep))
            return 0
        result = run_sweep(sweep, quiet=args.quiet, argv=argv)
    except (SweepError, ConfigMismatchError, FileExistsError) as e:
        raise cli.CliError(str(e)) from None
    except KeyboardInterrupt:
        print(f"\ninterrupted: finished episodes are kept in {sweep.out if sweep else 'the sweep folder'}/; "
              "run the same command to continue", file=sys.stderr)
        return 130
    except P.ProposerUnavailable as e:
        print(f"\nthe proposer is unavailable ({e}); finished episodes are kept in {sweep.out}/; run the same "
              "command to continue", file=sys.stderr)
        return 3
    print((sweep.out / "summary.md").read_text().rstrip())
    ran = sum(g["episodes"] for g in result["groups"])
    wall = sum(g["wall_s"] for g in result["groups"])
    print(f"\n{len(sweep.configs)} configurations; {ran} episodes evaluated in {wall:.1f} s this time; "
          f"results in {sweep.out}/")
    return 0
