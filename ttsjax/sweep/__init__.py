"""`ttsjax sweep <grid file>`: expand a grid of `ttsjax run` configurations, run every group of configurations
that share a compiled program through one `Evaluator.run_many` call, write one results folder per
configuration plus a summary table, and resume an interrupted sweep (docs/sweep.md).

    sweep = load_sweep("grid.toml")          # parse, expand and validate (GridError lists every problem)
    result = run_sweep("grid.toml", out="results/sweeps/x")

Key classes (the `role` of each `RunOptions` field, ttsjax/evaluation/options.py): a *static* key selects the
compiled program (an `EvalConfig` field, or what picks one: the proposer, `no_safety_notice`, `p_max`, ...);
configurations that differ in one are in different groups. `seed` is a *run* key (one `run_many` call takes one
seed): a group each, the compiled program shared. A *host* key (`vlm`, `model`, ...) selects a host proposer:
such a configuration runs alone. `split` and `episodes` choose the episodes (items of the call). Everything else
is *traced* (an `EvalParams` field or what sets one: par, ser, weights, alpha, roi, reflection, max_speed,
false_stop_prob, detect_prob, `surrogate.<field>`, `detector.<field>`): a batch axis of one compiled
program.

  spec.py     grid files, the keys a grid may set, coercion, expansion, validation
  errors.py   SweepError, GridError (every problem of a grid file), SweepMismatchError
  plan.py     statuses and resume checks in the sweep folder, groups, the --dry-run description
  launch.py   running the groups (`run_sweep`), sweep.json
  summary.py  summary.csv and summary.md

Options -> EvalConfig / EvalParams / config.json are `ttsjax.evaluation.runspec`'s, shared with `ttsjax run`.
This package imports nothing from `ttsjax.cli`.
"""

from ttsjax.sweep.errors import GridError, SweepError, SweepMismatchError
from ttsjax.sweep.launch import SweepProgress, run_sweep
from ttsjax.sweep.plan import Group, default_out, describe, done_ids, make_groups, plan
from ttsjax.sweep.spec import (
    RESUME_IGNORED,
    SWEEP_LEVEL,
    TOP_LEVEL,
    Configuration,
    Sweep,
    config_name,
    detector_fields,
    expand,
    load_sweep,
    read_grid_file,
    role_of,
    run_options,
    surrogate_fields,
)
from ttsjax.sweep.summary import SUMMARY_METRICS, format_summary, summary_rows, write_summary

__all__ = [
    "RESUME_IGNORED", "SUMMARY_METRICS", "SWEEP_LEVEL", "TOP_LEVEL", "Configuration", "GridError", "Group", "Sweep",
    "SweepError", "SweepMismatchError", "SweepProgress", "config_name", "default_out", "describe", "detector_fields",
    "done_ids", "expand", "format_summary", "load_sweep", "make_groups", "plan", "read_grid_file", "role_of",
    "run_options", "run_sweep", "summary_rows", "surrogate_fields", "write_summary",
]
