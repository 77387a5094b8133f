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
        code = int(func(args) or 0)
        sys.stdout.flush()    # output still buffered when the reader left fails here, not in the exit-time flush
        return code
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


PLATFORMS = ("auto", "cpu", "gpu")
_HOST_COUNT_FLAG = re.compile(r"--xla_force_host_platform_device_count=(\d+)")


def host_cores() -> int:
    """CPU cores this process may run on (its affinity mask): the most host devices a CPU run may split into."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def parse_devices(text: str) -> int | None:
    """`--devices`: "all" (None: every device the platform has) or a positive integer."""
    if str(text).strip().lower() == "all":
        return None
    try:
        return positive_int(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a positive integer or 'all', got {text!r}") from None


def _backends_started() -> bool:
    """Whether this process's JAX has already created its backends (its platform and device count are then
    fixed: in-process callers such as the tests)."""
    if "jax" not in sys.modules:
        return False
    from jax._src import xla_bridge

    return bool(getattr(xla_bridge, "_backends", None))


def setup_jax(platform: str = "cpu", devices: int | None = None) -> dict:
    """Choose JAX's platform and device count, then set the persistent compilation cache (TTSJAX_JAX_CACHE).

    platform: "cpu" (what every command but `ttsjax run` asks for), "gpu" (CliError where JAX finds none) or
    "auto" (the accelerator where JAX finds one, else the CPU); JAX_PLATFORMS set by the user wins over "cpu"
    and "auto", as before. devices: None ("all": every device of the platform; on a CPU that is the host
    devices XLA already has, 1 unless XLA_FLAGS sets --xla_force_host_platform_device_count) or N, which on
    a CPU makes N host devices (at most one per core: `host_cores()`; a count the user's XLA_FLAGS sets is
    kept, and N may not exceed it) and elsewhere takes the first N devices (CliError beyond those present).
    Returns {"platform", "devices" (the count to use), "device_kinds", "available" (devices present)}, what
    config.json records."""
    if platform not in PLATFORMS:
        raise CliError(f"--platform must be one of {', '.join(PLATFORMS)}, got {platform!r}")
    user = os.environ.get("JAX_PLATFORMS")
    if platform == "gpu":
        if user is not None and user.strip() and not any(p in user for p in ("gpu", "cuda", "rocm")):
            raise CliError(f"--platform gpu, but JAX_PLATFORMS={user!r} excludes it")
        if not user:
            os.environ["JAX_PLATFORMS"] = "gpu,cpu"
    elif platform == "cpu" or user is not None:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    started = _backends_started()
    user_count = _HOST_COUNT_FLAG.search(os.environ.get("XLA_FLAGS", ""))
    import jax

    if devices is not None and not started and user_count is None and devices > 1:
        jax.config.update("jax_num_cpu_devices", int(devices))   # host devices only (no effect on a GPU)
    cache = os.environ.get("TTSJAX_JAX_CACHE", str(Path.home() / ".cache" / "ttsjax" / "jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    try:
        backend = jax.default_backend()
        present = jax.local_devices()
    except RuntimeError as e:     # JAX_PLATFORMS names a platform that cannot start (no GPU, no CUDA jaxlib)
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if platform == "gpu":
            raise CliError(f"--platform gpu: JAX finds no GPU here ({first[:200]}); install the GPU extra "
                           "(README) on a machine with one, or use --platform cpu") from None
        raise CliError(f"JAX could not start its platform ({first[:200]})") from None
    if platform == "gpu" and backend != "gpu":
        raise CliError(f"--platform gpu: JAX finds no GPU here (its platform is {backend}); install the GPU "
                       "extra (README) on a machine with one, or use --platform cpu")
    n = len(present) if devices is None else devices
    if backend == "cpu" and devices is not None and user_count is None and devices > host_cores():
        raise CliError(f"--devices {devices}: this machine gives the run {host_cores()} CPU cores (one host "
                       "device per core at most)")
    if n > len(present):
        why = (" (XLA_FLAGS sets --xla_force_host_platform_device_count)" if user_count is not None
               else " (this process started JAX before)" if started and backend == "cpu" else "")
        raise CliError(f"--devices {n}: {len(present)} {backend} device{'s' if len(present) > 1 else ''} "
                       f"present{why}")
    return {"platform": backend, "devices": n, "device_kinds": sorted({d.device_kind for d in present[:n]}),
            "available": len(present)}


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
        if o.repeat:   # given N times: a list of N; not given: None (the consumer takes the default)
            parser.add_argument(o.flag, action="append", type=PARSE[o.kind], default=None, help=o.help)
            continue
        if o.kind == "bool":
            parser.add_argument(o.flag, action="store_true", help=o.help)
            continue
        extra = {"choices": list(o.choices)} if o.choices else {}
        parser.add_argument(o.flag, type=PARSE[o.kind], help=o.help, **extra,
                            default=list(o.default) if isinstance(o.default, list) else o.default)
