"""`--ray ADDRESS` (ttsjax/sweep/ray_backend.py): `ttsjax run` and `ttsjax sweep` on a real two-node Ray cluster
against the same commands run locally, a worker killed mid-task, and the user errors of --ray.

The cluster tests run one helper (tests/ray_cluster.py) inside a fresh network and PID namespace (`unshare`):
there Ray binds 127.0.0.1 (outside, it binds the machine's non-loopback address), and nothing it starts
outlives the helper. The helper starts the two nodes (`ray.cluster_utils.Cluster`, token authentication), runs
every command of the module against them, and ends the nodes it started. Where `unshare` is not permitted
they skip, saying so. Marked `ray`, outside the default suite (it costs 150 s of the suite's 15 minutes):
`python -m pytest -q -m ray`. The pieces that need no cluster (the end of the file) are in the default suite.
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from ttsjax import cli

ROOT = Path(__file__).resolve().parents[1]
# The tiny run of every comparison: 4 ci_ts episodes, rigid body, 8² views, single pass, batches of 2. On two
# task slots a Ray run's shards have 2 episodes, so every command here shares one compiled step (compiled once
# by the local run, a persistent-cache hit for every worker): the module costs one compile. The rounding of a
# shard at another batch size than the local run's is measured by benchmarks/bench_ray.py (docs/scale_ray.md).
RUN = ["run", "--split", "ci_ts", "--episodes", "4", "--engine", "rigid", "--resolution", "8", "--par", "1",
       "--ser", "1", "--batch-size", "2", "--quiet"]
GRID = """[fixed]
split = "ci_ts"
episodes = 4
engine = "rigid"
resolution = 8
par = 1
ser = 1
batch_size = 2

[grid]
seed = [0, 1]                     # a group each (one run_many call takes one seed), one compiled step
"""
DISCRETE = ("success", "oracle_success", "stopped_early", "collision", "termination", "decisions", "stop_index",
            "tokens", "split", "difficulty")
FLOAT_TOL = 1e-3     # metres: positions and NE of a shard run at its own batch size (docs/scale_ray.md)


def unshare_problem() -> str | None:
    try:
        r = subprocess.run(["unshare", "--net", "--pid", "--fork", "--mount-proc", "sh", "-c", "ip link set lo up"],
                           capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError) as e:
        return str(e)
    return None if r.returncode == 0 else (r.stderr.strip() or f"exit {r.returncode}")


@pytest.fixture(scope="module")
def cluster_runs(tmp_path_factory):
    """Every command of the module, run once: {"local", "ray", "kill", "sweep_local", "sweep_ray", "wrong_token"}
    -> (result of the command, its output folder)."""
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e '.[ray]')")
    problem = unshare_problem()
    if problem:
        pytest.skip(f"unshare --net is not permitted here ({problem}): the Ray cluster tests need a fresh "
                    "network namespace to keep Ray's traffic on loopback")
    d = tmp_path_factory.mktemp("ray")
    (d / "grid.toml").write_text(GRID)
    commands = {
        "local": RUN + ["--out", str(d / "local")],
        "ray": RUN + ["--out", str(d / "ray"), "--ray", "{address}"],
        "kill": RUN + ["--out", str(d / "kill"), "--ray", "{address}"],
        "sweep_local": ["sweep", str(d / "grid.toml"), "--out", str(d / "sweep_local"), "--quiet"],
        "sweep_ray": ["sweep", str(d / "grid.toml"), "--out", str(d / "sweep_ray"), "--quiet", "--ray", "{address}"],
        "wrong_token": RUN + ["--out", str(d / "wrong_token"), "--ray", "{address}"],
    }
    envs = {"wrong_token": {"RAY_AUTH_TOKEN": "0" * 32}}     # not the cluster's token
    plan = {"result": str(d / "result.json"), "pause_dir": str(d / "pause"),
            "commands": [{"argv": argv, "kill": name == "kill", "env": envs.get(name, {})}
                         for name, argv in commands.items()]}
    (d / "plan.json").write_text(json.dumps(plan))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    helper = f"ip link set lo up && exec {sys.executable} {ROOT / 'tests' / 'ray_cluster.py'} {d / 'plan.json'}"
    r = subprocess.run(["unshare", "--net", "--pid", "--fork", "--mount-proc", "sh", "-c", helper], env=env,
                       capture_output=True, text=True, timeout=1500)
    assert r.returncode == 0, r.stderr[-4000:]
    result = json.loads((d / "result.json").read_text())
    assert result["address"].startswith("127.0.0.1:"), result["address"]
    return {name: (c, Path(argv[argv.index("--out") + 1]))
            for (name, argv), c in zip(commands.items(), result["commands"], strict=True)}


def rows(folder: Path):
    """(episodes by id, decisions by (id, step)), asserting each appears exactly once and the folder is clean."""
    eps = pq.read_table(folder / "episodes.parquet").to_pylist()
    dec = pq.read_table(folder / "decisions.parquet").to_pylist()
    ids = [e["episode_id"] for e in eps]
    keys = [(d["episode_id"], d["step"]) for d in dec]
    assert len(ids) == len(set(ids)), f"{folder}: an episode written twice"
    assert len(keys) == len(set(keys)), f"{folder}: a decision written twice"
    assert sum(e["decisions"] for e in eps) == len(dec), f"{folder}: decision rows do not match the episodes"
    left = [p.name for p in folder.rglob("*") if p.name.startswith(".") or p.parent.name in ("episodes", "decisions")]
    assert left == [], f"{folder}: left {left}"
    return {e["episode_id"]: e for e in eps}, {k: d for k, d in zip(keys, dec)}


def flatten(v) -> list:
    return [v] if not isinstance(v, list) else [z for w in v for z in flatten(w)]


def max_float_difference(a: dict, b: dict, columns) -> float:
    worst = 0.0
    for c in columns:
        for p, q in zip(flatten(a[c]), flatten(b[c]), strict=True):
            if p is None or q is None or (math.isnan(p) and math.isnan(q)):
                assert (p is None) == (q is None), (c, p, q)
                continue
            worst = max(worst, abs(p - q))
    return worst


def assert_same_outcomes(got_folder: Path, want_folder: Path) -> float:
    """Every episode and decision of `want` in `got` once, discrete outcomes identical; the largest float
    difference (positions, NE, SPL, candidates, scores)."""
    got_eps, got_dec = rows(got_folder)
    want_eps, want_dec = rows(want_folder)
    assert sorted(got_eps) == sorted(want_eps)
    assert sorted(got_dec) == sorted(want_dec)
    worst = 0.0
    for k, want in want_eps.items():
        assert {c: got_eps[k][c] for c in DISCRETE} == {c: want[c] for c in DISCRETE}, k
        worst = max(worst, max_float_difference(got_eps[k], want, ("ne", "spl", "path", "waypoints")))
    for k, want in want_dec.items():
        assert (got_dec[k]["chosen"], got_dec[k]["stop"]) == (want["chosen"], want["stop"]), k
        worst = max(worst, max_float_difference(got_dec[k], want, ("position", "waypoint", "candidates")))
    return worst


@pytest.mark.ray
def test_run_on_a_two_node_cluster_matches_the_local_run(cluster_runs):
    for name in ("local", "ray"):
        result, _ = cluster_runs[name]
        assert result["rc"] == 0, (name, result["stderr"])
    worst = assert_same_outcomes(cluster_runs["ray"][1], cluster_runs["local"][1])
    assert worst <= FLOAT_TOL
    ray_metrics = json.loads((cluster_runs["ray"][1] / "metrics.json").read_text())
    local_metrics = json.loads((cluster_runs["local"][1] / "metrics.json").read_text())
    for m in ("SR", "OSR"):
        assert ray_metrics["ci_ts"][m] == local_metrics["ci_ts"][m]
    config = json.loads((cluster_runs["ray"][1] / "config.json").read_text())
    assert config["eval"] == json.loads((cluster_runs["local"][1] / "config.json").read_text())["eval"]


@pytest.mark.ray
def test_a_worker_killed_mid_task_is_retried_and_every_episode_is_written_once(cluster_runs):
    result, folder = cluster_runs["kill"]
    assert result["killed_pid"] is not None, "no task reached the kill point"
    assert result["killed_alive_after"] is False
    assert result["rc"] == 0, result["stderr"]   # the killed task's episodes came from its retry
    assert_same_outcomes(folder, cluster_runs["local"][1])
    assert len(rows(folder)[0]) == 4


@pytest.mark.ray
def test_sweep_on_the_cluster_matches_the_local_sweep(cluster_runs):
    for name in ("sweep_local", "sweep_ray"):
        result, _ = cluster_runs[name]
        assert result["rc"] == 0, (name, result["stderr"])
    local, remote = cluster_runs["sweep_local"][1], cluster_runs["sweep_ray"][1]
    names = sorted(p.name for p in local.iterdir() if (p / "config.json").exists())
    assert len(names) == 2 and names == sorted(p.name for p in remote.iterdir() if (p / "config.json").exists())
    for name in names:
        assert assert_same_outcomes(remote / name, local / name) <= FLOAT_TOL
    summary = lambda f: (f / "summary.csv").read_text()  # noqa: E731
    assert summary(remote) == summary(local)
    sweep = json.loads((remote / "sweep.json").read_text())
    assert sweep["complete"] and len(sweep["sessions"][-1]["groups"]) == 2
    assert all(len(g["ray_tasks"]) == 2 for g in sweep["sessions"][-1]["groups"])   # 4 episodes in shards of 2
    seed0 = next(n for n in names if n.endswith("_seed0"))                         # the run's settings, seed 0
    assert assert_same_outcomes(remote / seed0, cluster_runs["local"][1]) <= FLOAT_TOL


@pytest.mark.ray
def test_a_wrong_token_is_a_one_line_error_and_writes_nothing(cluster_runs):
    result, folder = cluster_runs["wrong_token"]
    assert result["rc"] == 2 and "Traceback" not in result["stderr"], result["stderr"]
    # Ray's C++ client may log after it (gRPC teardown), so the error is found among the lines, once
    errors = [line for line in result["stderr"].splitlines() if line.startswith("ttsjax: error: ")]
    assert len(errors) == 1, result["stderr"]
    assert errors[0].startswith("ttsjax: error: cannot connect to the Ray cluster at 127.0.0.1:"), errors[0]
    assert "token" in errors[0].lower(), errors[0]
    assert not folder.exists()


# ---- the pieces that need no cluster ---------------------------------------------------------------------

def test_shards_cover_every_item_once_in_order():
    from ttsjax.sweep import ray_backend as RB

    for n, size in ((0, 3), (1, 3), (7, 3), (8, 2), (5, 9)):
        parts = RB.chunks(list(range(n)), size)
        assert [i for p in parts for i in p] == list(range(n))
        assert all(1 <= len(p) <= size for p in parts)
    assert RB.run_shard_size(4, 64, 2) == 2 and RB.run_shard_size(1000, 64, 2) == 64
    assert RB.run_shard_size(3, 64, 8) == 1 and RB.run_shard_size(0, 64, 2) == 1


def test_a_map_file_of_your_own_travels_with_the_task(tmp_path):
    """A worker without the driver's map file flies the episode in a copy of the driver's bytes."""
    import dataclasses

    from ttsjax.sweep import ray_backend as RB
    from ttsjax.world import episodes as E
    from ttsjax.world import maps

    ep = E.load_split("ci_ts")[0]
    mine = tmp_path / "driver" / "my_map.json"
    mine.parent.mkdir()
    mine.write_bytes(maps.episode_map_path(ep).read_bytes())
    ep = dataclasses.replace(ep, map_file=str(mine))
    files = RB.map_files([ep])
    assert files == {str(mine): mine.read_bytes()}
    worker = tmp_path / "worker"
    assert RB.local_maps([ep], files, worker)[0].map_file == str(mine)   # the same file here: used as it is
    mine.unlink()                                                  # a worker on another machine
    (moved,) = RB.local_maps([ep], files, worker)
    assert moved.map_file != str(mine) and Path(moved.map_file).read_bytes() == files[str(mine)]
    assert maps.episode_map(moved).name == maps.load_map(ep.scene).name


# ---- user errors: one line, exit 2, nothing written ------------------------------------------------------

def refused(capsys, argv, fragment):
    rc = cli.main(argv)
    captured = capsys.readouterr()
    assert rc == 2, captured.err
    assert "Traceback" not in captured.err + captured.out
    last = captured.err.strip().splitlines()[-1]
    assert last.startswith("ttsjax: error: ") and fragment in last, last
    return last


@pytest.mark.parametrize("command", ["run", "sweep"])
def test_an_unreachable_address_is_a_one_line_error_and_writes_nothing(tmp_path, capsys, command):
    pytest.importorskip("ray", reason="the ray extra is not installed")
    import socket

    with socket.socket() as s:        # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "out"
    grid = tmp_path / "grid.toml"
    grid.write_text(GRID)
    argv = (RUN if command == "run" else ["sweep", str(grid), "--quiet"]) + ["--out", str(out), "--ray",
                                                                           f"127.0.0.1:{port}"]
    refused(capsys, argv, f"cannot reach the Ray cluster at 127.0.0.1:{port}")
    assert not out.exists()


@pytest.mark.parametrize("address", ["nowhere", "host:", "host:99999", ":80"])
def test_a_malformed_address_is_refused(tmp_path, capsys, address):
    pytest.importorskip("ray", reason="the ray extra is not installed")
    refused(capsys, RUN + ["--out", str(tmp_path / "out"), "--ray", address], "expected local, auto or HOST:PORT")
    assert not (tmp_path / "out").exists()


def test_ray_not_installed_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)         # `import ray` raises ImportError
    refused(capsys, RUN + ["--out", str(tmp_path / "out"), "--ray", "local"], "pip install 'ttsjax[ray]'")
    assert not (tmp_path / "out").exists()


def test_a_real_vlm_with_ray_is_refused(tmp_path, capsys):
    refused(capsys, RUN + ["--out", str(tmp_path / "out"), "--ray", "local", "--vlm", "replay", "--replay", "x"],
            "--ray runs the JAX-native proposers")
