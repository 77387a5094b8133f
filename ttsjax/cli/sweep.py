"""`ttsjax sweep GRID`: a grid of `ttsjax run` configurations (docs/sweep.md); the work is `ttsjax.sweep`'s."""

from __future__ import annotations

import argparse
import sys

from ttsjax.cli.common import CliError, positive_int, setup_jax
from ttsjax.cli.ray_args import add_ray_arguments, ray_options
from ttsjax.sweep.spec import MAX_CONFIGURATIONS


def add_sweep_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("sweep", help="evaluate a grid of configurations from a TOML or YAML file (docs/sweep.md)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("grid", help="grid file: .toml, .yaml or .yml (docs/sweep.md)")
    p.add_argument("--out", default=None, help="sweep folder (default results/sweeps/<name>); a sweep already "
                   "there is continued: finished configurations are skipped, partial ones resume")
    p.add_argument("--overwrite", action="store_true", help="replace the sweep in --out")
    p.add_argument("--dry-run", action="store_true", help="print the expanded configurations and groups; run nothing")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--max-configurations", type=positive_int, default=MAX_CONFIGURATIONS,
                   help="refuse a grid that expands to more configurations (counted before expanding)")
    add_ray_arguments(p, "items (configuration x episode) per task (default: a group's batch size: one task per "
                         "group, more for a larger group)")
    p.set_defaults(func=cmd_sweep)
    return p


def cmd_sweep(args) -> int:
    """`ttsjax sweep GRID [--out DIR] [--overwrite] [--dry-run] [--quiet]`."""
    setup_jax()
    from ttsjax.evaluation.results import ConfigMismatchError
    from ttsjax.policy import proposers as P
    from ttsjax.sweep import SweepError, describe, load_sweep, plan, ray_backend, run_sweep

    ray = ray_options(args)
    if ray is not None and not args.dry_run:    # before anything is read or written
        ray_backend.import_ray()
        ray_backend.check_address(ray.address)
    argv = ["ttsjax", "sweep", str(args.grid)] + (["--out", str(args.out)] if args.out else []) + [
        f"--{k.replace('_', '-')}" for k in ("overwrite", "dry_run", "quiet") if getattr(args, k)] + (
        ["--ray", args.ray] if args.ray else [])
    sweep = None
    try:
        sweep = plan(load_sweep(args.grid, args.max_configurations), args.out, args.overwrite)
        if args.dry_run:
            print(describe(sweep))
            return 0
        result = run_sweep(sweep, quiet=args.quiet, argv=argv, ray=ray)
    except (SweepError, ConfigMismatchError, FileExistsError) as e:
        raise CliError(str(e)) from None
    except KeyboardInterrupt:
        print(f"\ninterrupted: finished episodes are kept in {sweep.out if sweep else 'the sweep folder'}/; "
              "run the same command to continue", file=sys.stderr)
        return 130
    except P.ProposerUnavailable as e:
        print(f"\nthe proposer is unavailable ({e}); finished episodes are kept in {sweep.out}/; run the same "
              "command to continue", file=sys.stderr)
        return 3
    except ray_backend.ShardFailed as e:
        print(f"\n{e}; finished episodes are kept in {sweep.out}/; run the same command to continue",
              file=sys.stderr)
        return 3
    print((sweep.out / "summary.md").read_text().rstrip())
    ran = sum(g["episodes"] for g in result["groups"])
    wall = result["wall_s"] if ray is not None else sum(g["wall_s"] for g in result["groups"])  # groups overlap
    print(f"\n{len(sweep.configs)} configurations; {ran} episodes evaluated in {wall:.1f} s this time; "
          f"results in {sweep.out}/")
    return 0
