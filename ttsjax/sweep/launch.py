"""Running a planned sweep: every group through one `Evaluator.run_many` call (each configuration written to its
own results folder as its episodes finish), sweep.json kept current after every group, the summary rewritten.
Where a sweep runs (here, in-process); what it runs is `plan.py`'s.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import shutil
import time

from ttsjax.evaluation import runspec
from ttsjax.evaluation.progress import Progress
from ttsjax.sweep.errors import SweepError
from ttsjax.sweep.plan import make_groups, plan
from ttsjax.sweep.spec import RESUME_IGNORED, Sweep, load_sweep
from ttsjax.sweep.summary import write_summary


class SweepProgress:
    """One line on stderr: configurations done / total, the running group's episodes, elapsed time, ETA (a
    `Progress`: nothing when quiet or when stderr is not a terminal)."""

    def __init__(self, n_configs: int, n_done: int, n_groups: int, enabled: bool, stream=None):
        self.bar = Progress(1, enabled, stream)
        self.n_configs, self.configs_done, self.n_groups = n_configs, n_done, n_groups
        self.group_label, self.offset = "", 0

    def label(self) -> str:
        return f"configurations {self.configs_done}/{self.n_configs} | {self.group_label}"

    def start_group(self, index: int, total: int, done: int):
        self.group_label, self.offset = f"group {index + 1}/{self.n_groups}", done
        self.bar.restart(max(total, 1), done, self.label())

    def __call__(self, done, decision, active):
        self.bar.label(self.label())
        self.bar(self.offset + done, decision, active)

    def close(self):
        self.bar.close()


def _write_sweep_json(sweep: Sweep, sessions: list, complete: bool, argv) -> None:
    from ttsjax.evaluation import results as R

    doc = {"name": sweep.name, "grid_file": sweep.grid_file, "grid_format": sweep.format, "grid_text": sweep.text,
           "grid": R.jsonable(sweep.raw), "command": argv, "varied_keys": sweep.varied_keys,
           "configurations": [{"index": c.index, "name": c.name, "origin": c.origin, "group": c.group,
                               "varied": c.varied, "settings": c.settings, "splits": c.splits,
                               "episodes": len(c.episodes)} for c in sweep.configs],
           "groups": [g.describe() for g in sweep.groups], "sessions": sessions, "complete": complete}
    R.write_json(sweep.out / "sweep.json", R.jsonable(doc))


def _apply_renames(sweep: Sweep) -> None:
    """Move the folders of configurations whose name changed (two steps: the names may be swapped)."""
    for old, new in sweep.renames.items():
        (sweep.out / old).rename(sweep.out / f".renaming-{new}")
    for new in sweep.renames.values():
        (sweep.out / f".renaming-{new}").rename(sweep.out / new)


def _replace_old(sweep: Sweep) -> None:
    """--overwrite: delete the results folders of the sweep in `out` (and this grid's), its summary."""
    names = {c.name for c in sweep.configs} | {c["name"] for c in (sweep.old or {}).get("configurations", [])}
    for name in sorted(names):
        folder = sweep.out / name
        if folder.is_dir() and ((folder / "config.json").exists() or (folder / "episodes").is_dir()):
            shutil.rmtree(folder)
    for f in ("summary.csv", "summary.md", "sweep.json"):  # sweep.json last: killed before it, still a sweep
        (sweep.out / f).unlink(missing_ok=True)
    for c in sweep.configs:
        c.status, c.done, c.stored_max = "new", 0, None


def run_sweep(grid, out=None, *, overwrite: bool = False, quiet: bool = True, argv=None,
              evaluators: dict | None = None, flush_every: int | None = None, ray=None) -> dict:
    """Run (or continue) the sweep of grid file `grid` (or a `Sweep` from `plan`, whose out and overwrite
    then apply) in `out` (default results/sweeps/<name>). Returns
    {"out", "rows" (the summary), "metrics" {name: metrics}, "groups" (timings of this session)}.
    `evaluators`: a dict {EvalConfig: Evaluator} to reuse compiled programs across calls (tests);
    `flush_every`: write finished episodes every this many (default: the group's batch size).
    `ray`: a `ray_backend.RayOptions`: the groups run as Ray tasks (`_run_groups_ray`), connected before
    anything is written."""
    if isinstance(grid, Sweep):
        sweep, overwrite = grid, grid.overwrite
    else:
        sweep = plan(load_sweep(grid), out, overwrite)
    if ray is None:
        return _run_sweep(sweep, overwrite, quiet, argv, evaluators, flush_every, None)
    from ttsjax.sweep import ray_backend

    hosts = [g.id for g in sweep.groups if g.host and (overwrite or any(c.status != "done" for c in g.configs))]
    if hosts:
        raise SweepError(f"--ray runs the JAX-native proposers; group {hosts[0]} asks for a real VLM: run this "
                         "sweep without --ray")
    with ray_backend.connect(ray) as cluster:
        return _run_sweep(sweep, overwrite, quiet, argv, evaluators, flush_every, (cluster, ray))


def _run_sweep(sweep, overwrite, quiet, argv, evaluators, flush_every, ray) -> dict:
    if overwrite:
        _replace_old(sweep)
        sweep.groups = make_groups(sweep.configs)
    sweep.out.mkdir(parents=True, exist_ok=True)
    _apply_renames(sweep)
    sessions = list((sweep.old or {}).get("sessions", [])) if not overwrite else []
    session = {"started": datetime.datetime.now().isoformat(timespec="seconds"), "command": argv, "groups": [],
               "interrupted": False}
    sessions.append(session)
    _write_sweep_json(sweep, sessions, False, argv)
    evaluators = {} if evaluators is None else evaluators
    metrics: dict[str, dict] = {}
    for c in sweep.configs:
        if c.status == "done":
            metrics[c.name] = json.loads((sweep.out / c.name / "metrics.json").read_text())
    progress = SweepProgress(len(sweep.configs), len(metrics), len(sweep.groups), not quiet)
    t_start = time.perf_counter()

    def group_done(timing):
        session["groups"].append(timing)
        _write_sweep_json(sweep, sessions, False, argv)
        write_summary(sweep, metrics)

    pending = [(gi, group, todo) for gi, group in enumerate(sweep.groups)
               if (todo := [c for c in group.configs if c.status != "done"])]
    try:
        if ray is None:
            for gi, group, todo in pending:
                group_done(_run_group(sweep, gi, group, todo, evaluators, metrics, progress, flush_every))
        else:
            _run_groups_ray(*ray, sweep, pending, evaluators, metrics, progress, group_done)
    except BaseException:
        session["interrupted"] = True
        session["wall_s"] = time.perf_counter() - t_start
        _write_sweep_json(sweep, sessions, False, argv)
        progress.close()
        raise
    progress.close()
    session["wall_s"] = time.perf_counter() - t_start
    _write_sweep_json(sweep, sessions, True, argv)
    rows = write_summary(sweep, metrics)
    return {"out": sweep.out, "rows": rows, "metrics": metrics, "groups": session["groups"], "sweep": sweep,
            "wall_s": session["wall_s"]}


@dataclasses.dataclass
class GroupQueue:
    """One group's work in the sweep folder: its `members` (configurations with a slot in the stacked `params`),
    the union of their missing `episodes`, the `items` (position in `episodes`, member index, random-stream
    index) of one `run_many` call, a `RunWriter` per unfinished member and its episodes still `remaining`."""

    members: list
    params: list
    episodes: list
    items: list
    writers: dict
    remaining: dict
    total: int


def _open_group(sweep, group, todo, ev, host) -> GroupQueue:
    """The writers (resume=True) and the items of a group's unfinished configurations; RunWriter refusals and
    changed episode or map files raise before any item runs."""
    from ttsjax.evaluation import results as R
    from ttsjax.evaluation.settings import metric_names

    # every configuration of the group keeps its slot in the stacked parameters (the same compiled program as
    # an uninterrupted run); only the missing episodes of unfinished ones are queued
    members = group.configs if not group.host else todo
    queue = GroupQueue(members, [runspec.eval_params(ev, c.args()) for c in members], [], [], {}, {},
                       sum(len(c.episodes) for c in todo))
    union: dict[tuple, int] = {}          # (file, map file, split, id) -> position in `episodes`
    try:
        for ci, c in enumerate(members):
            if c.status == "done":
                continue
            folder = sweep.out / c.name
            rc = runspec.run_config(c.args(), c.splits, c.episodes, group.config, ev, host, queue.params[ci],
                                    folder, command="ttsjax sweep")
            rc.update({"settings": c.settings,
                       "sweep": {"name": sweep.name, "configuration": c.name, "index": c.index,
                                 "group": group.id, "out_dir": str(sweep.out)}})
            if changed := runspec.resume_problems(folder, rc):       # an episode or map file, named
                raise R.ConfigMismatchError(f"refusing to resume {folder}: {'; '.join(changed)}")
            queue.writers[ci] = R.RunWriter(folder, rc, resume=True, ignore_keys=RESUME_IGNORED,
                                            consolidate_every=0, metric_names=metric_names(group.config))
            done = queue.writers[ci].done_episode_ids()
            for k, e in enumerate(c.episodes):  # random stream: the position in its run, as `ttsjax run` has it
                if e.episode_id in done:
                    continue
                u = union.setdefault((e.source, e.map_file, e.split, e.episode_id), len(queue.episodes))
                if u == len(queue.episodes):
                    queue.episodes.append(e)
                queue.items.append((u, ci, k))
            queue.remaining[ci] = len(c.episodes) - len(done & {e.episode_id for e in c.episodes})
    except BaseException:
        _close_writers(queue)
        raise
    return queue


def _close_writers(queue: GroupQueue) -> None:
    for writer in queue.writers.values():  # interrupted: unlock the folders, keep their parts for the rerun
        writer.close()
    queue.writers.clear()


def _commit(queue: GroupQueue, ci: int, records, table, metrics, progress) -> None:
    """Write finished episodes of member `ci`; a member with none left is finalized (its metrics.json)."""
    if records:
        queue.writers[ci].append(records, table)
        queue.remaining[ci] -= len(records)
    if queue.remaining[ci] == 0:
        metrics[queue.members[ci].name] = queue.writers.pop(ci).finalize()
        queue.members[ci].status = "done"
        progress.configs_done += 1


def _run_group(sweep, gi, group, todo, evaluators, metrics, progress, flush_every) -> dict:
    """One group: one `run_many` call over every missing episode of its unfinished configurations."""
    from ttsjax.evaluation import loop as EV

    host, queue = None, None
    if group.host:
        from ttsjax.policy.vlm.factory import host_proposer

        host = host_proposer(todo[0].args(), run_dir=sweep.out / todo[0].name,
                             episodes=[e for c in todo for e in c.episodes])
        ev = EV.Evaluator(group.config, host_proposer=host)
    else:
        ev = evaluators.get(group.config)
        if ev is None:
            ev = evaluators[group.config] = EV.Evaluator(group.config)
    try:
        queue = _open_group(sweep, group, todo, ev, host)
        items = queue.items
        progress.start_group(gi, queue.total, queue.total - len(items))
        t0 = time.perf_counter()
        first = {}

        def on_decision(d, active, finished):
            first.setdefault("s", time.perf_counter() - t0)
            progress(finished, d, active)

        for ci in [ci for ci, n in queue.remaining.items() if n == 0]:
            _commit(queue, ci, [], None, metrics, progress)
        if items:
            # a resumed group is padded to every member's episodes, finished or not: the uninterrupted one's shapes
            every = {(e.source, e.map_file, e.split, e.episode_id): e for c in queue.members for e in c.episodes}
            resumed = len(items) < sum(len(c.episodes) for c in queue.members)
            for ci, records, table in ev.run_many(queue.episodes, queue.params, items, group.seed, on_decision,
                                                  flush_every, pad_episodes=list(every.values()) if resumed else None):
                _commit(queue, ci, records, table, metrics, progress)
        progress(queue.total - progress.offset, None, None)
        return {"id": group.id, "configurations": [c.name for c in todo], "episodes": len(items),
                "wall_s": time.perf_counter() - t0, "first_decision_s": first.get("s", 0.0)}
    finally:
        if queue is not None:
            _close_writers(queue)
        if host is not None:
            runspec.close_host(host, sweep.out / todo[0].name)


def _run_groups_ray(cluster, options, sweep, pending, evaluators, metrics, progress, group_done) -> None:
    """Every pending group at once on a Ray cluster: one task per group, or per shard of `options.shard`
    items (default: the group's batch size) when a group has more; each task's results committed by this
    process as the task returns, a group's timing reported (`group_done`) once its last shard is in."""
    from ttsjax.evaluation import loop as EV
    from ttsjax.sweep import ray_backend

    tasks = ray_backend.Tasks(cluster, options)
    queues: dict[int, GroupQueue] = {}
    left: dict[int, int] = {}
    t0: dict[int, float] = {}
    try:
        for gi, group, todo in pending:
            ev = evaluators.get(group.config)
            if ev is None:    # the driver's evaluator builds parameters and configs; it compiles nothing
                ev = evaluators[group.config] = EV.Evaluator(group.config)
            queue = queues[gi] = _open_group(sweep, group, todo, ev, None)
            for ci in [ci for ci, n in queue.remaining.items() if n == 0]:
                _commit(queue, ci, [], None, metrics, progress)
            size = options.shard or group.config.batch_size
            task_config = dataclasses.replace(group.config, batch_size=max(1, min(group.config.batch_size, size)))
            params_ref = cluster.put([ray_backend.host_params(p) for p in queue.params])
            shards = ray_backend.chunks(queue.items, size)
            for n, shard in enumerate(shards):
                used = sorted({u for u, _, _ in shard})
                local = {u: i for i, u in enumerate(used)}
                tasks.submit((gi, n), task_config, params_ref, [queue.episodes[u] for u in used],
                             [(local[u], ci, k) for u, ci, k in shard], group.seed)
            left[gi], t0[gi] = len(shards), time.perf_counter()
            if not shards:
                group_done({"id": group.id, "configurations": [c.name for c in todo], "episodes": 0,
                            "wall_s": 0.0, "first_decision_s": 0.0})
        total = sum(q.total for q in queues.values())
        done = total - sum(len(q.items) for q in queues.values())
        progress.start_group(0, total, done)
        progress.group_label = f"{len(pending)} groups on Ray"
        first: dict[int, float] = {}
        for (gi, _), results, info in tasks.results():
            queue = queues[gi]
            for ci, records, table in results:
                _commit(queue, ci, records, table, metrics, progress)
                done += len(records)
            progress(done - progress.offset, None, None)
            first[gi] = min(first.get(gi, math.inf), info["first_decision_s"])
            left[gi] -= 1
            if left[gi] == 0:
                group, todo = next((g, t) for i, g, t in pending if i == gi)
                group_done({"id": group.id, "configurations": [c.name for c in todo],
                            "episodes": len(queue.items), "wall_s": time.perf_counter() - t0[gi],
                            "first_decision_s": first[gi], "ray_tasks": [i for i in tasks.info
                                                                         if i["shard"][0] == gi]})
    finally:
        for queue in queues.values():
            _close_writers(queue)
