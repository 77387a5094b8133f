"""The closed decision loop: many episodes flown at once, decided step by step, scored as the baseline.

One decision of one episode (pure; vmapped over the batch and jitted once per static config):
  observe  five depth views at the UAV's pose, the assistant's hint;
  decide   Explore (Par calls) -> Refine (Ser - 1 rounds) -> Select (the scorer);
  act      fly the chosen waypoint for `decision_time` seconds in the physics engine, check every physics
           step for a collision, then run the stop detector at the new position.
A host proposer (a VLM server) replaces `decide` with one host call per round for the whole batch.
The pieces are the public `ttsjax.evaluation.env.Environment`; settings are in `ttsjax.evaluation.settings`.

When an episode ends (exactly, in this order of precedence, evaluated after each decision's flight):
  "collision"     the UAV's sphere touched an obstacle or the ground at any physics step (it is left at the
                  first such step; a collision is always a failure);
  "success_stop"  the detector saw the target (front/down view, clear line of sight, < 18 m; a visible target
                  is recognised with probability `detect_prob` per decision, 0.6 by default: the baseline's
                  detector is a learned model that misses) and it is
                  within 20 m of the UAV, and no far stop happened before. A detection of the target farther
                  than 20 m away cannot happen with the default 18 m detector range; a false stop on a
                  look-alike distractor (probability `false_stop_prob` per decision it is seen) farther than
                  20 m from the target marks the episode "stopped early": it flies on but can't succeed;
  "no_progress"   the distance to the target is not smaller than it was `no_progress_window` decisions ago;
  "max_steps"     `max_decisions` decisions were taken.
A terminal state is absorbing: the episode's state is frozen and masked out of every later decision.

The baseline's rules, behind EvalConfig options (defaults off: the rules above; docs/protocol.md,
"Stop detector and termination", lists each rule of TravelUAV's evaluation and what differs):
  detector="baseline"      the stop detector models GroundingDINO's failure modes (`ttsjax.sim.detector`):
                           too small or too hidden objects are missed, too close ones are discarded by the
                           box-size rule, a box centre on the background misses, one on a nearer occluder
                           stops far from the object; look-alikes fire in proportion to their similarity.
  no_progress_rule="monotone"  "no_progress" when the distance to the target, logged once per decision
                           starting with the start distance, has not decreased across the last 10 values
                           (all 9 differences >= 0: `target_distance_increasing_for_10frames`; first possible
                           after decision 9). Like the baseline, it is read before the stop: a stop in the
                           decision it fires is ignored.
  stuck=True               "stuck" (recorded as a collision) when, after a collision-free flight, more than
                           10 % of the pixels of any of the five depth views are <= 1/2.55 m ("close"), or the
                           UAV moved < 0.1 m during the decision ("distance"); with stuck_tiny_diff=True also
                           when the mean |depth change| of the down view (the last view the baseline compares)
                           is < 3/2.55 m ("tiny diff": it fires on level flight over flat ground). Read before
                           the stop, like the baseline's check_collision_by_depth. The views after the flight
                           are the next observation's (JAX caster: carried in the loop state, not rendered
                           twice; the host backend renders them once more per decision).
  early_end=True           "stopped_far": a stop while the first stop was farther than 20 m from the target
                           (the baseline's early_end) and a commanded waypoint has come within 20 m of it
                           (oracle success) ends the episode (the baseline's update_metric); without it such
                           an episode flies on to no_progress / max_steps.
Precedence with these: collision, stuck, success_stop, stopped_far, no_progress, max_steps (a "monotone"
no-progress suppresses the decision's stop, so it effectively precedes success_stop).
"""


from __future__ import annotations

import collections
import dataclasses
import os
import time
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa
from jax.sharding import Mesh, PartitionSpec

from ttsjax.evaluation import aot, batching
from ttsjax.evaluation import metrics as M
from ttsjax.evaluation import results as R
from ttsjax.evaluation.env import Environment, EpisodeArrays, LoopState, StepLog, episode_arrays  # noqa: F401
from ttsjax.evaluation.settings import (  # noqa: F401 - the evaluator's public names, as before the split
    STOP_DEFAULTS,
    TERM_RUNNING,
    TERMINATIONS,
    EvalConfig,
    EvalParams,
    metric_names,
    stack_params,
    take_params,
)
from ttsjax.policy import pipeline, registry
from ttsjax.sim.quadrotor import ControllerGains, QuadParams
from ttsjax.world.episodes import Episode


def sharding_mesh(devices: int, config: EvalConfig) -> Mesh | None:
    """The one-axis mesh ("d") the slot axis is split over, or None for one device; ValueError for a device
    count the config cannot use (see `Evaluator`)."""
    devices = int(devices)
    if devices == 1:
        return None
    present = jax.local_device_count()
    if not 1 <= devices <= present:
        raise ValueError(f"devices={devices}: {present} local device{'s' if present > 1 else ''} present")
    if config.batch_size % devices:
        raise ValueError(f"batch_size {config.batch_size} is not a multiple of {devices} devices")
    if config.depth_backend != "jax":
        raise ValueError(f"the {config.depth_backend} depth backend runs on the host, over the whole batch: "
                         "use the JAX caster (--depth-backend jax) with more than one device")
    return Mesh(np.array(jax.local_devices()[:devices]), ("d",))


# The jitted functions of the last evaluators built, by `Evaluator._programs_key` (least recently used first).
SHARED_PROGRAMS = 8
_PROGRAMS: collections.OrderedDict = collections.OrderedDict()


class Evaluator:
    """Builds the jitted decision step for a static config and runs batches of episodes through it."""

    def __init__(self, config: EvalConfig = EvalConfig(), quad: QuadParams = QuadParams(), host_proposer=None,
                 devices: int = 1, share: bool = True):
        """devices: how many local devices share the slot axis (the first `devices` of `jax.local_devices()`;
        on a CPU, host devices from `jax_num_cpu_devices` / XLA_FLAGS=--xla_force_host_platform_device_count).
        With more than one, each decision's step runs as a `shard_map` over a one-axis mesh, device d taking
        slots d * B / devices onwards; batch_size (and every tail size) must be a multiple of it, and the depth
        backend the JAX caster (the MuJoCo C backend is a host callback over the whole batch). Outcomes do not
        depend on it; floats move by XLA's per-shape rounding, as for a batch size change."""
        self.config = config
        self.mesh = sharding_mesh(devices, config)
        self.quad = quad
        self.proposer = host_proposer or registry.make_proposer(config.proposer, **(
            {"safety_notice": config.safety_notice, "perception": config.perception}
            if config.proposer == "surrogate" else {}))
        self.stats: dict = {}                            # host time by stage of the last run_many (batching)
        place = self._stored_step_place() if self.mesh is None and share else (None, "")
        key = self._programs_key(place) if share else None
        if key is not None and key in _PROGRAMS:
            _PROGRAMS.move_to_end(key)
            self.env, self.observe, self.act, self.step, self._select, self._programs = _PROGRAMS[key]
            self.pipe, self.n_steps = self.env.pipe, self.env.n_steps
            return
        self.env = Environment(config, quad, self.proposer)
        self.pipe = self.env.pipe
        self.n_steps = self.env.n_steps
        # Jitted once per evaluator: observe / act for a host proposer's step, step for a JAX-native one; over
        # several devices every argument and result is split along the slots (parameters are taken per slot).
        self.observe = jax.jit(self._sharded(self.env.observe, 2))
        self.act = jax.jit(self._sharded(self.env.act, 6))
        if self.mesh is None:
            self.step = aot.StoredStep(jax.jit(self.step_batch), *place)
        else:   # slots (eps, state, slot_config, the log) split over the mesh; parameters replicated
            d, r = PartitionSpec("d"), PartitionSpec()
            self.step = jax.jit(jax.shard_map(self.step_batch, mesh=self.mesh, in_specs=(d, d, r, d), out_specs=d,
                                              check_vma=False))
        self._select = pipeline.make_select(self.pipe)
        self._programs = batching.Programs(self.env)    # the loop's jitted refill / init / tail gather
        if key is not None:
            _PROGRAMS[key] = (self.env, self.observe, self.act, self.step, self._select, self._programs)
            while len(_PROGRAMS) > SHARED_PROGRAMS:
                _PROGRAMS.popitem(last=False)

    def _programs_key(self, place):
        """What the jitted programs of this evaluator depend on, or None where they are its own: evaluators
        of equal static config, quadrotor, proposer type and plain proposer settings, stored-step place, on one
        device with the JAX caster (the MuJoCo backend's host renderer holds a scene), share one set of jitted
        functions in the process (`_PROGRAMS`), so a second one traces and lowers nothing (a new evaluator
        otherwise re-traces its step: 4.6 s rigid, 6.6 s MJX at 8², 2 cores, even with a warm disk cache).
        An evaluator made with share=False has its own (for code that changes its `env` before the first step).
        Sharing is as reusing the first evaluator, which gives the same numbers (they are pure functions of
        the key)."""
        settings = self._plain_settings()
        if self.mesh is not None or self.config.depth_backend != "jax" or not self.proposer.jax_native \
                or settings is None:
            return None
        return (self.config, self.quad, type(self.proposer), settings, place[0], place[1])

    def _plain_settings(self):
        """The proposer's settings as a sorted tuple where all are plain values (None, bool, int, float, str),
        else None (then the traced step may depend on more than its settings say)."""
        settings = vars(self.proposer)
        if not all(v is None or isinstance(v, (bool, int, float, str)) for v in settings.values()):
            return None
        return tuple(sorted(settings.items()))

    def _sharded(self, fn, n_args: int):
        """fn itself on one device; else fn over the mesh with its `n_args` arguments and its results split
        along their leading (slot) axis."""
        if self.mesh is None:
            return fn
        d = PartitionSpec("d")
        return jax.shard_map(fn, mesh=self.mesh, in_specs=(d,) * n_args, out_specs=d, check_vma=False)

    @property
    def devices(self) -> int:
        """How many devices share the slot axis."""
        return 1 if self.mesh is None else self.mesh.size

    def _stored_step_place(self):
        """(folder, salt) of the stored step (`ttsjax.evaluation.aot`) beside the persistent compilation cache,
        for a pure JAX step whose proposer has only plain settings; (None, "") otherwise (plain jit), and with
        TTSJAX_STORED_STEP=0. A warm run then skips tracing and lowering its step (default run, MJX: first
        decision 0.99 s against 3.38 s); a cold one pays its export, about 1 s (results/README.md)."""
        folder = jax.config.jax_compilation_cache_dir
        if os.environ.get("TTSJAX_STORED_STEP", "1") == "0" or not folder:
            return None, ""
        if not self.proposer.jax_native or self.config.depth_backend != "jax":
            return None, ""
        settings = self._plain_settings()
        if settings is None:
            return None, ""
        return Path(folder) / "ttsjax-steps", aot.environment_salt(
            "Evaluator.step_batch", repr(self.config), repr(self.quad), type(self.proposer).__qualname__,
            list(settings))

    def default_params(self, par: int | None = None, ser: int | None = None) -> EvalParams:
        par = self.config.p_max if par is None else par
        ser = self.config.s_max if ser is None else ser
        if not (1 <= par <= self.config.p_max and 1 <= ser <= self.config.s_max):
            raise ValueError(f"par={par}, ser={ser} must be within 1..p_max={self.config.p_max}, "
                             f"1..s_max={self.config.s_max}")
        prop = self.proposer.default_params() if self.proposer.jax_native else None
        detect, false_stop = STOP_DEFAULTS[self.config.detector]
        return EvalParams(par=jnp.int32(par), ser=jnp.int32(ser), score=pipeline.ScoreParams(), proposer=prop,
                          gains=ControllerGains(), max_speed=jnp.float32(2.0), false_stop_prob=jnp.float32(false_stop),
                          detect_prob=jnp.float32(detect))

    def step_batch(self, eps: EpisodeArrays, state: LoopState, params: EvalParams, slot_config):
        """One decision for the whole batch (JAX-native proposer): observe, decide, act. `params` is stacked
        over configurations (`stack_params`) and slot b runs configuration `slot_config[b]`, so one compiled
        program evaluates any mix of configurations that share the static `EvalConfig`."""
        params = take_params(params, slot_config)
        state, keys = self.env.split_keys(state)
        obs = self.env.observe(eps, state)
        decision = jax.vmap(self.env.decide)(keys[:, 1], eps, obs, params)
        new, end_pos, stop = self.env.act(keys[:, 2], eps, state, obs, decision, params)
        return new, StepLog(active=state.active, position=obs.position, decision=decision, end_position=end_pos,
                            stop=stop)

    def _host_step(self, eps, state, params, slot_config, slot_episodes):
        """One decision with a host proposer: one host call per round for the batch (one configuration)."""
        one = jax.tree.map(lambda x: x[0], params)
        params = take_params(params, slot_config)
        state, keys = self.env.split_keys(state)
        obs = self.observe(eps, state)
        obs_host = {f.name: np.asarray(getattr(obs, f.name)) for f in dataclasses.fields(obs)}
        obs_host["instruction"] = [e.instruction if e is not None else "" for e in slot_episodes]
        obs_host["episode_id"] = [e.episode_id if e is not None else "" for e in slot_episodes]
        goal = jax.vmap(lambda k, e, o: self.env.goal(jax.random.split(k)[0], e, o))(keys[:, 1], eps, obs)
        decision = pipeline.explore_refine_select_host(
            self.proposer, obs_host, obs, goal, one.score, int(one.par), int(one.ser), self.pipe, self._select)
        new, end_pos, stop = self.act(keys[:, 2], eps, state, obs, decision, params)
        return new, StepLog(active=state.active, position=obs.position, decision=decision, end_position=end_pos,
                            stop=stop)

    def run(self, episodes: Sequence[Episode], params: EvalParams, seed: int = 0, indices: Sequence[int] | None = None,
            on_decision: Callable[[int, int, int], None] | None = None, flush_every: int | None = None,
            pad_episodes: Sequence[Episode] | None = None):
        """Fly episodes through `batch_size` slots; a slot whose episode ends takes the next one (continuous
        batching), so a long episode never holds a whole batch. Yields (EpisodeRecords, decisions table)
        every `flush_every` (default batch_size) finished episodes and at the end. An episode's random stream is
        keyed by its id (`streams="crn"`), or by its entry of `indices` (default 0..n-1) under "legacy", so
        results do not depend on batching or resuming. pad_episodes: see `run_many`."""
        indices = list(range(len(episodes))) if indices is None else list(indices)
        items = [(k, 0, i) for k, i in enumerate(indices)]
        for _, records, table in self.run_many(episodes, [params], items, seed, on_decision, flush_every,
                                               pad_episodes):
            yield records, table

    def run_many(self, episodes: Sequence[Episode], params: Sequence[EvalParams], items=None, seed: int = 0,
                 on_decision: Callable[[int, int, int], None] | None = None, flush_every: int | None = None,
                 pad_episodes: Sequence[Episode] | None = None):
        """Many configurations in one compiled program: `items` is a sequence of (episode position, config
        index into `params`, random-stream index: used under `streams="legacy"` only, "crn" keys an episode by
        its id); the default is every configuration on every episode, configuration-major, the stream index
        being the episode position (common random numbers either way: every configuration sees the same
        draws). Slots are filled from `items` in order, and each slot runs its own configuration (per-slot
        parameters). Yields (config index, EpisodeRecords, decisions table) for
        the items finished since the last yield, every `flush_every` (default batch_size) items. The host side
        (staging, one jitted refill per decision, the tail under `EvalConfig.tail`) is
        `ttsjax.evaluation.batching.batch_slots`; afterwards `self.stats` holds its host time per stage
        (seconds: wait, refill, staging, tail, dispatch, rows, consumer, records) and the decisions run at
        each batch size. pad_episodes: the episodes whose sizes set the padded geometry and reference-path
        shapes (`Environment.pads`; default the items' episodes): a resume passes the whole run's, so it runs
        the uninterrupted run's program (no new compile, the same shapes) on the episodes left."""
        episodes = list(episodes)
        params = list(params)
        if items is None:
            items = [(k, c, k) for c in range(len(params)) for k in range(len(episodes))]
        items = [tuple(int(v) for v in it) for it in items]
        if not items:
            return
        for k, c, _ in items:
            if not (0 <= k < len(episodes) and 0 <= c < len(params)):
                raise ValueError(f"item (episode {k}, config {c}) is out of range ({len(episodes)} episodes, "
                                 f"{len(params)} configurations)")
        if not self.proposer.jax_native and len(params) > 1:
            raise ValueError("a host proposer runs one configuration at a time; got "
                             f"{len(params)} parameter sets")
        stacked = stack_params(params, pad=True)    # one program for 1-8 sets, one for 9-16, ...
        pads = self.env.pads([episodes[k] for k in sorted({it[0] for it in items})] + list(pad_episodes or []))
        if self.proposer.jax_native:
            def step(eps, state, slot_config, slot_items):
                return self.step(eps, state, stacked, slot_config)
        else:
            def step(eps, state, slot_config, slot_items):
                return self._host_step(eps, state, stacked, slot_config,
                                       [episodes[items[j][0]] if j >= 0 else None for j in slot_items])
        self.stats = {}
        for chunk in batching.batch_slots(self.env, self._programs, step, episodes, items, seed, pads,
                                          tail=self.config.tail, flush_every=flush_every, on_decision=on_decision,
                                          stats=self.stats, prewarm=self.proposer.jax_native,
                                          overlap=self.proposer.jax_native, multiple=self.devices):
            tic = time.perf_counter()
            for c in sorted({items[f.item][1] for f in chunk}):
                mine = [f for f in chunk if items[f.item][1] == c]
                records = self._records([episodes[items[f.item][0]] for f in mine], [f.final for f in mine],
                                        [f.logs for f in mine])
                self.stats["seconds"]["records"] = self.stats["seconds"].get("records", 0.0) + (
                    time.perf_counter() - tic)
                yield c, *records
                tic = time.perf_counter()

    def run_batch(self, episodes: Sequence[Episode], params: EvalParams, seed: int = 0):
        """All episodes at once (at most batch_size of them). Returns (EpisodeRecords, decisions table)."""
        if len(episodes) > self.config.batch_size:
            raise ValueError(f"{len(episodes)} episodes exceed batch_size={self.config.batch_size}")
        records, tables = [], []
        for recs, table in self.run(episodes, params, seed, flush_every=len(episodes)):
            records += recs
            tables.append(table)
        order = {e.episode_id: i for i, e in enumerate(episodes)}
        records.sort(key=lambda r: order[r.episode_id])
        return records, pa.concat_tables(tables)

    def _records(self, episodes, finals, logs):
        """EpisodeRecords and the decisions table of finished episodes from their final loop-state slices and
        their log rows (one `StepLog` per episode, leaves (decisions, ...), in decision order)."""
        records = []
        for e, f, lg in zip(episodes, finals, logs):
            end = np.asarray(lg.end_position).reshape(-1, 3)
            records.append(M.EpisodeRecord(
                episode_id=e.episode_id, split=e.split, difficulty=e.difficulty, target=e.target_position,
                reference_path=e.reference_path, reference_length=e.reference_length,
                path=np.concatenate([np.asarray(e.start_pos, float)[None], end]),
                waypoints=np.asarray(lg.decision.waypoint).reshape(-1, 3),
                stop_index=int(f.stop_index), stop_position=f.stop_position, collision=bool(f.collision),
                termination=TERMINATIONS[int(f.termination)], tokens=int(f.tokens), decisions=len(end)))
        lengths = np.array([len(lg.end_position) for lg in logs])
        n_max = int(lengths.max())

        def pad_stack(*leaves):  # (n_i, ...) per episode -> (E, n_max, ...), zeros past each episode's end
            out = np.zeros((len(leaves), n_max) + leaves[0].shape[1:], leaves[0].dtype)
            for i, a in enumerate(leaves):
                out[i, : len(a)] = a
            return out

        padded = jax.tree.map(pad_stack, *logs)                                  # (E, S, ...)
        active = np.arange(n_max)[None, :] < lengths[:, None]
        dec = padded.decision
        table = R.decisions_from_arrays(
            [e.episode_id for e in episodes], active, padded.position, dec.candidates,
            {t: getattr(dec.scores, t) for t in R.SCORE_TERMS}, dec.chosen, dec.waypoint, dec.tokens, padded.stop)
        return records, table


def evaluate(episodes: Sequence[Episode], config: EvalConfig = EvalConfig(), params: EvalParams | None = None,
             *, par: int | None = None, ser: int | None = None, out_dir=None, run_config: dict | None = None,
             resume: bool = False, overwrite: bool = False, seed: int = 0, host_proposer=None, progress=None,
             evaluator: Evaluator | None = None):
    """Evaluate episodes (continuous batching); optionally write a results folder, one part per
    `batch_size` finished episodes (resumable). Returns (records in input order, metrics dict, timing dict).
    `progress(done, decision, active)` is called after every decision, and with decision=None after each
    written part."""
    ev = evaluator or Evaluator(config, host_proposer=host_proposer)
    params = params or ev.default_params(par, ser)
    writer = None
    episodes = list(episodes)
    index = {e.episode_id: i for i, e in enumerate(episodes)}
    todo = episodes
    if out_dir is not None:
        writer = R.RunWriter(out_dir, run_config or {"eval": dataclasses.asdict(config)}, resume=resume,
                             overwrite=overwrite, metric_names=metric_names(config))
        done = writer.done_episode_ids()
        todo = [e for e in episodes if e.episode_id not in done]
    all_records: list[M.EpisodeRecord] = []
    t0 = time.perf_counter()
    first_decision_s = None
    written = len(episodes) - len(todo)   # episodes committed, those of an earlier (resumed) run included

    def on_written(n):
        nonlocal written
        written += n
        if progress:
            progress(written, None, None)

    parts = batching.PartWriter(writer, on_written) if writer is not None else None

    def on_decision(d, active, finished):
        nonlocal first_decision_s
        if first_decision_s is None:
            first_decision_s = time.perf_counter() - t0
        if progress:  # episodes finished so far, those of an earlier (resumed) run included
            progress(len(episodes) - len(todo) + finished, d, active)
        if parts is not None:
            parts.poll()

    try:
        for records, table in ev.run(todo, params, seed, [index[e.episode_id] for e in todo], on_decision,
                                     pad_episodes=episodes if len(todo) < len(episodes) else None):
            all_records += records
            if parts is not None:   # written on a background thread; on_written reports it once committed
                parts.put(records, table)
            else:
                on_written(len(records))
        if parts is not None:
            parts.finish()
        wall = time.perf_counter() - t0
        if writer is not None:
            metrics = writer.finalize()
        else:
            metrics = M.compute_metrics(all_records, metric_names(config)) if all_records else {}
    finally:
        if parts is not None:
            try:
                if not parts.stopped:   # interrupted from elsewhere: commit what was finished, as before
                    parts.finish()
            finally:
                parts.close()
        if writer is not None:  # interrupted: unlock the folder, keep its committed parts for --resume
            writer.close()
    all_records.sort(key=lambda r: index[r.episode_id])
    return all_records, metrics, {"wall_s": wall, "first_decision_s": first_decision_s or 0.0,
                                  "episodes": len(todo)}
