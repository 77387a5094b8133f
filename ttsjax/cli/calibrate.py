"""`ttsjax calibrate`: fit the surrogate's and the stop detector's traced knobs to target metrics
(docs/calibrate.md); the work is `ttsjax.calibrate`'s."""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

from ttsjax.cli.common import CliError, positive_int, setup_jax

CMA_MISSING = ("ttsjax calibrate needs the optimiser package cma (pycma): pip install 'cma>=4.5' "
               "(it is a dependency of ttsjax; reinstall with pip install -e .)")


def add_calibrate_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("calibrate", help="fit the surrogate's and the detector's knobs to target metrics "
                       "(docs/calibrate.md)", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--targets", default=None, metavar="FILE",
                   help="targets TOML (default: the paper's single pass on ts, uo, um, shipped with ttsjax)")
    p.add_argument("--knobs", default=None, metavar="LIST",
                   help="comma-separated knobs to fit, each NAME, NAME=LO:HI or NAME=LO:HI:log; none given: "
                        "ttsjax.calibrate.space.DEFAULT_KNOBS (docs/calibrate.md)")
    p.add_argument("--population", type=positive_int, default=64, help="settings per generation (one program)")
    p.add_argument("--generations", type=positive_int, default=10,
                   help="generations to run (a resumed calibration may raise it)")
    p.add_argument("--episodes", type=positive_int, default=64, help="first N episodes of each target split")
    p.add_argument("--all-episodes", action="store_true", help="every episode of each split (overrides --episodes)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the episodes and of the optimiser")
    p.add_argument("--sigma0", type=float, default=0.25, help="initial CMA step size in unit-cube coordinates")
    p.add_argument("--base", default=None, metavar="FILE",
                   help="a knob file or built-in knob set to start from (its knobs the fit does not fit are kept); "
                        "default the protocol's (paper_single_pass under baseline), handset for the built-in values")
    p.add_argument("--checks", action="store_true",
                   help="after the fit, fly the targets file's check rows (Fixed Action, Random) with the fitted "
                        "detector knobs")
    p.add_argument("--protocol", default="baseline", choices=("baseline", "legacy"))
    p.add_argument("--engine", default="rigid", help="flight physics: rigid (default here) or mjx")
    p.add_argument("--resolution", type=positive_int, default=16, help="depth view size")
    p.add_argument("--par", type=positive_int, default=1)
    p.add_argument("--ser", type=positive_int, default=1)
    p.add_argument("--batch-size", type=positive_int, default=256, help="slots of the batched program")
    p.add_argument("--max-decisions", type=positive_int, default=200, help="decisions per episode at most")
    p.add_argument("--decision-time", type=float, default=5.0, help="seconds flown per decision")
    p.add_argument("--out", default=None, help="calibration folder (default results/calibrations/<time>)")
    p.add_argument("--resume", action="store_true", help="continue the calibration in --out")
    p.add_argument("--overwrite", action="store_true", help="replace the calibration in --out")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--from-record", default=None, metavar="RUN_DIR",
                   help="instead of fitting to target metrics, estimate the knobs from the recorded calls of a "
                        "run made with --vlm openai (docs/record_fit.md); --out defaults to RUN_DIR/record_fit")
    p.add_argument("--record", default=None, metavar="PATH",
                   help="with --from-record: the run's call record, when `ttsjax run --record PATH` put it elsewhere "
                        "(default RUN_DIR/vlm_calls.jsonl.gz)")
    p.add_argument("--bootstrap", type=positive_int, default=200,
                   help="with --from-record: bootstrap draws (over episodes) for the intervals")
    p.set_defaults(func=cmd_calibrate)
    return p


def setup_from_args(args):
    """The `Setup` of the options; every user error raised as CliError before anything runs."""
    import math

    from ttsjax.calibrate import targets as T
    from ttsjax.calibrate.fit import Setup
    from ttsjax.calibrate.space import parse_knobs
    from ttsjax.evaluation.options import SEED_RANGE, range_problem

    if problem := range_problem(args.seed, "--seed", **SEED_RANGE):
        raise CliError(problem)
    if not math.isfinite(args.sigma0) or not 0 < args.sigma0 <= 1:
        raise CliError(f"--sigma0 must be in (0, 1], got {args.sigma0}")
    if args.population < 2:
        raise CliError(f"--population must be >= 2 (CMA-ES ranks a population), got {args.population}")
    targets = T.load_targets(args.targets)
    dims = parse_knobs(args.knobs)
    return Setup(targets=targets, dims=dims, population=args.population, generations=args.generations,
                 episodes=None if args.all_episodes else args.episodes, seed=args.seed, sigma0=args.sigma0,
                 protocol=args.protocol, engine=args.engine, resolution=args.resolution, par=args.par, ser=args.ser,
                 batch_size=args.batch_size, base=args.base, checks=args.checks, max_decisions=args.max_decisions,
                 decision_time=args.decision_time)


def cmd_from_record(args) -> int:
    """`ttsjax calibrate --from-record RUN_DIR`: knobs from a real VLM's record (ttsjax.calibrate.record_fit)."""
    setup_jax()
    from ttsjax.calibrate import record_fit

    log = (lambda line: None) if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    report = record_fit.fit_record(args.from_record, args.out, bootstrap=args.bootstrap, seed=args.seed, log=log,
                                   record=args.record)
    print((Path(report["out"]) / "record_fit.md").read_text().rstrip())
    used = sum(report["replies_used"][k] for k in ("first_pass", "refine"))
    print(f"\nfitted knobs: {Path(report['out']) / 'fitted_knobs.json'} ({used} replies used, "
          f"{sum(report['excluded'].values())} excluded); simulate this VLM with: ttsjax run --surrogate-params "
          f"{Path(report['out']) / 'fitted_knobs.json'}")
    return 0


def cmd_calibrate(args) -> int:
    if args.from_record is not None:
        return cmd_from_record(args)
    try:
        import cma  # noqa: F401
    except ImportError:
        raise CliError(CMA_MISSING) from None
    setup_jax()
    from ttsjax.calibrate.fit import calibrate
    from ttsjax.evaluation.results import RunFolderError

    setup = setup_from_args(args)
    out = Path(args.out or Path("results") / "calibrations" / datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
    log = (lambda line: None) if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    command = {"command": "ttsjax calibrate", **{k: v for k, v in vars(args).items() if k not in ("func",)}}
    from ttsjax.evaluation.progress import Progress

    progress = Progress(1, not args.quiet)
    try:
        result = calibrate(setup, out, resume=args.resume, overwrite=args.overwrite, command=command, log=log,
                           progress=progress)
    except (RunFolderError, FileExistsError) as e:
        raise CliError(str(e)) from None
    except KeyboardInterrupt:
        progress.close()
        print(f"\ninterrupted: finished generations are kept in {out}/; continue with --resume", file=sys.stderr)
        return 130
    progress.close()
    print((out / "residuals.md").read_text().rstrip())
    final = result["final"]
    fitted = final["candidates"][final["fitted"]]
    print(f"\nfitted knobs: {out / 'fitted_knobs.json'} (objective {fitted['objective']:.3g}); fly them with: "
          f"{setup.run_command(str(out / 'fitted_knobs.json'), final['seed'])}")
    return 0
