"""Every device of one machine: `ttsjax run --devices N` splits the slot axis over N devices (on a CPU, host
devices), `--platform auto|cpu|gpu` picks where JAX runs; both are recorded in config.json. Outcomes with two
host devices equal those with one (floats within rounding). The device count of a process is fixed when JAX
starts, so these runs are subprocesses."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from ttsjax.cli.common import host_cores, parse_devices
from ttsjax.evaluation import batching, runspec
from ttsjax.evaluation.options import RunOptions

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--split", "ci_ts", "--engine", "rigid", "--resolution", "8", "--max-decisions", "12",
         "--decision-time", "3", "--par", "2", "--ser", "2", "--quiet"]
POSITION_BOUND_M = 1e-3     # tests/test_batch_invariance.py: positions move by float rounding only


def ttsjax(args, env=None, timeout=600):
    env = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    env = {k: v for k, v in env.items() if v is not None}
    return subprocess.run([sys.executable, "-m", "ttsjax.cli", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)


def test_devices_argument_and_batch_padding():
    assert parse_devices("all") is None and parse_devices("ALL") is None and parse_devices("3") == 3
    # the batch is at most the items, padded up to a multiple of the devices
    opts = RunOptions(batch_size=64)
    assert runspec.eval_config(opts, 7, devices=2).batch_size == 8
    assert runspec.eval_config(opts, 7).batch_size == 7
    assert runspec.eval_config(opts, 100, devices=3).batch_size == 66
    # the tail's smaller sizes: only those the devices divide
    assert batching.tail_sizes(96, "shrink", multiple=1) == (96, 48, 24)
    assert batching.tail_sizes(96, "shrink", multiple=16) == (96, 48)
    assert batching.tail_sizes(66, "shrink", multiple=3) == (66, 33)


def test_sharding_mesh_refusals():
    from ttsjax.evaluation import loop as EV

    assert EV.sharding_mesh(1, EV.EvalConfig(batch_size=3)) is None
    with pytest.raises(ValueError, match="local device"):
        EV.sharding_mesh(2, EV.EvalConfig(batch_size=4))      # this process has one CPU device


def refused(args, fragment, env=None):
    r = ttsjax(args, env)
    last = r.stderr.strip().splitlines()[-1] if r.stderr.strip() else ""
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr and last.startswith("ttsjax: error: ") and fragment in last, r.stderr
    return last


def test_bad_device_input_in_a_fresh_process(tmp_path):
    out = tmp_path / "r"
    base = ["run", "--episodes", "1", "--out", str(out), "--quiet"]
    no_platforms = {"JAX_PLATFORMS": None}
    # a GPU asked for where there is none (JAX_PLATFORMS unset, as a user's shell has it)
    refused(base + ["--platform", "gpu"], "--platform gpu: JAX finds no GPU here", no_platforms)
    # more host devices than cores
    refused(base + ["--devices", str(host_cores() + 1)], f"--devices {host_cores() + 1}: this machine gives the run")
    # a device count XLA_FLAGS already fixes wins, and bounds --devices
    refused(base + ["--devices", "2"], "--devices 2: 1 cpu device present (XLA_FLAGS sets",
            {"XLA_FLAGS": "--xla_force_host_platform_device_count=1"})
    if host_cores() >= 2:   # the host depth backend is one callback over the whole batch
        refused(base + ["--devices", "2", "--depth-backend", "mujoco"], "the mujoco depth backend runs on the host")
    assert not out.exists()


def outcomes(folder: Path):
    eps = {r["episode_id"]: r for r in pq.read_table(folder / "episodes.parquet").to_pylist()}
    dec = pq.read_table(folder / "decisions.parquet").to_pylist()
    return eps, {(r["episode_id"], r["step"]): r for r in dec}


@pytest.mark.slow
@pytest.mark.skipif(host_cores() < 2, reason="two host devices need two cores")
def test_two_host_devices_give_the_records_of_one(tmp_path):
    runs = {}
    for n in (1, 2):
        r = ttsjax(["run", *SMALL, "--devices", str(n), "--out", str(tmp_path / f"d{n}")])
        assert r.returncode == 0, r.stderr[-3000:]
        assert f"platform cpu, {n} of {n} device" in r.stderr
        cfg = json.loads((tmp_path / f"d{n}" / "config.json").read_text())
        assert cfg["platform"] == {"platform": "cpu", "devices": n, "device_kinds": ["cpu"], "available": n}
        runs[n] = outcomes(tmp_path / f"d{n}")
    (e1, d1), (e2, d2) = runs[1], runs[2]
    assert sorted(e1) == sorted(e2) and sorted(d1) == sorted(d2) and len(e1) == 8
    discrete = ("termination", "success", "oracle_success", "stopped_early", "collision", "decisions", "stop_index",
                "tokens")
    for k in e1:
        assert {c: e1[k][c] for c in discrete} == {c: e2[k][c] for c in discrete}, k
        assert abs(e1[k]["ne"] - e2[k]["ne"]) <= POSITION_BOUND_M, k
        assert np.max(np.abs(np.array(e1[k]["path"]) - np.array(e2[k]["path"]))) <= POSITION_BOUND_M, k
    for k in d1:
        assert d1[k]["chosen"] == d2[k]["chosen"], k
        assert np.max(np.abs(np.array(d1[k]["position"]) - np.array(d2[k]["position"]))) <= POSITION_BOUND_M, k


@pytest.mark.slow
@pytest.mark.skipif(host_cores() < 2, reason="two host devices need two cores")
def test_two_host_devices_with_a_vlm_server_give_the_records_of_one(tmp_path):
    from vlm_server import ScriptedServer

    vlm = ["--vlm", "openai", "--model", "scripted", "--image-source", "depth", "--image-size", "32",
           "--timeout", "5", "--episodes", "4", "--max-decisions", "4"]
    runs = {}
    with ScriptedServer() as server:
        for n in (1, 2):
            r = ttsjax(["run", *SMALL, *vlm, "--base-url", server.url, "--devices", str(n),
                        "--out", str(tmp_path / f"d{n}")])
            assert r.returncode == 0, r.stderr[-3000:]
            assert f"platform cpu, {n} of {n} device" in r.stderr
            runs[n] = outcomes(tmp_path / f"d{n}")
    (e1, d1), (e2, d2) = runs[1], runs[2]
    assert sorted(e1) == sorted(e2) and len(e1) == 4 and sorted(d1) == sorted(d2)
    for k in e1:
        assert (e1[k]["termination"], e1[k]["decisions"], e1[k]["tokens"]) == (
            e2[k]["termination"], e2[k]["decisions"], e2[k]["tokens"]), k
        assert abs(e1[k]["ne"] - e2[k]["ne"]) <= POSITION_BOUND_M, k
    assert all(d1[k]["chosen"] == d2[k]["chosen"] for k in d1)
