"""`ttsjax` command line: `ttsjax run` (the evaluator), `ttsjax sweep` (a grid of runs, docs/sweep.md),
`ttsjax rescore` and `ttsjax scene ...` (look at the world).

`ttsjax run` with no arguments evaluates the built-in default: the `ci` subsets of the three splits with the
surrogate VLM at Par 3, Ser 2, and prints the table in the paper's layout.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import sys
import time
from pathlib import Path

CI_SPLITS = ("ci_ts", "ci_uo", "ci_um")
SPLIT_ALIASES = {"ci": CI_SPLITS, "all": ("ts", "uo", "um")}


class CliError(Exception):
    """A user error: printed without a traceback, exit code 2."""


def _setup_jax():
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    cache = os.environ.get("TTSJAX_JAX_CACHE", str(Path.home() / ".cache" / "ttsjax" / "jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _floats(text: str, n: int, name: str):
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name} must be {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"{name} must be {n} comma-separated numbers, got {text!r}")
    return vals


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def add_run_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("run", help="evaluate episodes (default: the ci subsets, surrogate VLM, Par 3 Ser 2)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--split", default="ci", help="split name(s), comma-separated: ts, uo, um, ci_ts, ..., "
                   "or 'ci' (= ci_ts,ci_uo,ci_um) or 'all' (= ts,uo,um)")
    p.add_argument("--episodes", type=_positive_int, default=None, help="first N episodes of each split")
    p.add_argument("--proposer", default="surrogate",
                   help="surrogate, random, fixed, straight, cma (sampled), cma_greedy (docs/learned.md)")
    p.add_argument("--par", type=_positive_int, default=3, help="parallel candidates N")
    p.add_argument("--ser", type=_positive_int, default=2, help="serial refinement rounds M (1 = none)")
    p.add_argument("--safety", default="paper", help="paper, corridor, geometric")
    p.add_argument("--goal-mode", default="oracle", help="oracle, bearing, estimate")
    p.add_argument("--weights", type=lambda s: _floats(s, 3, "--weights"), default=[0.5, 0.3, 0.2],
                   help="w_obs,w_tar,w_prog")
    p.add_argument("--alpha", type=float, default=10.0, help="progress scale alpha, metres")
    p.add_argument("--roi", type=float, default=0.5, help="central fraction of each depth view for d_safe")
    p.add_argument("--assistant", default="L1", help="L1, L2, L3, none")
    p.add_argument("--no-safety-notice", action="store_true", help="omit the safety notice from the first prompt")
    p.add_argument("--reflection", default="helps", choices=["helps", "neutral"],
                   help="surrogate refinement regime")
    p.add_argument("--depth-backend", default="jax", help="jax or mujoco")
    p.add_argument("--resolution", type=_positive_int, default=16, help="depth view size (square)")
    p.add_argument("--engine", default="mjx", help="flight physics: mjx (default) or rigid")
    p.add_argument("--max-decisions", type=_positive_int, default=200)
    p.add_argument("--max-speed", type=float, default=2.0, help="flight speed cap, m/s")
    p.add_argument("--decision-time", type=float, default=5.0, help="seconds flown per decision")
    p.add_argument("--false-stop-prob", type=float, default=0.0,
                   help="probability that a visible look-alike distractor triggers a stop")
    p.add_argument("--batch-size", type=_positive_int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="results folder (default results/runs/<time>)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    from ttsjax.cli.vlm_args import add_vlm_arguments

    add_vlm_arguments(p)
    p.set_defaults(func=cmd_run)
    return p


def _resolve_splits(text: str) -> list[str]:
    from ttsjax.world import episodes as E

    names: list[str] = []
    for part in [s.strip() for s in text.split(",") if s.strip()]:
        names += list(SPLIT_ALIASES.get(part, (part,)))
    for n in names:
        if n not in E.SPLITS:
            raise CliError(f"unknown split {n!r}; valid: {', '.join(list(E.SPLITS) + list(SPLIT_ALIASES))}")
    if not names:
        raise CliError("--split is empty")
    return names


class Progress:
    """A one-line progress bar on stderr: episodes finished, decision index of the running batch."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.enabled, self.t0 = total, enabled and total > 0, time.perf_counter()

    def text(self, done: int, decision, active) -> str:
        frac = done / self.total
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        extra = f" decision {decision:3d}, {active} flying" if decision is not None else ""
        return f"[{bar}] {done}/{self.total} episodes{extra}  {time.perf_counter() - self.t0:6.1f}s "

    def __call__(self, done: int, decision, active):
        if not self.enabled:
            return
        sys.stderr.write("\r" + self.text(done, decision, active))
        sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")


def _cell(m: dict, key: str) -> str:
    return "  n/a" if m.get(key) is None else f"{m[key]:5.1f}"


def format_table(metrics: dict, splits, label: str) -> str:
    """The paper's layout: one row, NE / SR / OSR / SPL per split."""
    head = f"| {'method':<28} |" + "".join(f" {s.upper():>7} NE | {'SR':>5} | {'OSR':>5} | {'SPL':>5} |"
                                            for s in splits)
    rule = "|" + "-" * 30 + "|" + "------------|-------|-------|-------|" * len(splits)
    cells = []
    for s in splits:
        m = metrics.get(s.upper()) or metrics.get(s) or {}
        cells.append(f" {_cell(m, 'NE'):>10} | {_cell(m, 'SR')} | {_cell(m, 'OSR')} | {_cell(m, 'SPL')} |")
    return "\n".join([head, rule, f"| {label:<28} |" + "".join(cells)])


def cmd_run(args) -> int:
    _setup_jax()
    from ttsjax import sweep as S  # the options -> EvalConfig / EvalParams / config.json, shared with `sweep`
    from ttsjax.evaluation import loop as EV
    from ttsjax.policy import proposers as P

    splits, eps = S.load_episodes(args)
    try:
        config = S.eval_config(args, len(eps))
    except (ValueError, KeyError) as e:
        raise CliError(str(e)) from None
    problems = S.value_problems(args)
    if problems:
        raise CliError(problems[0])

    out = Path(args.out or Path("results") / "runs" / datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
    host = None
    if args.vlm:
        from ttsjax.cli.vlm_args import host_proposer_from_args

        try:
            host = host_proposer_from_args(args, run_dir=out)
        except (ValueError, FileNotFoundError, KeyError) as e:
            raise CliError(str(e)) from None
    ev = EV.Evaluator(config, host_proposer=host)
    params = S.eval_params(ev, args)
    run_config = S.run_config(args, splits, eps, config, ev, host, params, out)
    if args.vlm == "openai":
        from ttsjax.policy.vlm.proposer import estimate_cost

        typical = estimate_cost(len(eps), args.par, args.ser, mean_decisions=20)
        worst = estimate_cost(len(eps), args.par, args.ser, mean_decisions=args.max_decisions)
        print(f"estimated cost: {len(eps)} episodes x ~20 decisions (the surrogate's mean; at most "
              f"{args.max_decisions}): ~{typical['requests']:,.0f} requests, ~{typical['tokens']:,.0f} tokens "
              f"(at most {worst['requests']:,.0f} requests, {worst['tokens']:,.0f} tokens)", file=sys.stderr)
    progress = Progress(len(eps), not args.quiet)
    from ttsjax.evaluation.results import ConfigMismatchError

    try:
        records, metrics, timing = EV.evaluate(eps, config, params, out_dir=out, run_config=run_config,
                                               resume=args.resume, overwrite=args.overwrite, seed=args.seed,
                                               progress=progress, evaluator=ev)
    except (ConfigMismatchError, FileExistsError) as e:
        progress.close()
        raise CliError(str(e)) from None
    except KeyboardInterrupt:
        progress.close()
        print(f"\ninterrupted: finished episodes are kept in {out}; continue with --resume", file=sys.stderr)
        return 130
    except P.ProposerUnavailable as e:
        progress.close()
        print(f"\nthe proposer is unavailable ({e}); finished episodes are kept in {out}; "
              "continue with --resume", file=sys.stderr)
        return 3
    finally:
        S.close_host(host, out)
    progress.close()
    label = f"{host.name if host is not None else args.proposer} (Par {args.par}, Ser {args.ser})"
    print(format_table(metrics, splits, label))
    print(f"\n{timing['episodes']} episodes in {timing['wall_s']:.1f} s "
          f"(first decision incl. compile {timing['first_decision_s']:.1f} s); results in {out}/")
    return 0


def _checkpoint_info(proposer) -> dict | None:
    if not hasattr(proposer, "checkpoint_dir"):
        return None
    folder = proposer.checkpoint_dir
    if folder is None:
        from ttsjax.policy.learned.train import DEFAULT_CHECKPOINT_DIR as folder
    meta = Path(folder) / "model.json"
    return {"dir": str(folder), "model": json.loads(meta.read_text()) if meta.exists() else None,
            "greedy": getattr(proposer, "greedy", None)}


def _ids_hash(ids) -> str:
    import hashlib

    return hashlib.sha1("\n".join(ids).encode()).hexdigest()[:16]


def _params_dict(params) -> dict | None:
    """Scalar proposer knobs for config.json; a learned proposer's network weights are named by its checkpoint."""
    if params is None or not dataclasses.is_dataclass(params):
        return None
    return {f.name: float(getattr(params, f.name)) for f in dataclasses.fields(params)}


def add_sweep_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("sweep", help="evaluate a grid of configurations from a TOML or YAML file (docs/sweep.md)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("grid", help="grid file: .toml, .yaml or .yml (docs/sweep.md)")
    p.add_argument("--out", default=None, help="sweep folder (default results/sweeps/<name>); a sweep already "
                   "there is continued: finished configurations are skipped, partial ones resume")
    p.add_argument("--overwrite", action="store_true", help="replace the sweep in --out")
    p.add_argument("--dry-run", action="store_true", help="print the expanded configurations and groups; run nothing")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_sweep)
    return p


def cmd_sweep(args) -> int:
    _setup_jax()
    from ttsjax import sweep

    return sweep.cmd_sweep(args)


def add_rescore_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("rescore", help="re-select a recorded run's first decisions under other score settings "
                       "(no physics, no VLM) and report how often the choice changes",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("run_dir", help="a results folder written by `ttsjax run`")
    p.add_argument("--weights", type=lambda s: _floats(s, 3, "--weights"), default=[0.5, 0.3, 0.2])
    p.add_argument("--alpha", type=float, default=10.0)
    p.add_argument("--roi", type=float, default=0.5)
    p.add_argument("--safety", default="paper", help="paper, corridor, geometric")
    p.add_argument("--goal-mode", default="oracle", help="oracle, bearing, estimate is not replayable")
    p.add_argument("--out", default=None, help="also write the summary as JSON here")
    p.set_defaults(func=cmd_rescore)
    return p


def cmd_rescore(args) -> int:
    _setup_jax()
    from ttsjax.evaluation import rescore
    from ttsjax.policy import scoring

    if args.safety not in scoring.SAFETY_MODES:
        raise CliError(f"unknown safety mode {args.safety!r}; valid: {scoring.SAFETY_MODES}")
    if args.goal_mode not in ("oracle", "bearing"):
        raise CliError("--goal-mode must be oracle or bearing for a replay (estimate draws new noise)")
    try:
        out = rescore.rescore(args.run_dir, weights=args.weights, alpha=args.alpha, roi=args.roi,
                              safety=args.safety, goal_mode=args.goal_mode)
    except (FileNotFoundError, KeyError, ValueError) as e:
        raise CliError(str(e)) from None
    print(f"{out['changed']} of {out['n']} first decisions change ({out['changed_pct']:.1f} %) under "
          f"{out['rescored_with']} (recorded with {out['recorded_with']})")
    for split, m in out["per_split"].items():
        print(f"  {split}: {m['changed']}/{m['n']} ({m['changed_pct']:.1f} %)")
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ttsjax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command")
    add_run_parser(sub)
    add_rescore_parser(sub)
    add_sweep_parser(sub)
    from ttsjax.cli import scene as scene_cli

    scene_cli.add_scene_commands(sub)
    return parser


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:
        argv = ["run"]
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except CliError as e:
        print(f"ttsjax: error: {e}", file=sys.stderr)
        return 2

