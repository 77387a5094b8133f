"""`ttsjax run`'s options -> episodes, `EvalConfig`, `EvalParams` and the config.json dict. `ttsjax run` and
every configuration of `ttsjax sweep` go through these functions, so a sweep configuration is exactly the run
of the same settings. `args` is anything with the `RunOptions` attributes (an argparse namespace, a
`RunOptions`); errors are `SettingsError`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

from ttsjax.evaluation.options import OPTIONS, SettingsError

CI_SPLITS = ("ci_ts", "ci_uo", "ci_um")
SPLIT_ALIASES = {"ci": CI_SPLITS, "all": ("ts", "uo", "um")}


def resolve_splits(text: str | None) -> list[str]:
    """Split names of a comma-separated --split value (None: "ci"), aliases expanded; SettingsError lists the
    valid ones and says how to run a file of your own."""
    from ttsjax.world import episodes as E

    names: list[str] = []
    for part in [s.strip() for s in ("ci" if text is None else text).split(",") if s.strip()]:
        names += list(SPLIT_ALIASES.get(part, (part,)))
    for n in names:
        if n not in E.SPLITS:
            raise SettingsError(str(E.unknown_split(n, SPLIT_ALIASES)))
    if not names:
        raise SettingsError("--split is empty")
    return names


def load_episodes(args) -> tuple[list[str], list]:
    """(split names, episodes): every split of `args.split`, the first `args.episodes` of each; with
    `args.episodes_file`, the episodes of that file (and the maps of `args.maps`), grouped by their split field.
    The maps they fly in are read here too (cached, so the evaluator reads them again for free): a malformed
    episode or map file raises its `SceneFormatError` before a run writes anything."""
    from ttsjax.world import episodes as E
    from ttsjax.world import maps, sources

    file, maps_path = getattr(args, "episodes_file", None), getattr(args, "maps", None)
    if file is not None:
        wanted = None if args.split is None else [s.strip() for s in args.split.split(",") if s.strip()]
        splits, eps = sources.select(sources.read_episodes(file, maps_path), wanted, args.episodes, where=file)
    else:
        if maps_path is not None:
            raise SettingsError("--maps gives the maps of an episode file of your own (--episodes FILE); the "
                                "built-in splits fly in the committed maps")
        splits = resolve_splits(args.split)
        eps = []
        for s in splits:
            chosen = E.load_split(s)
            eps += chosen[: args.episodes] if args.episodes else chosen
    for e in {e.scene: e for e in eps}.values():
        maps.episode_map(e)
    return splits, eps


def eval_config(args, n_items: int, p_max: int | None = None, s_max: int | None = None, devices: int = 1):
    """The static `EvalConfig` of the options (p_max / s_max default to par / ser); its validators raise
    ValueError (or KeyError) naming the bad value. The batch is at most the items, padded up to a multiple of
    `devices` (the slot axis is split over them; a padding slot holds no episode)."""
    from ttsjax.evaluation import loop as EV
    from ttsjax.evaluation import protocol

    rules = protocol.config_overrides(args.protocol, {k: getattr(args, k, None) for k in PROTOCOL_OPTIONS})
    return EV.EvalConfig(
        proposer=args.proposer, p_max=p_max or args.par, s_max=s_max or args.ser, safety=args.safety,
        goal_mode=args.goal_mode, safety_notice=not args.no_safety_notice,
        depth_backend=args.depth_backend, resolution=args.resolution, engine=args.engine,
        decision_time=args.decision_time, max_decisions=args.max_decisions,
        batch_size=-(-min(args.batch_size, max(n_items, 1)) // devices) * devices, **rules)


# The options whose unset value (None) means "the protocol's" (`ttsjax.evaluation.protocol`), else EvalConfig's.
PROTOCOL_OPTIONS = ("assistant", "detector", "perception", "no_progress_rule", "streams", "tail", "flight_chunk")


def detector_knobs(args) -> tuple[dict, list[str]]:
    """({DetectorParams field: value}, problems) of `args.detector_param` (a list of "NAME=VALUE" strings, from
    `--detector-param`): each name a `DetectorParams` field, each value a finite number in the field's range."""
    import math

    from ttsjax.evaluation.options import range_problem
    from ttsjax.sim.detector import detector_knob_ranges

    ranges = detector_knob_ranges()
    knobs, problems = {}, []
    for item in getattr(args, "detector_param", None) or []:
        name, eq, text = str(item).partition("=")
        name = name.strip()
        if not eq or name not in ranges:
            problems.append(f"--detector-param {item!r}: expected NAME=VALUE with NAME one of {', '.join(ranges)}")
            continue
        try:
            value = float(text)
        except ValueError:
            problems.append(f"--detector-param {name} must be a number, got {text!r}")
            continue
        if not math.isfinite(value):
            problems.append(f"--detector-param {name} must be finite, got {text!r}")
        elif problem := range_problem(value, f"--detector-param {name}", **ranges[name]):
            problems.append(problem)
        else:
            knobs[name] = value
    return knobs, problems


def knob_file(args) -> tuple[dict, list[str]]:
    """({knob name: value}, problems) of the knob set a run applies (`ttsjax.evaluation.knobs`): the file or
    built-in set of `args.surrogate_params` (`--surrogate-params`, e.g. the fitted_knobs.json that `ttsjax
    calibrate` writes), else its protocol's ("paper_single_pass" under baseline). Problems: the file's
    (unreadable, an unknown knob, a value out of range) and combinations no run can make with a named file
    (surrogate knobs with another proposer or a real VLM, knobs `--reflection neutral` or `noop` sets); the
    protocol's own set gives such a run its detector knobs only, and the reflection regime wins over it."""
    from ttsjax.evaluation import knobs as K
    from ttsjax.evaluation import protocol
    from ttsjax.policy import proposers as P

    path = getattr(args, "surrogate_params", None)
    surrogate_run = getattr(args, "proposer", "surrogate") == "surrogate" and not getattr(args, "vlm", None)
    regime = P.REFLECTION_REGIMES.get(getattr(args, "reflection", "helps"), {})
    if not path:
        try:
            values = protocol.default_knobs(getattr(args, "protocol", protocol.DEFAULT_PROTOCOL), surrogate_run)
        except (K.KnobFileError, ValueError) as e:
            return {}, [f"--protocol: {e}"]
        return {k: v for k, v in values.items() if k.split(".", 1)[1] not in regime}, []
    try:
        values = K.read_knob_file(path)
    except K.KnobFileError as e:
        return {}, [f"--surrogate-params: {e}"]
    problems = []
    surrogate = sorted(k for k in values if k.startswith("surrogate."))
    if surrogate and not surrogate_run:
        problems.append(f"--surrogate-params {path}: sets {surrogate[0]}, a knob of the surrogate VLM; it needs "
                        "--proposer surrogate and no --vlm")
    clash = [k for k in surrogate if k.split(".", 1)[1] in regime]
    if clash:
        problems.append(f"--surrogate-params {path}: sets {', '.join(clash)}, which --reflection "
                        f"{args.reflection} sets too (use one or the other)")
    return values, problems


def value_problems(args, cli_names: bool = True) -> list[str]:
    """Range checks of the numbers (from the `RunOptions` metadata) and combinations no run can make; option
    names as `--max-speed`, or as grid keys `max_speed`. Runs before anything is built or written."""
    name = (lambda d: "--" + d.replace("_", "-")) if cli_names else (lambda d: d)
    out = [p for key, o in OPTIONS.items() if (p := o.problem(getattr(args, key, None), name(key)))]
    out += detector_knobs(args)[1]
    out += knob_file(args)[1]
    if getattr(args, "vlm", None) == "openai":
        from ttsjax.policy.vlm import endpoints, factory

        try:
            if (dup := endpoints.duplicate_url(factory.base_urls(args))) is not None:
                out.append(f"{name('base_url')} {dup} is given twice (the same server)")
        except ValueError as e:
            out.append(f"{name('base_url')}: {e}")
    if getattr(args, "vlm", None) is not None and args.safety == "geometric":
        # the geometric term scores against obstacle geometry, which never reaches a host proposer's step
        out.append(f"{name('vlm')} cannot be combined with {name('safety')} geometric (a real VLM's candidates "
                   "are scored without obstacle geometry); use paper or corridor")
    return out


def eval_params(ev, args):
    """The traced `EvalParams` of the options for evaluator `ev` (reflection regime, score, speed, detector;
    `args.surrogate` {field: value} and `args.detect_prob` when a sweep sets them). The run's knob set
    (`knob_file`: `--surrogate-params`, else the protocol's) sets its knobs over the built-in defaults and the
    reflection regime; an explicitly set `--detect-prob`, `--false-stop-prob` or `--detector-param` (or a
    sweep's surrogate.<field>) wins over it."""
    import jax.numpy as jnp

    from ttsjax.evaluation import knobs as K
    from ttsjax.policy import proposers as P

    params = ev.default_params(args.par, args.ser)
    if args.proposer == "surrogate" and args.reflection != "helps" and params.proposer is not None:
        params = params.replace(proposer=params.proposer.replace(**P.REFLECTION_REGIMES[args.reflection]))
    from_file, problems = knob_file(args)
    if problems:
        raise SettingsError(problems[0])
    file_stops = {k.split(".", 1)[1]: v for k, v in from_file.items()
                  if k.split(".", 1)[1] in K.STOP_FIELDS and k.startswith("detector.")}
    params = K.apply_knobs(params, {k: v for k, v in from_file.items() if k.split(".", 1)[1] not in file_stops})
    prop = params.proposer
    knobs = getattr(args, "surrogate", None) or {}
    if knobs:
        prop = prop.replace(**{k: jnp.float32(v) for k, v in knobs.items()})
    from ttsjax.evaluation import protocol

    preset = protocol.param_defaults(args.protocol)
    stops = {}
    for key in ("detect_prob", "false_stop_prob"):   # set > the knob file's > the protocol's > the default
        value = getattr(args, key, None)
        value = file_stops.get(key, preset.get(key)) if value is None else value
        stops[key] = getattr(params, key) if value is None else jnp.float32(value)
    detector = params.detector.replace(**{k: jnp.float32(v) for k, v in detector_knobs(args)[0].items()})
    return params.replace(
        proposer=prop, max_speed=jnp.float32(args.max_speed), **stops, detector=detector,
        score=params.score.replace(weights=jnp.asarray(args.weights, jnp.float32), alpha=jnp.float32(args.alpha),
                                   roi=jnp.float32(args.roi)))


def checkpoint_info(proposer) -> dict | None:
    """A learned proposer's checkpoint folder, its model.json and greedy flag (None for other proposers)."""
    if not hasattr(proposer, "checkpoint_dir"):
        return None
    folder = proposer.checkpoint_dir
    if folder is None:
        from ttsjax.policy.learned.train import DEFAULT_CHECKPOINT_DIR as folder
    meta = Path(folder) / "model.json"
    return {"dir": str(folder), "model": json.loads(meta.read_text()) if meta.exists() else None,
            "greedy": getattr(proposer, "greedy", None)}


def ids_hash(ids) -> str:
    """16 hex digits naming an ordered list of episode ids."""
    return hashlib.sha1("\n".join(ids).encode()).hexdigest()[:16]


def params_dict(params) -> dict | None:
    """Scalar proposer knobs for config.json; a learned proposer's network weights are named by its checkpoint."""
    if params is None or not dataclasses.is_dataclass(params):
        return None
    return {f.name: float(getattr(params, f.name)) for f in dataclasses.fields(params)}


def run_config(args, splits, eps, config, ev, host, params, out, command: str = "ttsjax run") -> dict:
    """config.json of a run: everything needed to rerun it (docs/results.md)."""
    return {
        "command": command, "splits": splits, "episodes_per_split": args.episodes,
        "episode_ids_hash": ids_hash([e.episode_id for e in eps]), "par": args.par, "ser": args.ser,
        "weights": args.weights, "alpha": args.alpha, "roi": args.roi, "reflection": args.reflection,
        "max_speed": args.max_speed, "protocol": args.protocol,
        "false_stop_prob": float(params.false_stop_prob), "detect_prob": float(params.detect_prob),
        "detector_params": params_dict(params.detector), "seed": args.seed,
        "eval": dataclasses.asdict(config), "proposer_params": params_dict(params.proposer),
        "vlm": host.settings() if host is not None and hasattr(host, "settings") else None,
        "checkpoint": checkpoint_info(ev.proposer),
        "resume": args.resume, "overwrite": args.overwrite, "out_dir": str(out),
        **world_section(eps, getattr(args, "maps", None)),
        **knob_file_record(args),
    }


def world_section(eps, maps_option=None) -> dict:
    """config.json's record of the episode files and maps a run reads (`ttsjax.world.sources.record`):
    "world" (content hashes, compared on resume) and "world_paths" (where they were; not compared)."""
    from ttsjax.world import sources

    world, paths = sources.record(eps, maps_option)
    return {"world": world, "world_paths": paths}


def resume_problems(out, config: dict) -> list[str]:
    """Why `config` cannot resume the run in `out`, file by file (an episode file or map that changed, or
    other episode files): empty if nothing there, or nothing of the world differs."""
    from ttsjax.world import sources

    path = Path(out) / "config.json"
    try:
        stored = json.loads(path.read_text())
    except (OSError, ValueError):
        return []
    return sources.changes(stored, config) if isinstance(stored, dict) else []


def knob_file_record(args) -> dict:
    """config.json's record of the knob set a run applied: {"surrogate_params_file": the file or built-in set,
    "surrogate_params_from": "--surrogate-params" or "protocol <name>", "surrogate_params_knobs": the knobs it
    set} (the resolved values of every knob are in "proposer_params", "detector_params", "detect_prob" and
    "false_stop_prob")."""
    from ttsjax.evaluation import protocol

    path = getattr(args, "surrogate_params", None)
    name = getattr(args, "protocol", protocol.DEFAULT_PROTOCOL)
    return {"surrogate_params_file": str(path) if path else protocol.knob_set(name),
            "surrogate_params_from": "--surrogate-params" if path else f"protocol {name}",
            "surrogate_params_knobs": knob_file(args)[0]}


def close_host(host, out) -> None:
    """Close a host proposer and write its counts next to its results.

    `host.run_summary(ids)` (the run's counts, computed from its call record for the episodes in the results:
    every session of the run, `ttsjax.policy.vlm.tally`) goes to metrics.json's "vlm" section and, with this
    session's `host.stats()` (its parse counters and HTTP statistics), to vlm_stats.json. A session that
    answered no call (a run refused for an existing folder or another config, a resume with nothing left)
    writes nothing: what the earlier sessions wrote stays."""
    if host is None:
        return
    session = host.stats() if hasattr(host, "stats") else None
    if hasattr(host, "close"):
        host.close()  # first: the record's last gzip member is then complete when it is read back
    if session is None or not getattr(host, "calls_answered", 1):
        return
    from ttsjax.evaluation import results

    out = Path(out)
    summary = None
    if hasattr(host, "run_summary"):
        eps, _, _ = results.read_run(out)
        summary = host.run_summary(set(eps.column("episode_id").to_pylist()) if eps is not None else set())
    if summary is not None:
        results.merge_metrics_section(out, "vlm", summary)
    out.mkdir(parents=True, exist_ok=True)
    results.write_json(out / "vlm_stats.json", results.jsonable({**session, "run": summary}))
