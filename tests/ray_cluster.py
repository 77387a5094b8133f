"""A two-node Ray cluster on loopback for the tests (tests/test_ray.py), and `ttsjax` commands run against it.

    unshare --net --pid --fork sh -c 'ip link set lo up && python tests/ray_cluster.py PLAN.json'

Inside a fresh network namespace Ray finds no route and binds 127.0.0.1 (outside, it binds the machine's
non-loopback address even when asked for 127.0.0.1: docs/scale_ray.md); in a fresh PID namespace nothing it
starts outlives this script. The cluster is `ray.cluster_utils.Cluster`: a head node and a second node, one CPU
each, under token authentication (RAY_AUTH_MODE=token, a random RAY_AUTH_TOKEN, as `ray start` needs), its
session files in a temporary folder; this script ends the nodes it started (`Cluster.shutdown`, which stops
the processes of those nodes by their handles), never with `ray stop`.

PLAN.json: {"result": path, "pause_dir": path, "commands": [{"argv": [...], "kill": bool, "env": {}}, ...]}. Each
command runs `python -m ttsjax.cli ARGV` with "{address}" replaced by the cluster's address, its environment
this script's plus "env". With "kill", the workers'
test hook (TTSJAX_TEST_RAY_PAUSE, ttsjax/sweep/ray_backend.py) is armed: the first task to finish a decision
writes its pid and waits, and this script kills that worker (SIGKILL, by its pid) mid-task. The result file
gets, per command, its exit code, stderr tail, wall time and the killed pid.
"""

import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

START_TRIES = 3

def main(plan_path: str) -> int:
    plan = json.loads(Path(plan_path).read_text())
    pause = Path(plan["pause_dir"])
    pause.mkdir(parents=True, exist_ok=True)
    os.environ.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=secrets.token_hex(16),
                      TTSJAX_TEST_RAY_PAUSE=str(pause))
    temp = tempfile.mkdtemp(prefix="ttsray-", dir="/tmp")   # short: Ray's socket paths must fit 107 bytes
    # `Cluster` writes the head's address to the *default* temp dir's ray_current_cluster whatever temp_dir the
    # nodes use, and does not create that folder: on a machine where Ray never ran, /tmp/ray is missing
    try:
        from ray._common.utils import get_ray_address_file
        Path(get_ray_address_file(None)).parent.mkdir(parents=True, exist_ok=True)
    except ImportError:        # another Ray version: its default folder
        Path(tempfile.gettempdir(), "ray").mkdir(exist_ok=True)
    from ray.cluster_utils import Cluster

    # Ray waits 30 s for a raylet and 60 s for its dashboard process to come up: on a loaded machine (the
    # tests run under nice) a start can miss that, so a start is tried up to START_TRIES times
    os.environ.setdefault("RAY_DASHBOARD_STARTUP_TIMEOUT_S", "300")
    results = []
    t0 = time.perf_counter()
    cluster = None
    for attempt in range(1, START_TRIES + 1):
        try:
            cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False,
                                                                    "temp_dir": temp})
            cluster.add_node(num_cpus=1)
            cluster.wait_for_nodes()
            break
        except Exception as e:  # Ray raises a bare Exception on a start timeout
            print(f"ray_cluster: start {attempt} of {START_TRIES} failed: {e}", file=sys.stderr)
            if cluster is not None:
                cluster.shutdown()
                cluster = None
            if attempt == START_TRIES:
                shutil.rmtree(temp, ignore_errors=True)
                raise
    try:
        started, address = time.perf_counter() - t0, cluster.address
        for command in plan["commands"]:
            argv = [a.replace("{address}", address) for a in command["argv"]]
            results.append(run(argv, pause, command.get("kill", False), command.get("env", {})))
    finally:
        cluster.shutdown()
        shutil.rmtree(temp, ignore_errors=True)
    Path(plan["result"]).write_text(json.dumps({"cluster_start_s": started, "address": address,
                                                "commands": results}, indent=1))
    return 0


def run(argv, pause: Path, kill: bool, env: dict) -> dict:
    armed, paused = pause / "armed", pause / "paused"
    paused.unlink(missing_ok=True)
    if kill:
        armed.touch()
    t = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "ttsjax.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, **env})
    killed = None
    try:
        if kill:
            while not paused.exists() or not paused.read_text().strip():
                if proc.poll() is not None or time.perf_counter() - t > 400:
                    break
                time.sleep(0.1)
            else:
                killed = int(paused.read_text())
                os.kill(killed, signal.SIGKILL)
            armed.unlink(missing_ok=True)
        out, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    alive = None
    if killed is not None:
        try:
            os.kill(killed, 0)
            alive = True
        except ProcessLookupError:
            alive = False
    return {"argv": argv, "rc": proc.returncode, "stdout": out[-3000:], "stderr": err[-3000:],
            "wall_s": time.perf_counter() - t, "killed_pid": killed, "killed_alive_after": alive}


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
