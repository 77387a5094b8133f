"""What the `ttsjax` commands share: the user-error exception, JAX setup, small argument parsers, and the
argparse flags generated from `RunOptions` (ttsjax/evaluation/options.py)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ttsjax.evaluation.options import SettingsError


class CliError(Exception):
    """A user error: printed without a traceback, exit code 2 (as is the evaluation layer's SettingsError)."""


def run_command(func, args) -> int:
    """Run a parsed command; a user error (CliError, SettingsError) prints `ttsjax: error: ...` and gives 2."""
    try:
        return int(func(args) or 0)
    except (CliError, SettingsError) as e:
        print(f"ttsjax: error: {e}", file=sys.stderr)
        return 2


def setup_jax():
    """CPU unless JAX_PLATFORMS says otherwise; the persistent compilation cache in TTSJAX_JAX_CACHE."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    cache = os.environ.get("TTSJAX_JAX_CACHE", str(Path.home() / ".cache" / "ttsjax" / "jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def floats(text: str, n: int, name: str):
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name} must be {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"{name} must be {n} comma-separated numbers, got {text!r}")
    return vals


def weights(text: str):
    return floats(text, 3, "--weights")


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


PARSE = {"posint": positive_int, "int": int, "float": float, "weights": weights, "str": None}


def add_option_arguments(parser, opts) -> None:
    """One flag per `Option` of `opts` (an iterable of ttsjax.evaluation.options.Option): `--max-speed` for
    max_speed, its kind's parser, default, choices and help text."""
    for o in opts:
        if o.kind == "bool":
            parser.add_argument(o.flag, action="store_true", help=o.help)
            continue
        extra = {"choices": list(o.choices)} if o.choices else {}
        parser.add_argument(o.flag, type=PARSE[o.kind], help=o.help, **extra,
                            default=list(o.default) if isinstance(o.default, list) else o.default)
