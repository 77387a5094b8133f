"""`ttsjax rescore RUN_DIR`: re-select a recorded run's first decisions under other score settings."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ttsjax.cli.common import CliError, add_option_arguments, setup_jax
from ttsjax.evaluation.options import OPTIONS
from ttsjax.evaluation.runspec import value_problems

# the score settings a replay can change: `ttsjax run`'s own options (flags, defaults and ranges)
RESCORE_OPTIONS = ("weights", "alpha", "roi", "safety", "goal_mode")


def add_rescore_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("rescore", help="re-select a recorded run's first decisions under other score settings "
                       "(no physics, no VLM) and report how often the choice changes",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("run_dir", help="a results folder written by `ttsjax run`")
    add_option_arguments(p, [OPTIONS[k] for k in RESCORE_OPTIONS])
    p.add_argument("--out", default=None, help="also write the summary as JSON here")
    p.set_defaults(func=cmd_rescore)
    return p


def cmd_rescore(args) -> int:
    setup_jax()
    from ttsjax.evaluation import rescore
    from ttsjax.policy import scoring

    problems = value_problems(args)     # the run's range checks, on the options a rescore has
    if problems:
        raise CliError(problems[0])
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
