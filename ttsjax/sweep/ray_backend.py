"""Ray as a launcher for `ttsjax run --ray ADDRESS` and `ttsjax sweep --ray ADDRESS` (the optional extra `[ray]`,
docs/scale_ray.md). What runs is the evaluator's (`Evaluator.run_many` over a shard of items); where it runs is a
Ray cluster's workers; the driver alone writes results.

  ADDRESS   `local` (start an in-process cluster), `auto` (the cluster this machine belongs to), `HOST:PORT`
            (a head node's GCS port, `ray start --head --port`), or `ray://HOST:PORT` (Ray Client).
  a task    one shard: `run_shard(config, params, episodes, items, seed, ...)` on a worker, declaring
            `num_cpus` / `num_gpus`, retried by Ray (`max_retries`) when its worker dies. It returns, per
            configuration, its finished episodes as an Arrow table (`results.episodes_table`) and their
            decisions table: no shared filesystem is needed, and the driver writes the results folder with
            the usual commit protocol, so resume and kill -9 semantics are `ttsjax run`'s. A shard's results
            are committed once, when its task has returned: a retried task's first attempt left nothing.
  streams   an item keeps its random-stream index (its position in the run), and under `streams="crn"` an
            episode's draws depend on its id alone, so a shard draws what the local run draws. The shard runs
            at batch size min(batch_size, shard size): floats may round differently (docs/scale_ray.md).

Ray is imported only here, and only when --ray is given; without it --ray is a user error saying how to get it.
TTSJAX_TEST_RAY_PAUSE=<folder> (tests only): while <folder>/armed exists, the first task to finish a decision
writes its pid to <folder>/paused and waits up to 120 s, so a test can kill its worker mid-task.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import logging
import math
import os
import socket
import tempfile
import time
import warnings
from pathlib import Path
from typing import Sequence

from ttsjax.evaluation.options import SettingsError

ADDRESS_FORMS = "local, auto or HOST:PORT (a head node's `ray start --head --port`)"
INSTALL_HINT = "pip install 'ttsjax[ray]' (or pip install 'ray[default]')"
PAUSE_ENV = "TTSJAX_TEST_RAY_PAUSE"
PROBE_TIMEOUT_S = 5.0


class RayUnavailable(SettingsError):
    """--ray cannot be used: Ray is not installed, the address is malformed or unreachable. A user error."""


class ShardFailed(RuntimeError):
    """A task failed for good (its retries spent, or an error in it); committed shards stay for --resume."""


@dataclasses.dataclass(frozen=True)
class RayOptions:
    """Where and how tasks run. address: see the module docstring; num_cpus / num_gpus: what each task declares
    (Ray schedules a task on a node with that much free); shard: items per task (None: the default of the
    command); max_retries: how often Ray reruns a task whose worker died."""

    address: str
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    shard: int | None = None
    max_retries: int = 3


def import_ray():
    try:
        import ray
    except ImportError:
        raise RayUnavailable(f"--ray needs Ray, which is not installed: {INSTALL_HINT}") from None
    return ray


def _host_port(address: str) -> tuple[str, int]:
    text = address[len("ray://"):] if address.startswith("ray://") else address
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise RayUnavailable(f"--ray {address!r}: expected {ADDRESS_FORMS}")
    return host.strip("[]"), int(port)


def check_address(address: str) -> None:
    """RayUnavailable unless `address` is one of the ADDRESS_FORMS and, for HOST:PORT, reachable (`probe`):
    what a command checks first, before it reads or writes anything."""
    if address not in ("local", "auto"):
        probe(address)


def probe(address: str) -> None:
    """RayUnavailable unless something accepts TCP connections at HOST:PORT within PROBE_TIMEOUT_S (ray.init
    alone waits about two minutes (measured, Ray 2.61) before it gives up on a wrong address)."""
    host, port = _host_port(address)
    try:
        socket.create_connection((host, port), timeout=PROBE_TIMEOUT_S).close()
    except OSError as e:
        raise RayUnavailable(f"cannot reach the Ray cluster at {address} ({e.strerror or e}); is `ray start "
                             "--head` running there, and is the port open?") from None


@contextlib.contextmanager
def connect(options: RayOptions):
    """The `ray` module, connected to `options.address` for the duration (disconnected after; a cluster that
    `local` started is ended). RayUnavailable for a malformed or unreachable address, a refused token."""
    ray = import_ray()
    address = options.address
    if ray.is_initialized():        # a caller (a library user, a test) connected already: use its connection
        yield ray
        return
    if address not in ("local", "auto"):
        probe(address)
    try:
        if address == "local":
            with warnings.catch_warnings():   # JAX warns of any fork; Ray's are subprocess fork + exec
                warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
                ray.init(include_dashboard=False, logging_level=logging.WARNING)
        else:
            ray.init(address=address, logging_level=logging.WARNING)
    except (ConnectionError, TimeoutError, RuntimeError) as e:   # AuthenticationError is a ConnectionError
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise RayUnavailable(f"cannot connect to the Ray cluster at {address}: {first}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def worker_slots(ray, options: RayOptions) -> int:
    """How many tasks the cluster runs at once (its CPUs or GPUs over what a task declares), at least 1."""
    total = ray.cluster_resources()
    if options.num_gpus > 0:
        return max(1, int(total.get("GPU", 0) // options.num_gpus))
    return max(1, int(total.get("CPU", 1) // max(options.num_cpus, 1e-9)))


def chunks(items: Sequence, size: int) -> list[list]:
    """`items` in consecutive shards of `size` (the last may be smaller)."""
    return [list(items[i: i + size]) for i in range(0, len(items), max(1, size))]


def run_shard_size(n_items: int, batch_size: int, slots: int) -> int:
    """`ttsjax run`'s default shard: every worker gets work (n / slots), a shard at most one batch."""
    return max(1, min(batch_size, math.ceil(n_items / max(slots, 1))))


def host_params(params):
    """EvalParams with NumPy leaves: sent to workers without a device array (a worker picks its own device)."""
    import jax
    import numpy as np

    return jax.tree.map(np.asarray, params)


def map_files(episodes) -> dict[str, bytes]:
    """{path: bytes} of the map files of your own the episodes fly in (committed maps ship with ttsjax)."""
    return {e.map_file: Path(e.map_file).read_bytes() for e in episodes if getattr(e, "map_file", None)}


# ---- the task (runs on a worker) ---------------------------------------------------------------------------

_EVALUATORS: dict = {}   # per worker process, by EvalConfig: a reused worker keeps its compiled programs


def _worker_setup(platforms: str | None) -> None:
    """JAX on a worker as `ttsjax.cli.common.setup_jax` sets it up (this layer cannot import the CLI): the
    driver's platform unless the task asked for GPUs, the persistent compilation cache in TTSJAX_JAX_CACHE."""
    import jax

    if platforms and "JAX_PLATFORMS" not in os.environ:
        os.environ["JAX_PLATFORMS"] = platforms
        with contextlib.suppress(Exception):   # a reused worker has its backend already
            jax.config.update("jax_platforms", platforms)
    cache = os.environ.get("TTSJAX_JAX_CACHE", str(Path.home() / ".cache" / "ttsjax" / "jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def local_maps(episodes, files: dict[str, bytes], folder=None):
    """Episodes whose map file is missing or differs here point at a copy of the driver's bytes, in `folder`
    (default: the temp folder's ttsjax-ray-maps/), named by their sha256."""
    if not files:
        return list(episodes)
    folder = Path(folder) if folder is not None else Path(tempfile.gettempdir()) / "ttsjax-ray-maps"
    local = {}
    for path, data in files.items():
        p = Path(path)
        if not (p.is_file() and p.read_bytes() == data):
            p = folder / f"{hashlib.sha256(data).hexdigest()}{p.suffix}"
            if not p.exists():
                folder.mkdir(parents=True, exist_ok=True)
                tmp = p.with_name(p.name + f".tmp-{os.getpid()}")
                tmp.write_bytes(data)
                tmp.replace(p)
        local[path] = str(p)
    return [dataclasses.replace(e, map_file=local[e.map_file]) if getattr(e, "map_file", None) else e
            for e in episodes]


def _pause_hook():
    """The test-only pause (module docstring): a callback for `run_many`'s on_decision, or None."""
    folder = os.environ.get(PAUSE_ENV)
    if not folder:
        return None

    def on_decision(d, active, finished):
        if not (Path(folder) / "armed").exists():
            return
        try:
            fd = os.open(Path(folder) / "paused", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        time.sleep(120)

    return on_decision


def run_shard(config, params, episodes, items, seed: int, platforms: str | None = None,
              files: dict[str, bytes] | None = None):
    """One task: `Evaluator(config).run_many(episodes, params, items, seed)` in full. Returns
    ([(config index, episodes table, decisions table)], info) with info {"pid", "node", "items", "in_task_s",
    "first_decision_s"}: nothing of a shard leaves its worker before all of it is done."""
    import pyarrow as pa

    _worker_setup(platforms)
    from ttsjax.evaluation import loop as EV
    from ttsjax.evaluation import results as R

    t0 = time.perf_counter()
    episodes = local_maps(episodes, files or {})
    ev = _EVALUATORS.get(config)
    if ev is None:
        ev = _EVALUATORS[config] = EV.Evaluator(config)
    first = {}
    pause = _pause_hook()

    def on_decision(d, active, finished):
        first.setdefault("s", time.perf_counter() - t0)
        if pause is not None:
            pause(d, active, finished)

    by_config: dict[int, tuple[list, list]] = {}
    for c, records, table in ev.run_many(episodes, list(params), items, seed, on_decision, len(items)):
        recs, tables = by_config.setdefault(c, ([], []))
        recs += records
        tables.append(table)
    results = [(c, R.episodes_table(recs), pa.concat_tables(tables)) for c, (recs, tables) in sorted(by_config.items())]
    node = None
    with contextlib.suppress(Exception):
        import ray

        node = ray.get_runtime_context().get_node_id()
    return results, {"pid": os.getpid(), "node": node, "items": len(items), "in_task_s": time.perf_counter() - t0,
                     "first_decision_s": first.get("s", 0.0)}


# ---- the driver -------------------------------------------------------------------------------------------

class Tasks:
    """Submits shards and hands back their results in the order they finish; on leaving (an error, Ctrl-C),
    cancels what is still running. `info` collects each finished task's info plus its "wall_s" (submit to
    result) and "shard" key."""

    def __init__(self, ray, options: RayOptions):
        self.ray, self.options = ray, options
        self.remote = ray.remote(run_shard).options(num_cpus=options.num_cpus, num_gpus=options.num_gpus,
                                                    max_retries=options.max_retries, retry_exceptions=False)
        gpus = options.num_gpus > 0
        self.platforms = None if gpus else os.environ.get("JAX_PLATFORMS")
        self.pending: dict = {}
        self.info: list[dict] = []

    def submit(self, key, config, params_ref, episodes, items, seed: int) -> None:
        ref = self.remote.remote(config, params_ref, list(episodes), list(items), int(seed), self.platforms,
                                 map_files(episodes))
        self.pending[ref] = (key, time.perf_counter())

    def results(self):
        """Yields (key, [(config index, records, decisions table)], info) as tasks finish."""
        from ttsjax.evaluation import results as R

        try:
            while self.pending:
                ready, _ = self.ray.wait(list(self.pending), num_returns=1)
                key, sent = self.pending.pop(ready[0])
                try:
                    shard, info = self.ray.get(ready[0])
                except self.ray.exceptions.RayError as e:
                    first = (str(e).strip().splitlines() or [type(e).__name__])[0]
                    raise ShardFailed(f"a Ray task (shard {key}) failed: {type(e).__name__}: {first}") from e
                info = {**info, "wall_s": time.perf_counter() - sent, "shard": key}
                self.info.append(info)
                yield key, [(c, R.records_from_table(eps), dec) for c, eps, dec in shard], info
        finally:
            for ref in self.pending:
                with contextlib.suppress(Exception):
                    self.ray.cancel(ref, force=True)
            self.pending.clear()


def evaluate(episodes, config, params, options: RayOptions, *, out_dir, run_config: dict, resume: bool = False,
             overwrite: bool = False, seed: int = 0, progress=None):
    """`ttsjax.evaluation.loop.evaluate` on a Ray cluster: the episodes not yet committed in `out_dir`, in shards
    of `options.shard` (default `run_shard_size`), one task each; each shard committed as one part when its
    task returns. Returns (records in input order, metrics, timing) like `evaluate`, timing with "ray"
    (slots, shards, shard size, per-task info)."""
    from ttsjax.evaluation import results as R
    from ttsjax.evaluation.settings import metric_names

    episodes = list(episodes)
    index = {e.episode_id: i for i, e in enumerate(episodes)}
    with connect(options) as ray:          # before the folder is touched: a bad address writes nothing
        t0 = time.perf_counter()
        writer = R.RunWriter(out_dir, run_config, resume=resume, overwrite=overwrite,
                             metric_names=metric_names(config))
        try:
            done = writer.done_episode_ids()
            todo = [i for i, e in enumerate(episodes) if e.episode_id not in done]
            slots = worker_slots(ray, options)
            size = options.shard or run_shard_size(len(todo), config.batch_size, slots)
            task_config = dataclasses.replace(config, batch_size=max(1, min(config.batch_size, size)))
            tasks = Tasks(ray, options)
            params_ref = ray.put([host_params(params)])
            for n, shard in enumerate(chunks(todo, size)):
                tasks.submit(n, task_config, params_ref, [episodes[i] for i in shard],
                             [(j, 0, i) for j, i in enumerate(shard)], seed)
            records, written = [], len(episodes) - len(todo)
            for _, shard_results, _ in tasks.results():
                for _, recs, table in shard_results:
                    writer.append(recs, table)
                    records += recs
                    written += len(recs)
                if progress:
                    progress(written, None, None)
            wall = time.perf_counter() - t0
            metrics = writer.finalize()
        finally:
            writer.close()
    records.sort(key=lambda r: index[r.episode_id])
    first = min((i["first_decision_s"] for i in tasks.info), default=0.0)
    return records, metrics, {"wall_s": wall, "first_decision_s": first, "episodes": len(todo),
                              "ray": {"slots": slots, "shard_size": size, "shards": len(tasks.info),
                                      "tasks": tasks.info}}
