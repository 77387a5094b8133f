"""Ray on this machine, in one run: throughput of 1 against 2 Ray workers on the same episodes, and Ray's overhead
per task. Writes results/bench/ray_scaling.json (docs/scale_ray.md has the table).

    unshare --net --pid --fork --mount-proc sh -c 'ip link set lo up && python benchmarks/bench_ray.py'
    python benchmarks/bench_ray.py --episodes 32 --shard 8 --address 127.0.0.1:6379     # an existing cluster

The cluster (default: `ray.init` here with --cpus CPUs, in a fresh network namespace as above so that its
traffic stays on loopback) runs the same shards (`ttsjax.sweep.ray_backend.run_shard`, --shard episodes each)
twice per repeat: once with every task declaring all --cpus CPUs (one task at a time: 1 worker), once with
each declaring one (--cpus tasks at once: 2 workers on 2 CPUs). Both settings first run once untimed, so
every worker has compiled its step (each worker process compiles once; the persistent compilation cache
makes the second one cheap). Per setting: wall seconds and episodes per second; their ratio.
Overhead: an empty task's round trip (submit, schedule, run, fetch; median of --empty tasks, after a warm-up)
and, per shard run alone on a warm worker, its wall time (submit to result, Arrow tables included) minus the
seconds spent inside it.
Floats: the last 2-worker round's episodes and decisions against one local run of the same episodes at batch
size --local-batch (default: all in one batch): discrete outcomes compared, the largest float differences.
Timings on a shared machine: quote the ratios, measured side by side.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from ttsjax.cli.common import setup_jax  # noqa: E402
from ttsjax.evaluation import loop as EV  # noqa: E402
from ttsjax.sweep import ray_backend  # noqa: E402
from ttsjax.world import episodes as E  # noqa: E402


def timed_round(ray, options, config, params_ref, episodes, shard, seed=0):
    """All shards once, with `options` (what each task declares): (wall seconds, per-task info, records,
    decision tables)."""
    tasks = ray_backend.Tasks(ray, options)
    index = list(range(len(episodes)))
    t = time.perf_counter()
    for n, part in enumerate(ray_backend.chunks(index, shard)):
        tasks.submit(n, config, params_ref, [episodes[i] for i in part], [(j, 0, i) for j, i in enumerate(part)],
                     seed)
    records, tables = [], []
    for _, results, _ in tasks.results():
        for _, recs, table in results:
            records += recs
            tables.append(table)
    assert len(records) == len(episodes), (len(records), len(episodes))
    return time.perf_counter() - t, tasks.info, records, tables


def rounding(ray_records, ray_tables, local_records, local_tables) -> dict:
    """Discrete outcomes compared (must be equal) and the largest float differences, Ray against local."""
    import numpy as np
    import pyarrow as pa

    from ttsjax.evaluation import metrics as M

    mine = {r.episode_id: r for r in ray_records}
    pe = lambda recs: {r.episode_id: v for r, v in zip(recs, M.per_episode(recs, ("NE", "SPL"))["NE"][0])}  # noqa: E731
    ne_ray, ne_local = pe(ray_records), pe(local_records)
    same, path, ne = True, 0.0, 0.0
    for r in local_records:
        o = mine[r.episode_id]
        same &= (o.termination, o.collision, o.decisions, o.stop_index, o.tokens) == (
            r.termination, r.collision, r.decisions, r.stop_index, r.tokens)
        if o.decisions == r.decisions:
            path = max(path, float(np.max(np.abs(o.path - r.path))))
        ne = max(ne, abs(float(ne_ray[r.episode_id]) - float(ne_local[r.episode_id])))
    key = lambda t: {(e, s): i for i, (e, s) in enumerate(zip(t.column("episode_id").to_pylist(),  # noqa: E731
                                                              t.column("step").to_pylist()))}
    a, b = pa.concat_tables(ray_tables), pa.concat_tables(local_tables)
    ka, kb = key(a), key(b)
    chosen_a, chosen_b = a.column("chosen").to_pylist(), b.column("chosen").to_pylist()
    cand_a, cand_b = a.column("candidates").to_pylist(), b.column("candidates").to_pylist()
    same_chosen, cand, chosen_wp = True, 0.0, 0.0
    wp_a, wp_b = a.column("waypoint").to_pylist(), b.column("waypoint").to_pylist()
    for k, j in kb.items():
        i = ka.get(k)
        if i is None:
            same_chosen = False
            continue
        same_chosen &= chosen_a[i] == chosen_b[j]
        cand = max(cand, float(np.max(np.abs(np.array(cand_a[i]) - np.array(cand_b[j])))))
        chosen_wp = max(chosen_wp, float(np.max(np.abs(np.array(wp_a[i]) - np.array(wp_b[j])))))
    return {"discrete_identical": bool(same and same_chosen and len(ka) == len(kb)),
            "max_abs_path_m": path, "max_abs_ne_m": ne, "max_abs_chosen_waypoint_m": chosen_wp,
            "max_abs_candidate_m": cand, "decisions": len(kb)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="ts")
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--shard", type=int, default=8, help="episodes per task (its batch size too)")
    ap.add_argument("--cpus", type=int, default=2, help="CPUs of the local cluster (and tasks at once at most)")
    ap.add_argument("--engine", default="rigid")
    ap.add_argument("--resolution", type=int, default=16)
    ap.add_argument("--par", type=int, default=3)
    ap.add_argument("--ser", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--empty", type=int, default=50, help="empty tasks for the round trip")
    ap.add_argument("--address", default="local")
    ap.add_argument("--local-batch", type=int, default=None,
                    help="batch size of the local reference run (default: every episode in one batch)")
    ap.add_argument("--out", default="results/bench/ray_scaling.json")
    args = ap.parse_args()
    setup_jax()
    episodes = E.load_split(args.split)[: args.episodes]
    config = EV.EvalConfig(p_max=args.par, s_max=args.ser, engine=args.engine, resolution=args.resolution,
                           batch_size=args.shard)
    params = EV.Evaluator(config).default_params()
    if args.address == "local":     # exactly --cpus CPUs (connect("local") would take every CPU)
        ray_backend.import_ray().init(num_cpus=args.cpus, include_dashboard=False)
    with ray_backend.connect(ray_backend.RayOptions(args.address)) as ray:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        params_ref = ray.put([ray_backend.host_params(params)])
        settings = {"1 worker": ray_backend.RayOptions(args.address, num_cpus=cpus),
                    f"{cpus} workers": ray_backend.RayOptions(args.address, num_cpus=1)}
        warm = {name: timed_round(ray, o, config, params_ref, episodes, args.shard)[0] for name, o in settings.items()}
        rounds = {name: [] for name in settings}
        infos = []
        for _ in range(args.repeats):
            for name, o in settings.items():
                wall, info, ray_records, ray_tables = timed_round(ray, o, config, params_ref, episodes, args.shard)
                rounds[name].append(wall)
                infos += info

        # one shard at a time on warm workers: a task's wall minus its in-task time is then Ray's alone
        # (scheduling, arguments out, Arrow tables back), without queueing behind other shards
        sequential = []
        for part in ray_backend.chunks(list(range(len(episodes))), args.shard):
            sub = [episodes[i] for i in part]
            sequential += timed_round(ray, settings[f"{cpus} workers"], config, params_ref, sub, args.shard)[1]

        @ray.remote(num_cpus=0)
        def empty():
            return None

        ray.get([empty.remote() for _ in range(5)])
        trips = []
        for _ in range(args.empty):
            t = time.perf_counter()
            ray.get(empty.remote())
            trips.append(time.perf_counter() - t)
        if args.address == "local":
            ray.shutdown()
    # the same episodes flown here in one local run at batch size --local-batch (default: all of them)
    local_config = dataclasses.replace(config, batch_size=args.local_batch or len(episodes))
    local_records, local_tables = [], []
    ev = EV.Evaluator(local_config)
    t = time.perf_counter()
    for recs, table in ev.run(episodes, ev.default_params(), 0):
        local_records += recs
        local_tables.append(table)
    local_wall = time.perf_counter() - t
    walls = {name: statistics.median(v) for name, v in rounds.items()}
    one, many = walls["1 worker"], walls[f"{cpus} workers"]
    overhead = [i["wall_s"] - i["in_task_s"] for i in sequential]
    doc = {
        "what": "1 vs N Ray workers on the same shards; Ray's overhead per task (benchmarks/bench_ray.py)",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "cluster_cpus": cpus,
                    "address": args.address, "note": "a shared machine: other jobs were running"},
        "setup": {"split": args.split, "episodes": len(episodes), "shard": args.shard,
                  "shards": len(ray_backend.chunks(episodes, args.shard)), "repeats": args.repeats,
                  "eval": dataclasses.asdict(config)},
        "warmup_wall_s": warm,
        "wall_s": walls, "walls_s": rounds,
        "episodes_per_s": {name: len(episodes) / w for name, w in walls.items()},
        "speedup": one / many,
        "empty_task_round_trip_ms": {"median": 1e3 * statistics.median(trips), "min": 1e3 * min(trips),
                                     "max": 1e3 * max(trips), "n": len(trips)},
        "shard_overhead_s": {"median": statistics.median(overhead), "min": min(overhead), "max": max(overhead),
                             "n": len(overhead), "how": "one shard at a time, warm workers: wall - in-task"},
        "shard_in_task_s_median": statistics.median(i["in_task_s"] for i in sequential),
        "timed_round_tasks": infos,
        "local_reference": {"batch_size": local_config.batch_size, "wall_s_incl_compile": local_wall,
                            **rounding(ray_records, ray_tables, local_records, local_tables)},
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
    print(f"{len(episodes)} {args.split} episodes in shards of {args.shard}: 1 worker {one:.1f} s, {cpus} workers "
          f"{many:.1f} s: {one / many:.2f}x")
    print(f"empty task round trip {doc['empty_task_round_trip_ms']['median']:.2f} ms (median); shard wall minus "
          f"in-task {doc['shard_overhead_s']['median'] * 1e3:.0f} ms (median of {len(overhead)})")
    ref = doc["local_reference"]
    print(f"against one local run at batch {ref['batch_size']}: discrete outcomes identical: "
          f"{ref['discrete_identical']}; max |path| {ref['max_abs_path_m']:.2e} m, |NE| {ref['max_abs_ne_m']:.2e} m, "
          f"|candidate| {ref['max_abs_candidate_m']:.2e} m")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
