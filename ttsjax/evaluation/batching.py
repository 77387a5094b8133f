"""Continuous batching for `Evaluator.run_many`, with the host out of the compiled step's way.

`batch_slots` flies a queue of items (episode position, configuration index, random-stream index: read by
`env.init` under `streams="legacy"` only; "crn" keys an episode by its id, `EpisodeArrays.stream`) through
`batch_size` slots: a slot whose episode ends takes the next item, in queue order, the lowest slot first (the
baseline loop's order, so episodes end and are reported in the same order). Per decision the host does:
  1. wait for decision t and fetch, in one transfer, its `StepLog` and a slice of the loop state (every
     `LoopState` field but those in STATE_SKIPPED: what a record needs);
  2. find the slots whose episode ended at t; stage the incoming episodes (`Staging`) and put them in with
     one jitted call (`Programs.refill`: a scatter of the episodes and of their initial states, `env.init`
     vmapped inside the same program); a slot left empty is marked as padding (`real` False);
  3. with `tail == "shrink"` and the queue empty: move the live episodes into a smaller batch (below);
  4. dispatch decision t + 1 (JAX dispatch is asynchronous: the device computes it during steps 5-6; a host
     proposer's step blocks, so it is dispatched after step 6 instead: `overlap`);
  5. copy the log into a ring buffer of the last decisions (`LogRing`) and cut the rows of the episodes that
     ended at t out of it, one fancy index per log leaf;
  6. report progress; every `flush_every` finished items (and at the end) hand them to the consumer, which
     builds the records and hands a results part to the background writer (`PartWriter`).
Nothing is read per slot from the device and no array is updated leaf by leaf: the device sees one refill
and one step per decision. Staging is done in step 2, while the device is idle, on purpose: an episode's
arrays are built in NumPy but for one jitted call (its start state), and a JAX call waits for the CPU
client's threads while a step runs (the ~20 eager operations staging took before: 10-18 ms per episode during
a B = 256 step against 2.5-3 ms idle, 2 cores; in NumPy 1.1 ms idle).

Staging: each episode is exactly `Environment.load`'s arrays (`episode_host_arrays`, padded to the run's
pads; `episode_arrays` is the same on the device), built once per episode position, with `host_id` 0 (the
slot sets it: the MuJoCo depth backend's scene table is indexed by slot, and the episode's scene is
registered there when it enters a slot), and dropped after the last item that uses it is loaded (a sweep's
configurations share it). The code is generic
over the fields of `EpisodeArrays` and `LoopState` (tree maps); it names only `host_id` and `real` (the slot
protocol) and the state fields it does not fetch.

The tail (`EvalConfig.tail`; "compact" by default, with the default flight chunks): "full" (the baseline's loop)
keeps `batch_size` slots until the last episode ends, so the few episodes still flying when the queue runs dry pay
for the whole batch (flight, decision and detector are vmapped and cost the same for an ended slot: measured at B =
256, rigid, 16², a step with 4 live episodes costs 80 % of a full one).
"shrink": once the queue is empty, whenever the live episodes fit a smaller size of `tail_sizes(batch_size)`
(batch_size / 2**k, at least `TAIL_MIN`), they are gathered, in slot order, into a batch of that size (padded with
ended slots) and the step runs at that size. With a JAX-native proposer those sizes are compiled from the start on
a background thread (`prewarm`), and kept (the persistent compilation cache keeps them across runs). Discrete
outcomes do not change; floats move by XLA's per-shape rounding, as for a batch size change (docs/results.md).
"compact" (the default; needs `EvalConfig.flight_chunk` C > 0): the same smaller sizes, whole chunks only, and each
live episode moves to a position in its lane (position mod C), the lane's episodes filling the first chunks
(`compact_index`). The flight of a chunk does not depend on which chunk it is, and every other piece of the step is
per slot, so the numbers are those of "full" at the same chunk, bit for bit, the reporting order included
(`slot_rank`).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import time
from typing import Callable, Sequence

import jax
import numpy as np

from ttsjax.evaluation.env import Environment, EpisodeArrays, LoopState, StepLog, episode_host_arrays
from ttsjax.evaluation.settings import TAIL_MODES, TERM_RUNNING
from ttsjax.world import maps
from ttsjax.world.episodes import Episode
from ttsjax.world.scene import Geoms

TAIL_FACTOR = 2      # each smaller tail size is the previous one / TAIL_FACTOR ...
TAIL_MIN = 16        # ... and at least this many slots (below it a step costs little more than its overhead)
REFILL_BUCKET = 2    # refills are padded to a power of REFILL_BUCKET slots (few compiled shapes; 2 measured
#                      better than 4: less padding to copy, 0.7 s against 0.85 s of refills per 768 episodes)
STATE_SKIPPED = ("uav", "dist_history", "key", "depth", "depth_ok")   # LoopState fields not fetched (no record
#                                                                        needs them)


def tail_sizes(batch_size: int, tail: str = "shrink", multiple: int = 1, chunk: int = 0) -> tuple[int, ...]:
    """The static batch sizes a run may use, largest first: (batch_size,) for tail "full"; for "shrink" also
    batch_size // 2, // 4, ... while at least TAIL_MIN (batch 256: 256, 128, 64, 32, 16; batch 24: 24 only).
    Halving (not quartering) measured better (benchmarks/sim_tail.py): 768 ts episodes at B = 256 with a step cost
    linear in B spends 1.13x the ideal device time with halving, 1.24x with quartering, 1.96x without a tail
    (3,005 episodes: 1.03x, 1.06x, 1.24x); each size is one more compile, done in the background. `multiple`:
    the smaller sizes it does not divide are left out (a slot axis split over that many devices). "compact"
    (`chunk`: the flight chunk) keeps only sizes that are whole chunks on every device: the step then flies
    chunks of the same width at every size."""
    if tail not in TAIL_MODES:
        raise ValueError(f"unknown tail mode {tail!r}; valid: {TAIL_MODES}")
    sizes = [int(batch_size)]
    while tail != "full" and sizes[-1] // TAIL_FACTOR >= TAIL_MIN:
        sizes.append(sizes[-1] // TAIL_FACTOR)
    if tail == "compact":       # whole chunks on each of the `multiple` devices (each flies its own chunks)
        sizes = [s for s in sizes if s == sizes[0] or (s >= chunk * multiple and s % (chunk * multiple) == 0)]
    # a slot axis split over `multiple` devices (Evaluator(devices=...)) takes only sizes it divides
    return tuple(s for s in sizes if s == sizes[0] or s % multiple == 0)


def compact_index(live: np.ndarray, chunk: int, sizes: Sequence[int]) -> np.ndarray | None:
    """The tail "compact" move of a batch whose live slots are `live` (b,) bool: for the smallest size of
    `sizes` that holds them, `index` (size,) with index[p] the slot moved to position p, such that each live
    slot keeps its lane in its flight chunk (p = s mod chunk) and the live slots of a lane fill the first
    chunks; the other positions take ended slots. None when no smaller size holds them. With flights in chunks
    (`Environment.fly_batch`) and every other piece of the step per slot, the move changes no number
    (benchmarks/bench_flight_chunk.py; tests/test_batching.py compares a whole run with tail "full")."""
    b = live.shape[0]
    lanes = np.arange(b) % chunk
    need = max(int(np.bincount(lanes[live], minlength=chunk).max()), 1) * chunk
    fits = [s for s in sizes if s >= need and s < b]
    if not fits:
        return None
    size = min(fits)
    index = np.full(size, -1, np.int64)
    for j in range(chunk):
        mine = np.flatnonzero(live & (lanes == j))
        index[j + chunk * np.arange(len(mine))] = mine
    ended = np.flatnonzero(~live)
    index[index < 0] = ended[: int((index < 0).sum())]
    return index


def refill_bucket(n: int, cap: int) -> int:
    """Padded length of a refill of n slots: the smallest power of REFILL_BUCKET >= n, at most cap."""
    size = REFILL_BUCKET
    while size < n:
        size *= REFILL_BUCKET
    return min(size, cap)


def stage_episode(env: Environment, ep: Episode, pads) -> EpisodeArrays:
    """`env.load(ep, slot, pads)` as NumPy arrays with host_id 0, without registering the scene."""
    config = dataclasses.replace(env.config, path_bucket=pads[1])
    return episode_host_arrays(ep, 0, config, pads[0])


def register_scene(env: Environment, ep: Episode, slot: int) -> None:
    """What `env.load` registers: the episode's obstacles as the MuJoCo depth backend's scene `slot`."""
    if env.depth_host is not None:
        env.depth_host.register(slot, Geoms.concatenate([ep.object_geoms(), maps.episode_map(ep).geoms]))


def stack(trees):
    """Pytrees of NumPy arrays -> one pytree with a new leading axis."""
    return jax.tree.map(lambda *a: np.stack(a), *trees)


def state_slice(state: LoopState) -> LoopState:
    """The loop state without the fields in STATE_SKIPPED (None there): fetched every decision."""
    return state.replace(**{name: None for name in STATE_SKIPPED})


class Programs:
    """The jitted pieces of the loop around the step, built once per environment (shapes compile lazily).

    init(rows (B, ...), rng (B,), seed): `env.init` of every row (vmapped; bit-identical to the eager call).
    refill(eps, state, slots (R,), rows (R, ...), rng (R,), seed): rows and their initial states scattered
      into `slots` (an index >= B is dropped: padding).
    clear(eps, mask (B,)): `real` False where mask (a slot left empty).
    take(tree, index (b,)): every leaf gathered along its batch axis (the tail's move to a smaller batch)."""

    def __init__(self, env: Environment):
        def init(rows, rng, seed):
            return jax.vmap(env.init, in_axes=(0, None, 0))(rows, seed, rng)

        def refill(eps, state, slots, rows, rng, seed):
            put = lambda a, r: a.at[slots].set(r, mode="drop")  # noqa: E731
            return jax.tree.map(put, eps, rows), jax.tree.map(put, state, init(rows, rng, seed))

        self.init = jax.jit(init, static_argnums=2)
        self.refill = jax.jit(refill, static_argnames="seed", donate_argnums=(0, 1))
        self.clear = jax.jit(lambda eps, mask: eps.replace(real=eps.real & ~mask))
        self.take = jax.jit(lambda tree, index: jax.tree.map(lambda a: a[index], tree))


class Staging:
    """Host (NumPy) copies of the queue's episodes (`stage_episode`), one per episode position, built on first
    use and dropped once the last item using it has been taken. `seconds` accumulates the build time."""

    def __init__(self, env: Environment, episodes: Sequence[Episode], items, pads):
        self.env, self.episodes, self.items, self.pads = env, episodes, items, pads
        self._rows: dict[int, EpisodeArrays] = {}
        self._last = {k: j for j, (k, _, _) in enumerate(items)}
        self.seconds = 0.0

    def episode(self, k: int) -> EpisodeArrays:
        if k not in self._rows:
            t = time.perf_counter()
            self._rows[k] = stage_episode(self.env, self.episodes[k], self.pads)
            self.seconds += time.perf_counter() - t
        return self._rows[k]

    def take(self, j: int) -> EpisodeArrays:
        k = self.items[j][0]
        row = self.episode(k)
        if self._last[k] == j:
            del self._rows[k]
        return row


class LogRing:
    """The fetched logs of the last decisions, leaf by leaf in arrays (capacity, width, ...): decision t's
    log of b slots is row t % capacity, columns :b. The capacity doubles when the oldest live episode's first
    decision would be overwritten."""

    def __init__(self, width: int, capacity: int = 32):
        self.width, self.capacity, self.buf = width, capacity, None

    def write(self, t: int, log, oldest: int) -> None:
        if self.buf is None:
            self.buf = jax.tree.map(lambda a: np.zeros((self.capacity, self.width) + a.shape[1:], a.dtype), log)
        if t - oldest + 1 > self.capacity:
            cap = max(2 * self.capacity, t - oldest + 1)
            keep = np.arange(oldest, t)

            def grow(a):
                new = np.zeros((cap,) + a.shape[1:], a.dtype)
                new[keep % cap] = a[keep % self.capacity]
                return new

            self.buf, self.capacity = jax.tree.map(grow, self.buf), cap
        row = t % self.capacity

        def put(r, a):
            r[row, : a.shape[0]] = a

        jax.tree.map(put, self.buf, log)

    def gather(self, t_idx, s_idx):
        """Leaves (E, S, ...) at decisions t_idx (E, S) and slots s_idx (E, S)."""
        return jax.tree.map(lambda a: a[np.asarray(t_idx) % self.capacity, s_idx], self.buf)


@dataclasses.dataclass
class Finished:
    """One finished item: its index into the items, its loop-state slice at the end (`state_slice`, leaves
    without the batch axis) and its log rows (`StepLog`, leaves (decisions, ...))."""

    item: int
    final: LoopState
    logs: StepLog


def batch_slots(env: Environment, programs: Programs, step: Callable, episodes: Sequence[Episode], items,
                seed: int, pads, *, tail: str = "full", flush_every: int | None = None,
                on_decision: Callable[[int, int, int], None] | None = None, stats: dict | None = None,
                prewarm: bool = False, overlap: bool = True, multiple: int = 1):
    """Fly `items` (episode position, configuration, stream index) through `env.config.batch_size` slots
    (the module docstring gives the order of work per decision). `step(eps, state, slot_config (b,),
    slot_items (b,) item index or -1)` runs one decision of the batch and returns (state, StepLog) without
    waiting for it. Yields lists of `Finished`, in the order the items finished (by decision, then slot),
    every `flush_every` (default batch_size) items and at the end. `on_decision(decisions, live, finished)`
    is called after each decision. `stats` (a dict) receives the host time per stage in seconds, the
    decisions run at each batch size, and a trace: per decision (batch size, live episodes, seconds from its
    dispatch to its result: the device's time for it, plus any host work that outlasted it).
    prewarm: compile `step` at the smaller tail sizes on a background thread once the first decision is reported (by
    calling it once on a gathered part of the batch), so the tail rarely waits for a compile; only for a step
    without side effects (a JAX-native proposer's), as the call is executed.
    overlap: dispatch decision t + 1 before decision t's bookkeeping and results (an asynchronous JAX step);
    False for a step that blocks until its decision is made (a host proposer's, e.g. a VLM server): the
    episodes that ended at t are handed over, and so committed, before the next decision's calls.
    multiple: every batch size a multiple of it (the devices the slot axis is split over; `tail_sizes`)."""
    b_full = env.config.batch_size
    flush_every = flush_every or b_full
    sizes = tail_sizes(b_full, tail, multiple, env.config.flight_chunk)
    stats = {} if stats is None else stats
    clock = dict.fromkeys(("wait", "refill", "tail", "dispatch", "rows", "consumer", "staging"), 0.0)
    stats.update(seconds=clock, decisions=0, batch_sizes={})
    n = len(items)
    staging = Staging(env, episodes, items, pads)
    slot_item = np.full(b_full, -1, np.int64)
    slot_config = np.zeros(b_full, np.int32)
    slot_start = np.zeros(b_full, np.int64)         # first decision of the slot's item
    slot_rank = np.arange(b_full)                    # the slot's place before the tail moved it: episodes that
    #                                                  end in one decision are reported in this order
    segments: dict[int, list[tuple[int, int]]] = {}  # item -> [(from decision, slot)], a new one per move

    t0 = time.perf_counter()
    first = list(range(min(b_full, n)))
    rows = [staging.take(j) for j in first]
    pad_row = rows[0].replace(real=np.False_)       # padding: the first item's episode, not real, stream 0
    for s in range(b_full):
        register_scene(env, episodes[items[first[s]][0] if s < len(first) else items[0][0]], s)
    rows += [pad_row] * (b_full - len(first))
    rng = np.array([items[j][2] for j in first] + [0] * (b_full - len(first)), np.int32)
    slot_item[: len(first)] = first
    slot_config[: len(first)] = [items[j][1] for j in first]
    for s, j in enumerate(first):
        segments[j] = [(0, s)]
    eps = jax.device_put(stack(rows).replace(host_id=np.arange(b_full, dtype=np.int32)))
    del rows
    state = programs.init(eps, rng, int(seed))
    clock["refill"] += time.perf_counter() - t0
    queue = len(first)                               # next item to load
    b = b_full
    ring = LogRing(b_full)
    finished: list[Finished] = []
    n_finished = 0
    t = 0                                            # the decision in flight

    def dispatch(eps, state, b, n_live):
        """Decision t + 1 of the batch: (state, log, dispatch time, (batch size, live))."""
        tic = time.perf_counter()
        state, log = step(eps, state, slot_config[:b], slot_item[:b])
        sent = time.perf_counter()
        clock["dispatch"] += sent - tic
        stats["batch_sizes"][b] = stats["batch_sizes"].get(b, 0) + 1
        return state, log, sent, (b, n_live)

    stats["trace"] = trace = []                      # per decision: (batch size, live, dispatch to result s)
    state, log, sent, sent_shape = dispatch(eps, state, b, len(first))
    pool = None
    try:
        while True:
            tic = time.perf_counter()
            host_log, small = jax.device_get((log, state_slice(state)))
            ready = time.perf_counter()
            clock["wait"] += ready - tic
            trace.append((*sent_shape, round(ready - sent, 5)))
            tic, staged = time.perf_counter(), staging.seconds
            live = slot_item[:b] >= 0
            oldest = int(slot_start[:b][live].min())
            done = np.flatnonzero(live & ~np.asarray(small.active) & (np.asarray(small.termination) != TERM_RUNNING))
            done = done[np.argsort(slot_rank[done], kind="stable")]     # slot order until "compact" moves one
            done_items = slot_item[done].copy()
            done_starts = slot_start[done].copy()
            incoming = list(range(queue, min(queue + len(done), n)))
            queue += len(incoming)
            fill, empty = done[: len(incoming)], done[len(incoming):]
            slot_item[done] = -1
            if incoming:
                slot_item[fill] = incoming
                slot_config[fill] = [items[j][1] for j in incoming]
                slot_start[fill] = t + 1
                r = refill_bucket(len(incoming), b)
                new_rows = [staging.take(j) for j in incoming]
                for j, s in zip(incoming, fill):
                    register_scene(env, episodes[items[j][0]], int(s))
                    segments[j] = [(t + 1, int(s))]
                slots = np.full(r, b, np.int32)
                slots[: len(fill)] = fill
                rng = np.zeros(r, np.int32)
                rng[: len(incoming)] = [items[j][2] for j in incoming]
                new = stack(new_rows + [new_rows[0]] * (r - len(new_rows))).replace(host_id=slots.copy())
                eps, state = programs.refill(eps, state, slots, new, rng, int(seed))
            if len(empty):
                mask = np.zeros(b, bool)
                mask[empty] = True
                eps = programs.clear(eps, mask)
            clock["staging"] += staging.seconds - staged
            clock["refill"] += time.perf_counter() - tic - (staging.seconds - staged)
            n_live = int((slot_item[:b] >= 0).sum())
            if tail != "full" and queue == n and n_live:
                tic, index = time.perf_counter(), None
                if tail == "compact":
                    index = compact_index(slot_item[:b] >= 0, env.config.flight_chunk, sizes)
                elif (target := min(s for s in sizes if s >= n_live)) < b:
                    keep = np.flatnonzero(slot_item[:b] >= 0)
                    filler = np.flatnonzero(slot_item[:b] < 0)[: target - len(keep)]
                    index = np.sort(np.concatenate([keep, filler]))
                if index is not None:
                    target = len(index)
                    eps, state = programs.take((eps, state), index)
                    slot_item[:target], slot_item[target:] = slot_item[index], -1
                    slot_config[:target] = slot_config[index]
                    slot_start[:target] = slot_start[index]
                    slot_rank[:target] = slot_rank[index]
                    for s, j in enumerate(slot_item[:target]):
                        if j >= 0:
                            segments[int(j)].append((t + 1, s))
                    b = target
                clock["tail"] += time.perf_counter() - tic
            if n_live and overlap:
                state, log, sent, sent_shape = dispatch(eps, state, b, n_live)
            # ---- decision t's bookkeeping, while the device computes decision t + 1 (overlap)
            tic = time.perf_counter()
            ring.write(t, host_log, oldest)
            if len(done):
                lengths = t - done_starts + 1
                width = int(lengths.max())
                t_idx = done_starts[:, None] + np.minimum(np.arange(width)[None], lengths[:, None] - 1)
                s_idx = np.empty_like(t_idx)
                for e, j in enumerate(done_items):
                    for start, s in segments.pop(int(j)):
                        s_idx[e, max(start - done_starts[e], 0):] = s
                logs = ring.gather(t_idx, s_idx)
                if not all(np.all(logs.active[e, : lengths[e]]) for e in range(len(done))):
                    raise RuntimeError("continuous batching lost track of an episode's decisions")
                for e, (j, s) in enumerate(zip(done_items, done)):
                    finished.append(Finished(int(j), jax.tree.map(lambda a, s=s: a[s], small),
                                             jax.tree.map(lambda a, e=e, m=lengths[e]: a[e, :m], logs)))
                n_finished += len(done)
            clock["rows"] += time.perf_counter() - tic
            t += 1
            stats["decisions"] = t
            if on_decision is not None:
                on_decision(t, n_live, n_finished)
            if t == 1 and prewarm and tail != "full" and len(sizes) > 1 and n_live:
                # once the first decision is reported and the second dispatched: the background trace holds
                # the GIL for seconds, which delayed the first report by 0.75 s (256 ts, B = 256, MJX)
                pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="ttsjax-tail-compile")
                for size in sizes[1:]:
                    args = (*programs.take((eps, state), np.arange(size)), slot_config[:size].copy(),
                            np.full(size, -1))
                    pool.submit(lambda args=args: jax.block_until_ready(step(*args)))
            if len(finished) >= flush_every or (finished and not n_live):
                chunk, finished = finished, []
                tic = time.perf_counter()
                yield chunk
                clock["consumer"] += time.perf_counter() - tic
            if not n_live:
                break
            if not overlap:
                state, log, sent, sent_shape = dispatch(eps, state, b, n_live)
        stats["staging_total"] = staging.seconds
    finally:
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)


class PartWriter:
    """Writes the parts of a run (`RunWriter.append(records, table)`) on one background thread, so writing a
    part, and the consolidation after it, overlaps the next decisions instead of delaying them. One part is
    written at a time, in order; parts handed over meanwhile wait here. `on_written(n)` (the run's progress
    report of a committed part of n episodes) runs in the caller's thread, from `poll`, once the part is
    committed. The results folder ends up as with synchronous writing:
      - an error of `append` or of `on_written` (e.g. a progress callback that interrupts the run) stops the
        writing: later parts are not written (a synchronous loop would not have produced them yet) and the
        error is raised in the caller;
      - `finish()` writes every waiting part (at the end of a run, and when the run is interrupted from
        elsewhere: every part handed over before the interruption is committed, as before);
      - `close()` waits for the part being written, so the folder's lock outlives every write.
    A kill -9 loses the parts not yet committed, as it loses the batch being written synchronously; the
    commit protocol (ttsjax.evaluation.results) makes the folder consistent either way."""

    def __init__(self, writer, on_written: Callable[[int], None] | None = None):
        self._writer, self._on_written = writer, on_written
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="ttsjax-writer")
        self._waiting: list[tuple] = []
        self._inflight = None
        self.stopped = False
        self.seconds_waited = 0.0

    def put(self, records, table) -> None:
        if not self.stopped:
            self._waiting.append((records, table))
            self.poll()

    def poll(self, block: bool = False) -> None:
        """Report committed parts and start the next one; block: until nothing waits."""
        while not self.stopped:
            if self._inflight is not None:
                fut, n = self._inflight
                if not (block or fut.done()):
                    return
                tic = time.perf_counter()
                try:
                    fut.result()
                    self._inflight = None
                    if self._on_written is not None:
                        self._on_written(n)
                except BaseException:
                    self._inflight, self.stopped = None, True
                    raise
                finally:
                    self.seconds_waited += time.perf_counter() - tic
            if not self._waiting:
                return
            records, table = self._waiting.pop(0)
            self._inflight = (self._pool.submit(self._writer.append, records, table), len(records))

    def finish(self) -> None:
        self.poll(block=True)

    def close(self) -> None:
        """Waits for the part being written (without reporting it) and stops the thread; idempotent."""
        if self._inflight is not None:
            concurrent.futures.wait([self._inflight[0]])
            self._inflight = None
        self._waiting.clear()
        self._pool.shutdown(wait=True)
