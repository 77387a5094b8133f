"""Kill -9 anywhere: `ttsjax run` and `ttsjax sweep` subprocesses killed (SIGKILL) just before a file operation
of the results folder's commit protocol, each consolidation step included, then resumed, give exactly the
results of an uninterrupted run: the same episode rows, the same decision rows (none duplicated), the same
metrics.json, and a clean folder.

The kill points are `ttsjax.evaluation.run_folder.file_op`'s test-only hook: TTSJAX_TEST_KILL_AT=<op>:<n>
kills the process just before its n-th `op`. A chain runs one process per kill point, each resuming what the
one before left, then one clean resume. With `--batch-size 2` the batches (parts) hold exactly 2 episodes, so
every kill point below is reached (asserted: the process must die by SIGKILL). Every subprocess shares the test
session's JAX compilation cache.
"""

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

ROOT = Path(__file__).resolve().parents[1]
# The run takes the static settings of test_evaluate's CLI run (Par 2, Ser 1, 8², rigid, 6 decisions), so the two
# share one compiled step through the session's compile cache. The sweep keeps the default decision limit: its
# parts follow when episodes end, and the kill points below need them to end at different decisions.
RUN = ["run", "--split", "ci_ts", "--episodes", "6", "--batch-size", "2", "--resolution", "8", "--engine", "rigid",
       "--par", "2", "--ser", "1", "--max-decisions", "6", "--quiet"]
GRID = """[fixed]
split = "ci_ts"
episodes = 3
engine = "rigid"
resolution = 8
batch_size = 2
ser = 1

[grid]
par = [1, 2]
"""
# op names: ttsjax/evaluation/results.py's file_op calls. 6 episodes in parts of 2: a fresh run writes 3
# parts, consolidating after each (decisions, episodes, unlink-episodes-part, unlink-decisions-part, metrics)
# and once more in finalize. Comments: what the process leaves, and how many episodes are left to run.
RUN_CHAINS = {
    "a": ["decisions-part:2",           # part 0 committed and consolidated (4 left)
          "episodes:1",                 # part 1 committed, decisions.parquet holds it, episodes.parquet not (2)
          "unlink-decisions-part:1",    # consolidated, part 2's episodes part deleted, decisions part not (0)
          "metrics:1"],                 # finalize's consolidation written, metrics.json stale (0)
}
SLOW_RUN_CHAINS = {
    "b": ["episodes-part:3",            # parts 0-1 consolidated, part 2's decisions part uncommitted (2 left)
          "unlink-orphan:1",            # the resume killed before it deleted that orphan (2)
          "decisions:1"],               # part 2 committed, not consolidated (0)
    "c": ["unlink-episodes-part:2",     # parts 0-1 consolidated, part 1 still staged (2 left)
          "episodes:2"],                # part 2 consolidated in decisions.parquet only, in finalize (0)
    "d": ["metrics:2",                  # parts 0-1 consolidated, metrics of part 0 only (2 left)
          "decisions:2",                # part 2 consolidated, finalize killed before its first write (0)
          "episodes:1"],                # finalize killed between decisions.parquet and episodes.parquet (0)
    "e": ["config:1",                   # nothing but the lock (6 left)
          "decisions-part:1", "episodes-part:1", "decisions-part:3", "unlink-episodes-part:1", "metrics:1"],
}
# A sweep: 2 configurations x 3 episodes in one group (2 slots), written as parts of 1-2 episodes and
# consolidated when a configuration finishes.
SWEEP_CHAINS = {
    "s": ["episodes-part:2",            # a part committed, the next one's decisions part not
          "episodes:1"],                # a finished configuration: decisions.parquet written, episodes not
}
SLOW_SWEEP_CHAINS = {
    "t": ["decisions-part:3", "decisions:1", "unlink-episodes-part:1", "metrics:2"],
    "u": ["config:2",                   # the first configuration's folder started, the second's not
          "episodes:1",                 # a finished configuration: decisions.parquet written, episodes not
          "unlink-decisions-part:1",    # ... its parts half deleted
          "metrics:1"],                 # ... consolidated, metrics.json not written
}


@pytest.fixture(scope="session")
def jax_cache():
    """The session's compile cache (conftest), shared with the other tests' runs."""
    return os.environ["TTSJAX_JAX_CACHE"]


def ttsjax(args, jax_cache, kill_at=None, cwd=None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "TTSJAX_TEST_KILL_AT"}
    env.update(PYTHONPATH=str(ROOT), TTSJAX_JAX_CACHE=str(jax_cache), JAX_PLATFORMS="cpu")
    if kill_at:
        env["TTSJAX_TEST_KILL_AT"] = kill_at
    return subprocess.run([sys.executable, "-m", "ttsjax.cli", *map(str, args)], env=env, capture_output=True,
                          text=True, timeout=600, cwd=cwd)


def canonical(rows):
    """JSON of rows (NaN as NaN, so a never-stopped episode's stop position compares equal)."""
    return json.dumps(rows, sort_keys=True, default=str, allow_nan=True)


def snapshot(folder: Path) -> dict:
    """What a finished results folder holds, independent of the order rows were written in."""
    eps = pq.read_table(folder / "episodes.parquet").to_pylist()
    dec = pq.read_table(folder / "decisions.parquet").to_pylist()
    keys = [(d["episode_id"], d["step"]) for d in dec]
    assert len(keys) == len(set(keys)), f"{folder}: duplicated decision rows"
    assert sum(e["decisions"] for e in eps) == len(dec), f"{folder}: decision rows do not match the episodes"
    leftovers = [p.relative_to(folder).as_posix() for p in folder.rglob("*")
                 if p.name.startswith(".") or p.parent.name in ("episodes", "decisions")]
    return {"episodes": canonical(sorted(eps, key=lambda e: e["episode_id"])),
            "decisions": canonical(sorted(dec, key=lambda d: (d["episode_id"], d["step"]))),
            "metrics": json.loads((folder / "metrics.json").read_text()), "leftovers": leftovers}


def same_metrics(a, b) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_metrics(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same_metrics(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def assert_same(got: dict, want: dict, where: str):
    assert got["leftovers"] == [], f"{where}: left {got['leftovers']}"
    assert got["episodes"] == want["episodes"], f"{where}: episode rows differ"
    assert got["decisions"] == want["decisions"], f"{where}: decision rows differ"
    assert same_metrics(got["metrics"], want["metrics"]), f"{where}: metrics.json differs"


def run_chain(args, kills, jax_cache, cwd=None) -> int:
    """One process per kill point (each must die by SIGKILL), then a clean one; returns the kills."""
    for point in kills:
        p = ttsjax(args, jax_cache, point, cwd)
        assert p.returncode == -signal.SIGKILL, f"kill point {point} was not reached (rc {p.returncode}): {p.stderr}"
    p = ttsjax(args, jax_cache, cwd=cwd)
    assert p.returncode == 0, p.stderr
    return len(kills)


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory, jax_cache):
    out = tmp_path_factory.mktemp("kill") / "reference"
    p = ttsjax([*RUN, "--out", out], jax_cache)
    assert p.returncode == 0, p.stderr
    return snapshot(out)


def check_run_chains(chains, tmp_path, jax_cache, reference_run):
    for name, kills in chains.items():
        out = tmp_path / name
        run_chain([*RUN, "--out", out, "--resume"], kills, jax_cache)
        assert_same(snapshot(out), reference_run, f"run chain {name} ({', '.join(kills)})")


def test_a_killed_run_resumes_to_the_uninterrupted_results(tmp_path, jax_cache, reference_run):
    check_run_chains(RUN_CHAINS, tmp_path, jax_cache, reference_run)


@pytest.mark.slow
def test_a_run_killed_at_more_points_resumes_to_the_uninterrupted_results(tmp_path, jax_cache, reference_run):
    check_run_chains(SLOW_RUN_CHAINS, tmp_path, jax_cache, reference_run)


@pytest.fixture(scope="module")
def reference_sweep(tmp_path_factory, jax_cache):
    d = tmp_path_factory.mktemp("kill_sweep")
    (d / "grid.toml").write_text(GRID)
    p = ttsjax(["sweep", "grid.toml", "--out", "reference", "--quiet"], jax_cache, cwd=d)
    assert p.returncode == 0, p.stderr
    return d, {c.name: snapshot(c) for c in sorted((d / "reference").iterdir()) if c.is_dir()}


def check_sweep_chains(chains, tmp_path, jax_cache, reference_sweep):
    d, want = reference_sweep
    assert len(want) == 2
    for name, kills in chains.items():
        run_chain(["sweep", d / "grid.toml", "--out", tmp_path / name, "--quiet"], kills, jax_cache)
        got = {c.name: snapshot(c) for c in sorted((tmp_path / name).iterdir()) if c.is_dir()}
        assert got.keys() == want.keys()
        for c in want:
            assert_same(got[c], want[c], f"sweep chain {name} ({', '.join(kills)}), {c}")
        assert (tmp_path / name / "summary.csv").read_text() == (d / "reference" / "summary.csv").read_text()
        assert json.loads((tmp_path / name / "sweep.json").read_text())["complete"]


def test_a_killed_sweep_resumes_to_the_uninterrupted_results(tmp_path, jax_cache, reference_sweep):
    check_sweep_chains(SWEEP_CHAINS, tmp_path, jax_cache, reference_sweep)


@pytest.mark.slow
def test_a_sweep_killed_at_more_points_resumes_to_the_uninterrupted_results(tmp_path, jax_cache, reference_sweep):
    check_sweep_chains(SLOW_SWEEP_CHAINS, tmp_path, jax_cache, reference_sweep)
