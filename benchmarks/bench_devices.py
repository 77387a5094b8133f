"""One machine's devices: the same episodes flown with the slot axis on 1 and on N host devices (or GPUs), each
device count in its own worker process (the host device count is fixed when JAX starts), in one run of this
script so the ratio is measured under the same load. Every worker first runs the evaluation once (compile; its
time to the first decision is reported), then the timed warm runs go round robin over the workers (`--repeats`
rounds: 1, 2, 1, 2, ...; one worker computes at a time), so a load that drifts during the run hits every device
count alike; each count's figure is its median warm run. Outcomes are compared episode by episode. Writes
results/bench/devices_scaling.json.

    python benchmarks/bench_devices.py                                  # 256 ts, rigid, Par 3 Ser 2, 16², 1 vs 2
    python benchmarks/bench_devices.py --episodes 64 --repeats 1        # a quick look
    python benchmarks/bench_devices.py --platform gpu --devices 1       # on an accelerator (device_check.sh)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def worker(args) -> None:
    """Compile and run once, report; then one timed run per line read from stdin, each reported as a JSON line."""
    from ttsjax.cli.common import setup_jax

    where = setup_jax(args.platform, args.n)
    import jax
    import numpy as np

    from ttsjax.evaluation import loop as EV
    from ttsjax.evaluation import metrics as M
    from ttsjax.world import episodes as E

    eps = E.load_split(args.split)[: args.episodes]
    batch = -(-min(args.batch_size, len(eps)) // where["devices"]) * where["devices"]
    config = EV.EvalConfig(p_max=args.par, s_max=args.ser, engine=args.engine, resolution=args.resolution,
                           batch_size=batch)
    ev = EV.Evaluator(config, devices=where["devices"])
    params = ev.default_params(args.par, args.ser)

    def once():
        t0 = time.perf_counter()
        recs, _, timing = EV.evaluate(eps, config, params, evaluator=ev)
        return recs, {"wall_s": time.perf_counter() - t0, "first_decision_s": timing["first_decision_s"]}

    recs, cold = once()
    pe = M.per_episode(recs, ("SR", "NE"))
    print(json.dumps({
        "devices": where["devices"], "platform": where["platform"], "device_kinds": where["device_kinds"],
        "batch_size": batch, "cold": cold, "episode_decisions": sum(r.decisions for r in recs),
        "outcomes": {r.episode_id: [r.termination, bool(pe["SR"][0][i]), r.decisions, r.stop_index]
                     for i, r in enumerate(recs)},
        "ne": {r.episode_id: float(pe["NE"][0][i]) for i, r in enumerate(recs)},
        "jax": jax.__version__, "ne_mean": float(np.mean(pe["NE"][0]))}), flush=True)
    for _ in sys.stdin:
        print(json.dumps(once()[1]), flush=True)


def read_json(proc) -> dict:
    """The worker's next JSON line (anything else it prints is passed through)."""
    for line in proc.stdout:
        if line.startswith("{"):
            return json.loads(line)
        print(line, end="")
    raise RuntimeError(f"worker exited with {proc.wait()}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="ts")
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--engine", default="rigid")
    ap.add_argument("--resolution", type=int, default=16)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--par", type=int, default=3)
    ap.add_argument("--ser", type=int, default=2)
    ap.add_argument("--devices", default="1,2", help="comma-separated device counts, each in its own process")
    ap.add_argument("--platform", default="cpu")
    ap.add_argument("--out", default="results/bench/devices_scaling.json")
    ap.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--repeats", type=int, default=3, help="timed warm runs per device count, round robin")
    args = ap.parse_args()
    if args.worker is not None:
        args.n = args.worker
        worker(args)
        return
    counts = [int(c) for c in args.devices.split(",")]
    procs, results = [], []
    try:
        for n in counts:   # one at a time: compiles do not overlap
            cmd = [sys.executable, __file__, "--worker", str(n)] + [
                f"--{k.replace('_', '-')}={v}" for k, v in vars(args).items()
                if k not in ("worker", "out", "devices", "repeats")]
            print(f"devices {n}: {' '.join(cmd[1:])}", flush=True)
            procs.append(subprocess.Popen(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True))
            results.append(read_json(procs[-1]))
            results[-1]["warm_runs"] = []
            print(f"  cold {results[-1]['cold']['wall_s']:.1f} s (first decision "
                  f"{results[-1]['cold']['first_decision_s']:.1f} s)", flush=True)
        for rep in range(args.repeats):
            for proc, r in zip(procs, results):
                proc.stdin.write("go\n")
                proc.stdin.flush()
                r["warm_runs"].append(read_json(proc))
                print(f"  round {rep + 1}, devices {r['devices']}: {r['warm_runs'][-1]['wall_s']:.1f} s", flush=True)
    finally:
        for proc in procs:
            proc.stdin.close()
            proc.wait(timeout=60)
    for r in results:
        walls = sorted(w["wall_s"] for w in r["warm_runs"])
        r["warm"] = {"wall_s": walls[len(walls) // 2], "runs_s": [w["wall_s"] for w in r["warm_runs"]]}
        r["episodes_per_s"] = args.episodes / r["warm"]["wall_s"]
        r["episode_decisions_per_s"] = r["episode_decisions"] / r["warm"]["wall_s"]
    base = results[0]
    rows = []
    for r in results:
        same = sum(r["outcomes"][k] == base["outcomes"][k] for k in base["outcomes"])
        ne = max(abs(r["ne"][k] - base["ne"][k]) for k in base["ne"] if r["outcomes"][k] == base["outcomes"][k])
        rows.append({k: r[k] for k in ("devices", "platform", "device_kinds", "batch_size", "cold", "warm",
                                       "episode_decisions", "episodes_per_s", "episode_decisions_per_s")}
                    | {"throughput_ratio": r["episodes_per_s"] / base["episodes_per_s"],
                       "outcomes_identical": same, "outcomes_compared": len(base["outcomes"]),
                       "max_ne_difference_m": ne})
    result = {
        "command": "python benchmarks/bench_devices.py " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()
            if v is not None and k not in ("out", "worker")),
        "episodes": args.episodes, "split": args.split, "repeats": args.repeats,
        "config": {"engine": args.engine, "resolution": args.resolution, "par": args.par, "ser": args.ser},
        "rows": rows,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "jax": base["jax"],
                    "note": "other jobs shared the cores while this ran: ratios within one run hold better than "
                            "the absolute figures"},
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    for r in rows:
        print(f"devices {r['devices']}: {r['episodes_per_s']:.2f} episodes/s warm, ratio {r['throughput_ratio']:.2f}, "
              f"outcomes identical {r['outcomes_identical']}/{r['outcomes_compared']}, max NE diff "
              f"{r['max_ne_difference_m']:.2e} m")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
