"""What the `ttsjax` commands share: the user-error exception, JAX setup, small argument parsers, and the
argparse flags generated from `RunOptions` (ttsjax/evaluation/options.py)."""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path

from ttsjax.evaluation.options import SettingsError
from ttsjax.world.scene import SceneFormatError


class CliError(Exception):
    """A user error: printed without a traceback, exit code 2 (as is the evaluation layer's SettingsError)."""


# Every exception that means "the user's input is wrong", wherever below the CLI it is found: a command line
# (CliError), run settings (SettingsError), a map or episode file (SceneFormatError and its EpisodeFormatError;
# the world layer cannot import the evaluation layer's SettingsError, so the one error path names it here).
USER_ERRORS = (CliError, SettingsError, SceneFormatError)


def user_error(message) -> int:
    """Print the one-line user error and give its exit code, 2."""
    print(f"ttsjax: error: {message}", file=sys.stderr)
    return 2


def run_command(func, args) -> int:
    """Run a parsed command; a user error (`USER_ERRORS`) prints `ttsjax: error: ...` and gives 2."""
    try:
        return int(func(args) or 0)
    except USER_ERRORS as e:
        return user_error(e)
    except BrokenPipeError:   # `ttsjax ... | head`: the reader closed standard output (the VLM client handles its
        # own sockets' errors), so stop quietly, as a pipeline expects; devnull so the exit-time flush is quiet too
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


class Parser(argparse.ArgumentParser):
    """argparse's parser whose usage errors (an unknown flag, `--seed abc`) are the one user-error line too:
    the usage, then `ttsjax: error: ...`, exit 2. Subparsers inherit the class."""

    def error(self, message):
        self.print_usage(sys.stderr)
        command = self.prog.split(" ", 1)[1:]          # "ttsjax scene show" -> "scene show: ..."
        sys.exit(user_error(": ".join(command + [message])))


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


class EpisodesArgument(argparse.Action):
    """`--episodes N` (a count: dest `episodes`) or `--episodes FILE` (an episode file: dest `episodes_file`);
    given twice, both."""

    def __call__(self, parser, namespace, value, option_string=None):
        if re.fullmatch(r"\s*[-+]?\d+\s*", value):
            try:
                namespace.episodes = positive_int(value)
            except argparse.ArgumentTypeError as e:
                raise argparse.ArgumentError(self, str(e)) from None
        else:
            namespace.episodes_file = value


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
