"""Test configuration: CPU only; one persistent compilation cache per test session in a temporary folder,
shared with CLI subprocesses through TTSJAX_JAX_CACHE (and the learned policy's demo cache through TTSJAX_CACHE),
so the suite leaves nothing in ~, the repo or results/; the session fails if it wrote to the repo anyway.

Set TTSJAX_TEST_JAX_CACHE to a folder to keep the compile cache between sessions (faster re-runs).
Under pytest-xdist (`-n 2`, the README's test command) the workers share the controller's temporary folder
(TTSJAX_TEST_TMP, inherited when they start), so a program one worker compiled is a cache hit for the other;
the controller alone removes it and checks the repository."""

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from ttsjax.cli.common import setup_jax

ROOT = Path(__file__).resolve().parents[1]
# Chosen when conftest is imported, before any test module compiles anything (tmp_path_factory is not
# available that early); removed at the end of the session.
_WORKER = "PYTEST_XDIST_WORKER" in os.environ
if _WORKER and os.environ.get("TTSJAX_TEST_TMP"):
    _tmp = Path(os.environ["TTSJAX_TEST_TMP"])
else:
    _tmp = Path(tempfile.mkdtemp(prefix="ttsjax-tests-"))
    os.environ["TTSJAX_TEST_TMP"] = str(_tmp)
_kept = os.environ.get("TTSJAX_TEST_JAX_CACHE")
_cache = Path(_kept) if _kept else _tmp / "jax"
os.environ["TTSJAX_JAX_CACHE"] = str(_cache)          # cli.common.setup_jax, in-process and in subprocesses
# The suite compiles with XLA's LLVM optimizations off (its programs run for seconds; compiling them is most of
# its time): 18 % less test time (README, "Run the tests"). Floats move in their last bits only, as on
# another CPU; `shipped_env()` gives a subprocess the XLA flags the user runs with (tests/test_default_run.py
# matches the committed reference under them). TTSJAX_TEST_XLA_OPT=shipped runs the whole suite that way.
SHIPPED_XLA_FLAGS = os.environ.get("TTSJAX_SHIPPED_XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
os.environ["TTSJAX_SHIPPED_XLA_FLAGS"] = SHIPPED_XLA_FLAGS  # inherited by the workers, which see the flag below
if os.environ.get("TTSJAX_TEST_XLA_OPT", "low") != "shipped" and "xla_backend_optimization_level" not in \
        SHIPPED_XLA_FLAGS:
    os.environ["XLA_FLAGS"] = f"{SHIPPED_XLA_FLAGS} --xla_backend_optimization_level=0".strip()
os.environ["TTSJAX_CACHE"] = str(_tmp / "ttsjax")     # ttsjax.policy.learned.demos.cache_dir
setup_jax()                                           # CPU, and the cache above, as the commands set it

# hypothesis keeps its example database and its caches (constants, unicode data) in ./.hypothesis by default
os.environ.setdefault("HYPOTHESIS_STORAGE_DIRECTORY", str(_tmp / "hypothesis"))
try:
    from hypothesis import settings

    settings.register_profile("ttsjax-tests", database=None)
    settings.load_profile("ttsjax-tests")
except ImportError:
    pass

# pytest's own cache and bytecode are not the suite's doing (and are git-ignored)
_OWN = (".pytest_cache", "__pycache__")


# per-program compiler options that undo the suite's level (jax.jit(..., compiler_options=SHIPPED_COMPILE)), for
# tests of bit-for-bit equality between two different programs; 3 is XLA's default
SHIPPED_COMPILE = {"xla_backend_optimization_level": 3}


def shipped_env() -> dict:
    """os.environ with XLA_FLAGS as the user set them (without the suite's optimization level)."""
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    if SHIPPED_XLA_FLAGS:
        env["XLA_FLAGS"] = SHIPPED_XLA_FLAGS
    return env


def repo_changes() -> set[str]:
    """Paths git reports as changed, untracked or ignored in the checkout (a snapshot to diff)."""
    try:
        out = subprocess.run(["git", "status", "--porcelain", "--ignored", "--untracked-files=all"], cwd=ROOT,
                             capture_output=True, text=True, timeout=60, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return set()
    return {line[3:] for line in out.splitlines() if not any(p in line for p in _OWN)}


_before = repo_changes()


def pytest_sessionfinish(session, exitstatus):
    if _WORKER:
        return
    if not _kept:
        shutil.rmtree(_tmp, ignore_errors=True)
    new = sorted(repo_changes() - _before)
    if new:
        print(f"\nthe test session wrote into the repository: {new}")
        session.exitstatus = 1


def step_programs(step) -> int:
    """How many programs an `aot.StoredStep` has compiled or loaded in this process (its jitted function's own
    count without a folder): how a test sees that a run needed no new one."""
    if step.folder is None:
        return step.jitted._cache_size()
    return sum(call._cache_size() for call, _ in step._calls.values())
