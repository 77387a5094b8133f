"""`ttsjax compare RUN_A RUN_B [RUN_C ...]`: paired differences of runs on the same episodes (the statistics are
`ttsjax.evaluation.compare`)."""

from __future__ import annotations

import argparse
import json

from ttsjax.cli.common import CliError, positive_int, setup_jax

# = ttsjax.evaluation.compare.DEFAULT_BOOTSTRAP, kept here so that building the parser imports no JAX
DEFAULT_BOOTSTRAP = 2000


def add_compare_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("compare", help="paired comparison of runs on the same episodes: SR, OSR, SPL, NE of each, "
                       "the difference against the first run with a paired bootstrap 95 %% interval, McNemar's "
                       "exact p for SR and OSR", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="RUN", help="results folders written by `ttsjax run` (or a sweep's "
                   "configurations); every run after the first is compared with the first")
    p.add_argument("--bootstrap", type=positive_int, default=DEFAULT_BOOTSTRAP,
                   help="paired bootstrap resamples of the episodes")
    p.add_argument("--seed", type=int, default=0, help="seed of the resamples, 0 .. 2**32-1")
    p.add_argument("--json", action="store_true", help="print the comparison as JSON (docs/results.md)")
    p.set_defaults(func=cmd_compare)
    return p


def cmd_compare(args) -> int:
    setup_jax()
    from ttsjax.evaluation import compare

    try:
        result = compare.compare_runs(args.runs, bootstrap=args.bootstrap, seed=args.seed)
    except compare.CompareError as e:
        raise CliError(str(e)) from None
    print(json.dumps(result, indent=1) if args.json else compare.format_comparison(result, args.bootstrap))
    return 0
