"""`ttsjax` command line: `ttsjax run` (the evaluator), `ttsjax sweep` (a grid of runs, docs/sweep.md),
`ttsjax rescore`, `ttsjax compare` (paired differences of runs on the same episodes), `ttsjax calibrate` (fit the
surrogate's and the detector's knobs to target metrics, docs/calibrate.md), `ttsjax scene ...` (look at the world,
check your own files) and `ttsjax episodes generate` (episodes for any map).

`ttsjax run` with no arguments evaluates the built-in default: the `ci` subsets of the three splits with the
surrogate VLM at Par 3, Ser 2, and prints the table in the paper's layout.
"""

from __future__ import annotations

import argparse
import sys

from ttsjax.cli.calibrate import add_calibrate_parser
from ttsjax.cli.common import Parser, run_command
from ttsjax.cli.compare import add_compare_parser
from ttsjax.cli.rescore import add_rescore_parser
from ttsjax.cli.run import add_run_parser
from ttsjax.cli.sweep import add_sweep_parser


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="ttsjax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command")
    add_run_parser(sub)
    add_rescore_parser(sub)
    add_sweep_parser(sub)
    add_compare_parser(sub)
    add_calibrate_parser(sub)
    from ttsjax.cli import scene as scene_cli
    from ttsjax.cli.episodes import add_episodes_commands

    scene_cli.add_scene_commands(sub)
    add_episodes_commands(sub)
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
    return run_command(args.func, args)
