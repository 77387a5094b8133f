"""What a grid file says: reading .toml / .yaml, the keys a grid may set (generated from `RunOptions`), coercing
and validating values, expanding [fixed] / [grid] / [[include]] into configurations (`GridError` lists every
problem found), and `load_sweep`."""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import functools
import itertools
import json
import math
import re
from pathlib import Path

from ttsjax.evaluation import runspec
from ttsjax.evaluation.options import OPTIONS, Option, SettingsError, range_problem
from ttsjax.sweep.errors import GridError

try:
    import tomllib
except ImportError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

SWEEP_LEVEL = tuple(k for k, o in OPTIONS.items() if o.role == "sweep")   # `ttsjax run` options a grid cannot set
TOP_LEVEL = ("name", "description", "fixed", "grid", "include")
# config.json keys that do not change any episode's result: not compared when a configuration resumes
# ("world_paths": where the episode and map files were; their contents, "world", are compared)
RESUME_IGNORED = frozenset({"resume", "overwrite", "out_dir", "notes", "sweep", "eval.batch_size",
                            "world_paths"})
# configurations a grid may expand to (`ttsjax sweep --max-configurations` raises it); checked on the list
# lengths before expanding: a 10^6-configuration grid took minutes just to validate and print
MAX_CONFIGURATIONS = 10_000


# ---- the keys a grid may set ---------------------------------------------------------------------------

@functools.lru_cache(maxsize=1)
def run_options() -> dict[str, Option]:
    """Every key a grid may set: the `RunOptions` fields but the sweep-level ones (`ttsjax run`'s options,
    then p_max and s_max). `surrogate.<field>` and `detector.<field>` keys are handled apart (`knob_ranges`)."""
    return {k: o for k, o in OPTIONS.items() if o.role != "sweep"}


@functools.lru_cache(maxsize=1)
def surrogate_ranges() -> dict[str, dict]:
    """{field: valid range} of the `surrogate.<field>` keys (metadata of the `SurrogateParams` fields)."""
    from ttsjax.policy import proposers

    return proposers.knob_ranges()


def surrogate_fields() -> tuple[str, ...]:
    return tuple(surrogate_ranges())


def surrogate_default(key: str) -> float:
    """The `SurrogateParams` default of a `surrogate.<field>` key."""
    from ttsjax.policy import proposers

    return float(getattr(proposers.SurrogateParams(), key[len("surrogate."):]))


@functools.lru_cache(maxsize=1)
def detector_ranges() -> dict[str, dict]:
    """{field: valid range} of the `detector.<field>` keys (metadata of the `DetectorParams` fields: the knobs
    of the "baseline" stop detector, the ones `ttsjax run --detector-param NAME=VALUE` sets)."""
    from ttsjax.sim.detector import detector_knob_ranges

    return detector_knob_ranges()


def detector_fields() -> tuple[str, ...]:
    return tuple(detector_ranges())


# `<family>.<field>` keys: the traced knobs of a parameter dataclass, each with its valid range (field metadata)
KNOB_FAMILIES = {"surrogate": ("SurrogateParams", surrogate_ranges), "detector": ("DetectorParams", detector_ranges)}


def knob_family(key) -> str | None:
    """"surrogate" / "detector" for a `surrogate.<...>` / `detector.<...>` key (a known field or not), else None."""
    if isinstance(key, str) and "." in key and key.split(".", 1)[0] in KNOB_FAMILIES:
        return key.split(".", 1)[0]
    return None


def knob_ranges(family: str) -> dict[str, dict]:
    return KNOB_FAMILIES[family][1]()


def knob_default(key: str, protocol_name: str | None = None) -> float:
    """The value a run takes for a `surrogate.<field>` / `detector.<field>` key it does not set: its protocol's
    knob set's (`protocol.default_knobs`, e.g. the baseline's fit to the paper's single pass), else the
    `SurrogateParams` / `DetectorParams` default. An unknown protocol: the dataclass default (the value checks
    report the protocol)."""
    if protocol_name is not None:
        from ttsjax.evaluation import knobs as K
        from ttsjax.evaluation import protocol

        try:
            values = protocol.default_knobs(protocol_name)
        except (K.KnobFileError, ValueError, KeyError):
            values = {}
        if key in values:
            return float(values[key])
    if knob_family(key) == "detector":
        from ttsjax.sim.detector import DetectorParams

        return float(getattr(DetectorParams(), key[len("detector."):]))
    return surrogate_default(key)


def role_of(key: str) -> str:
    if knob_family(key):
        return "traced"
    return run_options()[key].role


def _suggest(key: str) -> str:
    family = knob_family(key)
    if family:
        field, fields = key[len(family) + 1:], tuple(knob_ranges(family))
        near = difflib.get_close_matches(field, fields, n=1)
        if near:
            return f"; did you mean {family}.{near[0]}?"
        if field in run_options():      # detector.detect_prob: an option of its own
            return f"; did you mean {field}?"
        return f"; {KNOB_FAMILIES[family][0]} fields: {', '.join(fields)}"
    candidates = list(run_options()) + [f"{f}.{k}" for f in KNOB_FAMILIES for k in knob_ranges(f)]
    near = difflib.get_close_matches(key.replace("-", "_"), candidates, n=1, cutoff=0.6)
    return f"; did you mean {near[0]}?" if near else ""


def _key_problem(key) -> str | None:
    if not isinstance(key, str):
        return f"key {key!r} is not a string"
    if key in SWEEP_LEVEL:
        return f"{key} is an option of the sweep itself, not of a configuration (give it on the command line)"
    if key in run_options():
        return None
    family = knob_family(key)
    if family and key[len(family) + 1:] in knob_ranges(family):
        return None
    return f"unknown key {key!r}{_suggest(key)}"


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _type_name(v) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
            dict: "a table", type(None): "null"}.get(type(v), type(v).__name__)


def _coerce(key: str, v):
    """(value in canonical form, None) or (None, what is wrong)."""
    family = knob_family(key)
    if family:
        if not _number(v) or not math.isfinite(v):
            return None, f"expected a finite number, got {v!r} ({_type_name(v)})"
        problem = range_problem(float(v), key, **knob_ranges(family)[key[len(family) + 1:]])
        return (None, problem) if problem else (float(v), None)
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
        if ok and (problem := opt.problem(v, key, ranges=False)):
            return None, problem
        v = float(v) if ok else v
    elif kind == "weights":
        if not (isinstance(v, (list, tuple)) and len(v) == 3 and all(_number(x) for x in v)):
            return None, f"weights must be 3 numbers [w_obs, w_tar, w_prog], got {v!r}"
        if problem := opt.problem(v, key):
            return None, problem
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
    return dict(bool="true or false", posint="an integer >= 1", int="an integer", float="a number",
                weights="3 numbers", str="a string")[opt.kind]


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
    import yaml

    try:
        raw = tomllib.loads(text) if fmt == "toml" else yaml.load(text, Loader=_unique_key_loader())
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as e:
        raise GridError([f"cannot parse as {fmt.upper()}: {' '.join(str(e).split())}"], path) from None
    raw = {} if raw is None else raw
    if not isinstance(raw, dict):
        raise GridError([f"the top level must be a table of keys, got {_type_name(raw)}"], path)
    return raw, text, fmt


@functools.lru_cache(maxsize=1)
def _unique_key_loader():
    """yaml.SafeLoader refusing a key repeated in one mapping (plain YAML keeps the last one silently)."""
    import yaml

    def mapping(loader, node, deep=False):
        keys = [loader.construct_object(k, deep=deep) for k, _ in node.value]
        for i, key in enumerate(keys):
            if key in keys[:i]:
                raise yaml.constructor.ConstructorError("while constructing a mapping", node.start_mark,
                                                        f"found duplicate key {key!r}", node.value[i][0].start_mark)
        return yaml.SafeLoader.construct_mapping(loader, node, deep)

    return type("UniqueKeyLoader", (yaml.SafeLoader,), {"construct_mapping": mapping})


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
        """The settings as a `ttsjax run` argument namespace (what the shared builders take): `surrogate.<field>`
        keys as `surrogate` {field: value}, `detector.<field>` keys as `ttsjax run`'s `--detector-param`
        NAME=VALUE strings (repr: the float reads back exactly)."""
        plain = {k: v for k, v in self.settings.items() if not knob_family(k)}
        knobs = {k[len("surrogate."):]: v for k, v in self.settings.items() if knob_family(k) == "surrogate"}
        detector = [f"{k[len('detector.'):]}={v!r}" for k, v in self.settings.items() if knob_family(k) == "detector"]
        return argparse.Namespace(**plain, surrogate=knobs, detector_param=detector, out=None, resume=True,
                                  overwrite=False, quiet=True, **extra)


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
    """TOML reads `surrogate.p_correct = 0.4` as a table {"surrogate": {"p_correct": 0.4}}: flatten it (and
    `detector.px50 = 24`; `detector = "baseline"`, a string, stays the `detector` option)."""
    flat = {}
    for key, value in (entries if isinstance(entries, dict) else {}).items():
        nested = key in KNOB_FAMILIES and isinstance(value, dict)
        flat.update({f"{key}.{k}": v for k, v in value.items()} if nested else {key: value})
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
        if args.episodes_file is None:        # the split names of an episode file are checked when it is read
            runspec.resolve_splits(args.split)
    except SettingsError as e:
        out.append(str(e).replace("--split", "split"))
    try:
        runspec.eval_config(args, 1, max(args.p_max or 1, args.par), max(args.s_max or 1, args.ser))
    except (ValueError, KeyError) as e:
        out.append(str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e))
    out += runspec.value_problems(args, cli_names=False)
    return out


def _combination_problems(settings: dict) -> list[str]:
    """Problems of a combination of valid values."""
    out = []
    for key, top in (("par", "p_max"), ("ser", "s_max")):
        if settings[top] is not None and settings[key] > settings[top]:
            out.append(f"{key}={settings[key]} exceeds {top}={settings[top]}")
    knobs = [k for k in settings if knob_family(k) == "surrogate"]
    host = settings.get("vlm") is not None
    regime = settings["reflection"]
    if regime != "helps" and (settings["proposer"] != "surrogate" or host):
        out.append(f"reflection={regime!r} is a regime of the surrogate VLM; it needs proposer='surrogate' and no vlm")
    if knobs and (settings["proposer"] != "surrogate" or host):
        out.append(f"{', '.join(knobs)}: knobs of the surrogate VLM; they need proposer='surrogate' and no vlm")
    if knobs and regime != "helps":
        from ttsjax.policy import proposers as P

        sets = P.REFLECTION_REGIMES.get(regime, {})
        clash = [k for k in knobs if k[len("surrogate."):] in sets]
        if clash:
            out.append(f"reflection={regime!r} sets {', '.join(sorted(sets))}; "
                       f"{', '.join(clash)} contradicts it (set one or the other)")
    detector_knobs = [k for k in settings if knob_family(k) == "detector"]
    if detector_knobs:
        from ttsjax.evaluation import protocol

        try:
            detector = protocol.config_overrides(settings["protocol"], {"detector": settings["detector"]})["detector"]
        except ValueError:
            detector = None        # an unknown protocol: reported by the value checks
        if detector is not None and detector != "baseline":
            out.append(f"{', '.join(detector_knobs)}: knobs of the baseline stop detector; they need "
                       f"detector='baseline' (this configuration's detector is {detector!r})")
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
    shown = ", ".join(f"{k}={fmt_value(settings[k])}" for k in varied if k in settings)
    return f" ({shown})" if shown else ""


def expand(raw: dict, source=None, max_configurations: int = MAX_CONFIGURATIONS
           ) -> tuple[str, list[Configuration], list[str]]:
    """(name, configurations, varied keys) of a parsed grid; GridError lists every problem found, and refuses
    a grid of more than `max_configurations` before expanding it."""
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
    # a grid that reads an episode file anywhere: its split values are that file's, checked when it is read
    own_file = {"episodes_file": "-"} if any("episodes_file" in e for e in [fixed, grid, *includes]) else {}

    def check_values(where, entries):
        # each place is reported (the labels differ); `seen` only keeps the configurations from repeating them
        for key, vals in entries.items():
            for i, v in enumerate(vals if where == "grid" else [vals]):
                for p in _value_problems_of({**_defaults(), key: v, **own_file}):
                    label = f"{where}.{key}[{i}]" if where == "grid" else f"{where}.{key}"
                    seen.add(p)
                    problems.append(f"{label}: {p}")

    size = math.prod(len(v) for v in grid.values()) * bool(grid or not includes) + len(includes)
    if size > max_configurations:
        lengths = " x ".join(f"{len(v)} {k}" for k, v in grid.items()) + f" + {len(includes)} included"
        raise GridError([f"the grid expands to {size:,} configurations ({lengths}), more than the "
                         f"{max_configurations:,} allowed: split it or raise --max-configurations"] + problems, source)
    check_values("fixed", fixed)
    check_values("grid", grid)
    for i, inc in enumerate(includes):
        check_values(f"include[{i}]", inc)
    if problems:
        raise GridError(problems, source)
    varied = list(grid)
    for inc in includes:
        varied += [k for k in inc if k not in varied]
    # a surrogate or detector knob set only by some configurations takes, in the others, the value their run
    # flies (their protocol's knob set's, else the built-in default), so that every configuration states its
    # value (summary columns, duplicate detection)
    unset = [k for k in varied if knob_family(k) and k not in base]

    def entry(settings: dict) -> dict:
        return {**settings, **{k: knob_default(k, settings.get("protocol")) for k in unset if k not in settings}}

    entries: list[tuple[str, dict]] = []
    if grid or not includes:
        keys = list(grid)
        for combo in itertools.product(*(grid[k] for k in keys)):
            entries.append(("grid", entry({**base, **dict(zip(keys, combo))})))
    entries += [(f"include[{i}]", entry({**base, **inc})) for i, inc in enumerate(includes)]
    configs = []
    first: dict[str, int] = {}
    for index, (origin, settings) in enumerate(entries):
        if settings.get("episodes_file") is None:
            settings = {**settings, "split": ",".join(runspec.resolve_splits(settings["split"]))}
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


def fmt_value(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, list):
        return ",".join(fmt_value(x) for x in v)
    return str(v)


def config_name(index: int, varied: dict, width: int = 3) -> str:
    """Results folder of a configuration: `c007_par3_ser2_safety-corridor` (index, then the varied values)."""
    parts = []
    for key, v in varied.items():
        k = key.split(".")[-1]
        # a number's exponent sign: 1e+06 -> 1e06 (the sanitising below would turn "+" into "-": 1e-06)
        s = f"{k}{fmt_value(v).replace('e+', 'e')}" if _number(v) else f"{k}-{fmt_value(v).replace(',', '-')}"
        parts.append(re.sub(r"[^A-Za-z0-9._-]+", "-", s))
    slug = "_".join(parts)[:96].rstrip("-_.")
    return f"c{index:0{width}d}" + (f"_{slug}" if slug else "")


def load_sweep(path, max_configurations: int = MAX_CONFIGURATIONS) -> Sweep:
    """Parse, expand and validate a grid file (no compile, no physics, nothing written); a grid of more than
    `max_configurations` is refused before it is expanded."""
    raw, text, fmt = read_grid_file(path)
    name, configs, varied = expand(raw, path, max_configurations)
    for c in configs:
        c.splits, c.episodes = runspec.load_episodes(c.args())
    return Sweep(name=name, grid_file=str(path), format=fmt, text=text, raw=raw, configs=configs,
                 varied_keys=varied)

