"""The closed decision loop: many episodes flown at once, decided step by step, scored as the baseline.

One decision of one episode (pure; vmapped over the batch and jitted once per static config):
  observe  five depth views at the UAV's pose, the assistant's hint;
  decide   Explore (Par calls) -> Refine (Ser - 1 rounds) -> Select (the scorer);
  act      fly the chosen waypoint for `decision_time` seconds in the physics engine, check every physics
           step for a collision, then run the stop detector at the new position.
A host proposer (a VLM server) replaces `decide` with one host call per round for the whole batch.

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
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa
from flax import struct

from ttsjax.evaluation import metrics as M
from ttsjax.evaluation import results as R
from ttsjax.policy import pipeline, proposers
from ttsjax.policy.scoring import noisy_goal
from ttsjax.sim import assistant, collision, detector, flight
from ttsjax.sim import depth as depth_lib
from ttsjax.sim.quadrotor import ControllerGains, QuadParams
from ttsjax.world import maps, objects, text
from ttsjax.world.episodes import Episode, episode_bearing
from ttsjax.world.scene import Geoms

TERM_RUNNING = -1
TERMINATIONS = M.TERMINATIONS  # ("success_stop", "collision", "no_progress", "max_steps")
T_SUCCESS, T_COLLISION, T_NO_PROGRESS, T_MAX_STEPS = range(4)


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Static evaluator settings (changing one recompiles). Traced values live in `EvalParams`."""

    proposer: str = "surrogate"
    p_max: int = 3
    s_max: int = 2
    safety: str = "paper"
    goal_mode: str = "oracle"
    assistant: str = "L1"
    safety_notice: bool = True
    depth_backend: str = "jax"
    resolution: int = 16
    engine: str = "mjx"
    decision_time: float = 5.0
    max_decisions: int = 200
    batch_size: int = 64
    no_progress_window: int = 10
    stop_range: float = 18.0
    max_distractors: int = 4
    geom_bucket: int = 256
    path_bucket: int = 64

    def __post_init__(self):
        if self.assistant not in assistant.LEVELS:
            raise ValueError(f"unknown assistant level {self.assistant!r}; valid: {assistant.LEVELS}")
        if self.depth_backend not in depth_lib.BACKENDS:
            raise ValueError(f"unknown depth backend {self.depth_backend!r}; valid: {depth_lib.BACKENDS}")
        if self.engine not in flight.ENGINES:
            raise ValueError(f"unknown flight engine {self.engine!r}; valid: {flight.ENGINES}")
        if self.proposer not in proposers.PROPOSERS:
            raise ValueError(f"unknown proposer {self.proposer!r}; valid: {sorted(proposers.PROPOSERS)}")
        if not (1 <= self.resolution <= 256):
            raise ValueError(f"resolution must be in 1..256, got {self.resolution}")
        if self.max_decisions < 1 or self.batch_size < 1:
            raise ValueError("max_decisions and batch_size must be >= 1")
        pipeline.PipelineConfig(self.p_max, self.s_max, self.safety, self.goal_mode)


@struct.dataclass
class EvalParams:
    """Traced evaluator parameters: sweeping them never recompiles."""

    par: jax.Array
    ser: jax.Array
    score: pipeline.ScoreParams
    proposer: Any
    gains: ControllerGains
    max_speed: jax.Array = 2.0
    false_stop_prob: jax.Array = 0.0
    detect_prob: jax.Array = 0.6


@struct.dataclass
class EpisodeArrays:
    """One episode on the device. geoms (G): target, distractors, then the map; owner (G,) -1 map, 0 target,
    d >= 1 distractor d; target (3,) centre; distractors (D, 3) centres, distractor_valid (D,);
    ref_path (P, 3), ref_valid (P,); bearing (3,) world direction of the instruction's bearing;
    start (); host_id () int32 index for the host depth backend; instruction (L,) int32 token ids;
    real () False for batch padding."""

    geoms: collision.DeviceGeoms
    owner: jax.Array
    target: jax.Array
    distractors: jax.Array
    distractor_valid: jax.Array
    ref_path: jax.Array
    ref_valid: jax.Array
    bearing: jax.Array
    start: flight.UAVState
    host_id: jax.Array
    instruction: jax.Array
    real: jax.Array


@struct.dataclass
class LoopState:
    """Per-episode loop state (batched). termination: -1 running, else an index into TERMINATIONS."""

    uav: flight.UAVState
    step: jax.Array
    active: jax.Array
    termination: jax.Array
    stop_index: jax.Array
    stop_position: jax.Array
    collision: jax.Array
    tokens: jax.Array
    dist_history: jax.Array
    key: jax.Array


@struct.dataclass
class StepLog:
    """What one decision logs per episode (batched): active before it, where it was taken, the decision,
    where the UAV ended, whether it stopped."""

    active: jax.Array
    position: jax.Array
    decision: pipeline.DecisionRecord
    end_position: jax.Array
    stop: jax.Array


def episode_arrays(ep: Episode, host_id: int, config: EvalConfig, pad_geoms: int) -> EpisodeArrays:
    """Host -> device form of one episode."""
    parts = [ep.target.geoms("target")] + [d.geoms("distractor") for d in ep.distractors]
    geoms = Geoms.concatenate(parts + [maps.load_map(ep.scene).geoms])
    owner = np.full(pad_geoms, -1, np.int32)        # -1: the map (and padding)
    start = 0
    for i, g in enumerate(parts):                   # 0: the target, d >= 1: distractor d
        owner[start:start + len(g)] = i
        start += len(g)
    dmax = config.max_distractors
    dist = np.zeros((dmax, 3), np.float32)
    dvalid = np.zeros(dmax, bool)
    for i, d in enumerate(ep.distractors[:dmax]):
        dist[i] = objects.object_centre(d.type, d.pos)
        dvalid[i] = True
    p = ep.reference_path
    pmax = _bucket(len(p), config.path_bucket)
    ref = np.concatenate([p, np.repeat(p[-1:], pmax - len(p), 0)]).astype(np.float32)
    bearing = bearing_direction(ep)
    return EpisodeArrays(
        geoms=collision.to_device_geoms(geoms, pad_geoms), owner=jnp.asarray(owner),
        target=jnp.asarray(ep.target_position, jnp.float32), distractors=jnp.asarray(dist),
        distractor_valid=jnp.asarray(dvalid), ref_path=jnp.asarray(ref),
        ref_valid=jnp.asarray(np.arange(pmax) < len(p)), bearing=jnp.asarray(bearing),
        start=flight.UAVState.hover(np.asarray(ep.start_pos, np.float32), np.float32(ep.start_yaw)),
        host_id=jnp.int32(host_id), instruction=jnp.asarray(text.encode(ep.instruction)), real=jnp.bool_(True))


def bearing_direction(ep: Episode) -> np.ndarray:
    """(3,) world unit vector of the instruction's bearing: the start yaw turned by the stated angle (degrees,
    rounded as the instruction prints it; positive = to the right)."""
    world_yaw = ep.start_yaw - math.radians(round(episode_bearing(ep)))
    return np.array([math.cos(world_yaw), math.sin(world_yaw), 0.0], np.float32)


def _bucket(n: int, step: int) -> int:
    return max(step, -(-n // step) * step)


def stack_params(params: Sequence[EvalParams]) -> EvalParams:
    """C parameter sets -> one EvalParams whose leaves have a leading configuration axis (C, ...)."""
    if not params:
        raise ValueError("no parameter sets given")
    return jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *params)


def take_params(stacked: EvalParams, index) -> EvalParams:
    """Per-slot parameters: configuration `index` (B,) of a stacked EvalParams -> leaves (B, ...)."""
    return jax.tree.map(lambda x: x[index], stacked)


class Evaluator:
    """Builds the jitted decision step for a static config and runs batches of episodes through it."""

    def __init__(self, config: EvalConfig = EvalConfig(), quad: QuadParams = QuadParams(), host_proposer=None):
        self.config = config
        self.quad = quad
        self.pipe = pipeline.PipelineConfig(config.p_max, config.s_max, config.safety, config.goal_mode)
        self.proposer = host_proposer or proposers.make_proposer(config.proposer, **(
            {"safety_notice": config.safety_notice} if config.proposer == "surrogate" else {}))
        self.n_steps = max(1, int(round(config.decision_time / quad.timestep)))
        self.fly = flight.make_flight(quad, config.engine, self.n_steps)
        self.depth_host = None
        if config.depth_backend == "mujoco":
            self.depth_host = depth_lib.DepthHost(config.resolution)
        self.depth_fn = depth_lib.make_depth_fn(config.depth_backend, config.resolution, host=self.depth_host)
        self._observe_jit = jax.jit(self._observe)
        self._act_jit = jax.jit(self._act)
        self._step = jax.jit(self._step_batch)
        self._select = pipeline.make_select(self.pipe)

    def default_params(self, par: int | None = None, ser: int | None = None) -> EvalParams:
        par = self.config.p_max if par is None else par
        ser = self.config.s_max if ser is None else ser
        if not (1 <= par <= self.config.p_max and 1 <= ser <= self.config.s_max):
            raise ValueError(f"par={par}, ser={ser} must be within 1..p_max={self.config.p_max}, "
                             f"1..s_max={self.config.s_max}")
        prop = self.proposer.default_params() if self.proposer.jax_native else None
        return EvalParams(par=jnp.int32(par), ser=jnp.int32(ser), score=pipeline.ScoreParams(), proposer=prop,
                          gains=ControllerGains(), max_speed=jnp.float32(2.0), false_stop_prob=jnp.float32(0.0),
                          detect_prob=jnp.float32(0.6))

    # ---- the pure single-episode pieces -----------------------------------------------------------------
    def _observe(self, eps: EpisodeArrays, state: LoopState) -> proposers.Observation:
        """Batch: depth views, then the rest per episode. The JAX caster runs under `lax.map`: its culling
        loops then stop per episode, not at the batch's slowest (measured ~2x faster than vmap), and an
        ended episode's slot costs nothing (its views are not used)."""
        pos, yaw = state.uav.position, state.uav.yaw
        if self.config.depth_backend == "mujoco":
            depth = jax.vmap(self.depth_fn)(eps.host_id, pos, yaw)      # one host call for the batch
        else:
            res = self.config.resolution
            blank = jnp.full((5, res, res), 100.0, jnp.float32)
            depth = jax.lax.map(lambda x: jax.lax.cond(x[3], lambda: self.depth_fn(x[0], x[1], x[2]), lambda: blank),
                                (eps.geoms, pos, yaw, state.active))
        return jax.vmap(self._observation_one)(eps, state, depth)

    def _observation_one(self, ep: EpisodeArrays, state: LoopState, depth) -> proposers.Observation:
        pos, yaw = state.uav.position, state.uav.yaw
        cam_pos, cam_mat = depth_lib.camera_frames(pos, yaw)
        hint = assistant.stage_hint(self.config.assistant, pos, yaw, state.step, ep.ref_path, ep.ref_valid, depth)
        return proposers.Observation(position=pos, yaw=yaw, depth=depth, cam_pos=cam_pos, cam_mat=cam_mat,
                                     fovy=jnp.float32(90.0), step=state.step, hint=hint, bearing=ep.bearing,
                                     instruction=ep.instruction)

    def _goal(self, key, ep, obs):
        if self.config.goal_mode == "bearing":
            return ep.bearing
        if self.config.goal_mode == "estimate":
            return noisy_goal(key, ep.target, obs.position)
        return ep.target

    def _decide_one(self, key, ep, obs, params: EvalParams):
        k_goal, k_dec = jax.random.split(key)
        info = proposers.EpisodeInfo(target=ep.target, distractors=ep.distractors,
                                     distractor_valid=ep.distractor_valid)
        geoms = ep.geoms if self.config.safety == "geometric" else None
        return pipeline.explore_refine_select(k_dec, obs, info, self._goal(k_goal, ep, obs), self.proposer,
                                              params.proposer, params.score, params.par, params.ser, self.pipe,
                                              geoms=geoms)

    def _act(self, keys, eps: EpisodeArrays, state: LoopState, obs, decision, params: EvalParams):
        """Batch: fly (vmap), check every physics step for a collision (`lax.map`, so the culled loop stops
        per episode), then the stop detector and the termination rules (vmap). `params` is per slot: every
        leaf has the batch's leading axis (`take_params`)."""
        ok = jnp.all(jnp.isfinite(decision.waypoint), axis=-1, keepdims=True)
        waypoint = jnp.where(ok, decision.waypoint, obs.position)      # an unusable answer: hover in place
        result = jax.vmap(self.fly)(state.uav, waypoint, params.gains, params.max_speed)
        positions = jnp.concatenate([obs.position[:, None], result.positions], axis=1)
        r = self.quad.body_radius
        hit = jax.lax.map(lambda x: jax.lax.cond(x[2], lambda: collision.first_collision(x[0], x[1], r),
                                                 lambda: jnp.int32(-1)), (eps.geoms, positions, state.active))
        return jax.vmap(self._finish_one)(keys, eps, state, decision, result, positions, hit, params)

    def _finish_one(self, key, ep: EpisodeArrays, state: LoopState, decision, result, positions, hit,
                    params: EvalParams):
        cfg = self.config
        collided = hit >= 0
        end_pos = jnp.where(collided, positions[jnp.maximum(hit, 0)], result.qpos[:3])
        uav = flight.UAVState(qpos=result.qpos.at[:3].set(end_pos), qvel=jnp.where(collided, 0.0, result.qvel))
        cam_pos, cam_mat = depth_lib.camera_frames(end_pos, uav.yaw)
        target_seen, distractor_seen = detector.detect(
            ep.geoms, ep.owner, ep.target, ep.distractors, ep.distractor_valid, end_pos, cam_pos, cam_mat,
            jnp.float32(90.0), cfg.resolution, cfg.stop_range)
        k_detect, k_false = jax.random.split(key)
        detected = target_seen & (jax.random.uniform(k_detect) < params.detect_prob)
        false_stop = distractor_seen & (jax.random.uniform(k_false) < params.false_stop_prob)
        stop = ~collided & (detected | false_stop)
        near = jnp.linalg.norm(end_pos - ep.target) <= M.SUCCESS_RADIUS
        first_stop = stop & (state.stop_index < 0)
        stop_index = jnp.where(first_stop, state.step, state.stop_index)
        stop_position = jnp.where(first_stop, end_pos, state.stop_position)
        success = first_stop & near
        dist = jnp.linalg.norm(end_pos - ep.target)
        w = cfg.no_progress_window
        step = state.step + 1
        past = state.dist_history[step % w]
        no_progress = (step >= w) & (dist >= past)
        history = state.dist_history.at[step % w].set(dist)
        term = jnp.where(collided, T_COLLISION, jnp.where(success, T_SUCCESS, jnp.where(
            no_progress, T_NO_PROGRESS, jnp.where(step >= cfg.max_decisions, T_MAX_STEPS, TERM_RUNNING))))
        new = LoopState(uav=uav, step=step, active=term == TERM_RUNNING, termination=term, stop_index=stop_index,
                        stop_position=stop_position,
                        collision=state.collision | collided, tokens=state.tokens + decision.tokens,
                        dist_history=history, key=state.key)
        new = jax.tree.map(lambda a, b: jnp.where(state.active, a, b), new, state)
        return new, end_pos, stop

    @staticmethod
    def _split_keys(state: LoopState):
        """Per episode: the carried key for the next decision, and keys for this decision and its flight."""
        keys = jax.vmap(lambda k: jax.random.split(k, 3))(state.key)
        return state.replace(key=keys[:, 0]), keys

    def _step_batch(self, eps: EpisodeArrays, state: LoopState, params: EvalParams, slot_config):
        """One decision for the whole batch (JAX-native proposer): observe, decide, act. `params` is stacked
        over configurations (`stack_params`) and slot b runs configuration `slot_config[b]`, so one compiled
        program evaluates any mix of configurations that share the static `EvalConfig`."""
        params = take_params(params, slot_config)
        state, keys = self._split_keys(state)
        obs = self._observe(eps, state)
        decision = jax.vmap(self._decide_one)(keys[:, 1], eps, obs, params)
        new, end_pos, stop = self._act(keys[:, 2], eps, state, obs, decision, params)
        return new, StepLog(active=state.active, position=obs.position, decision=decision, end_position=end_pos,
                            stop=stop)

    def _host_step(self, eps, state, params, slot_config, slot_episodes):
        """One decision with a host proposer: one host call per round for the batch (one configuration)."""
        one = jax.tree.map(lambda x: x[0], params)
        params = take_params(params, slot_config)
        state, keys = self._split_keys(state)
        obs = self._observe_jit(eps, state)
        obs_host = {f.name: np.asarray(getattr(obs, f.name)) for f in dataclasses.fields(obs)}
        obs_host["instruction"] = [e.instruction if e is not None else "" for e in slot_episodes]
        obs_host["episode_id"] = [e.episode_id if e is not None else "" for e in slot_episodes]
        goal = jax.vmap(lambda k, e, o: self._goal(jax.random.split(k)[0], e, o))(keys[:, 1], eps, obs)
        decision = pipeline.explore_refine_select_host(
            self.proposer, obs_host, obs, goal, one.score, int(one.par), int(one.ser), self.pipe, self._select)
        new, end_pos, stop = self._act_jit(keys[:, 2], eps, state, obs, decision, params)
        return new, StepLog(active=state.active, position=obs.position, decision=decision, end_position=end_pos,
                            stop=stop)

    # ---- streaming batches ---------------------------------------------------------------------------------
    def _init_one(self, ep: EpisodeArrays, seed: int, index: int) -> LoopState:
        """Initial loop state of one episode; its random stream depends only on (seed, episode index)."""
        dist0 = jnp.linalg.norm(ep.start.qpos[:3] - ep.target)
        return LoopState(uav=ep.start, step=jnp.int32(0), active=ep.real, termination=jnp.int32(TERM_RUNNING),
                         stop_index=jnp.int32(-1), stop_position=jnp.full(3, jnp.nan, jnp.float32),
                         collision=jnp.bool_(False), tokens=jnp.int32(0),
                         dist_history=jnp.full(self.config.no_progress_window, dist0, jnp.float32),
                         key=jax.random.fold_in(jax.random.PRNGKey(seed), index))

    def _pads(self, episodes: Sequence[Episode]) -> tuple[int, int]:
        cfg = self.config
        n_geoms = max(len(maps.load_map(e.scene).geoms) + len(e.object_geoms()) for e in episodes)
        return _bucket(n_geoms, cfg.geom_bucket), _bucket(max(len(e.reference_path) for e in episodes),
                                                          cfg.path_bucket)

    def _slot_item(self, ep: Episode, slot: int, pads) -> EpisodeArrays:
        if self.depth_host is not None:
            self.depth_host.register(slot, Geoms.concatenate([ep.object_geoms(), maps.load_map(ep.scene).geoms]))
        return episode_arrays(ep, slot, dataclasses.replace(self.config, path_bucket=pads[1]), pads[0])

    def run(self, episodes: Sequence[Episode], params: EvalParams, seed: int = 0, indices: Sequence[int] | None = None,
            on_decision: Callable[[int, int, int], None] | None = None, flush_every: int | None = None):
        """Fly episodes through `batch_size` slots; a slot whose episode ends takes the next one (continuous
        batching), so a long episode never holds a whole batch. Yields (EpisodeRecords, decisions table)
        every `flush_every` (default batch_size) finished episodes and at the end. `indices` (default
        0..n-1) seed each episode's random stream, so results do not depend on batching or resuming."""
        indices = list(range(len(episodes))) if indices is None else list(indices)
        items = [(k, 0, i) for k, i in enumerate(indices)]
        for _, records, table in self.run_many(episodes, [params], items, seed, on_decision, flush_every):
            yield records, table

    def run_many(self, episodes: Sequence[Episode], params: Sequence[EvalParams], items=None, seed: int = 0,
                 on_decision: Callable[[int, int, int], None] | None = None, flush_every: int | None = None):
        """Many configurations in one compiled program: `items` is a sequence of (episode position, config
        index into `params`, random-stream index); the default is every configuration on every episode,
        configuration-major, the stream index being the episode position (common random numbers: every
        configuration sees the same draws). Slots are filled from `items` in order, and each slot runs its
        own configuration (per-slot parameters). Yields (config index, EpisodeRecords, decisions table) for
        the items finished since the last yield, every `flush_every` (default batch_size) items."""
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
        stacked = stack_params(params)
        b = self.config.batch_size
        flush_every = flush_every or b
        pads = self._pads([episodes[k] for k in sorted({it[0] for it in items})])
        queue = list(range(len(items)))[::-1]
        slot_of: list[int | None] = [None] * b
        slot_config = np.zeros(b, np.int32)
        slots, states = [], []
        for slot in range(b):
            j = queue.pop() if queue else None
            k, c, rng = items[j] if j is not None else (items[0][0], 0, 0)
            item = self._slot_item(episodes[k], slot, pads)
            if j is None:
                item = item.replace(real=jnp.bool_(False))
            slot_of[slot] = j
            slot_config[slot] = c
            slots.append(item)
            states.append(self._init_one(item, seed, rng))
        stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
        eps, state = stack(slots), stack(states)
        rows: dict[int, list] = {j: [] for j in range(len(items))}
        finished: list[int] = []
        n_finished = 0
        final: dict[int, dict] = {}
        decision = 0
        while any(j is not None for j in slot_of):
            if self.proposer.jax_native:
                state, log = self._step(eps, state, stacked, slot_config)
            else:
                state, log = self._host_step(eps, state, stacked, slot_config,
                                             [episodes[items[j][0]] if j is not None else None for j in slot_of])
            log = jax.device_get(log)
            decision += 1
            done_now = ~np.asarray(state.active)
            term = np.asarray(state.termination)
            for slot, j in enumerate(slot_of):
                if j is None:
                    continue
                if log.active[slot]:
                    rows[j].append(jax.tree.map(lambda a, s=slot: a[s], log))
                if done_now[slot] and term[slot] != TERM_RUNNING:
                    final[j] = jax.tree.map(lambda a, s=slot: np.asarray(a[s]), jax.device_get(
                        state.replace(uav=None, dist_history=None, key=None)))
                    finished.append(j)
                    n_finished += 1
                    nxt = queue.pop() if queue else None
                    slot_of[slot] = nxt
                    if nxt is not None:
                        k, c, rng = items[nxt]
                        slot_config[slot] = c
                        item = self._slot_item(episodes[k], slot, pads)
                        eps = jax.tree.map(lambda a, x, s=slot: a.at[s].set(x), eps, item)
                        state = jax.tree.map(lambda a, x, s=slot: a.at[s].set(x), state,
                                             self._init_one(item, seed, rng))
                    else:
                        eps = eps.replace(real=eps.real.at[slot].set(False))
            if on_decision is not None:
                on_decision(decision, sum(j is not None for j in slot_of), n_finished)
            if len(finished) >= flush_every or (finished and not any(j is not None for j in slot_of)):
                chunk, finished = finished, []
                for c in sorted({items[j][1] for j in chunk}):
                    mine = [j for j in chunk if items[j][1] == c]
                    yield c, *self._records([episodes[items[j][0]] for j in mine], [final.pop(j) for j in mine],
                                            [rows.pop(j) for j in mine])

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

    def _records(self, episodes, finals, rows):
        """EpisodeRecords and the decisions table of finished episodes from their per-decision log rows."""
        records = []
        for e, f, rs in zip(episodes, finals, rows):
            end = np.array([r.end_position for r in rs]).reshape(-1, 3)
            records.append(M.EpisodeRecord(
                episode_id=e.episode_id, split=e.split, difficulty=e.difficulty, target=e.target_position,
                reference_path=e.reference_path, reference_length=e.reference_length,
                path=np.concatenate([np.asarray(e.start_pos, float)[None], end]),
                waypoints=np.array([r.decision.waypoint for r in rs]).reshape(-1, 3),
                stop_index=int(f.stop_index), stop_position=f.stop_position, collision=bool(f.collision),
                termination=TERMINATIONS[int(f.termination)], tokens=int(f.tokens), decisions=len(rs)))
        n_max = max(len(rs) for rs in rows)
        template = rows[0][0]
        padded = []
        for rs in rows:
            fill = [jax.tree.map(np.zeros_like, template)] * (n_max - len(rs))
            padded.append(jax.tree.map(lambda *a: np.stack(a), *(rs + fill)))
        logs = jax.tree.map(lambda *a: np.stack(a), *padded)                     # (E, S, ...)
        active = np.arange(n_max)[None, :] < np.array([len(rs) for rs in rows])[:, None]
        dec = logs.decision
        table = R.decisions_from_arrays(
            [e.episode_id for e in episodes], active, logs.position, dec.candidates,
            {t: getattr(dec.scores, t) for t in R.SCORE_TERMS}, dec.chosen, dec.waypoint, dec.tokens, logs.stop)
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
                             overwrite=overwrite)
        done = writer.done_episode_ids()
        todo = [e for e in episodes if e.episode_id not in done]
    all_records: list[M.EpisodeRecord] = []
    t0 = time.perf_counter()
    first_decision_s = None

    def on_decision(d, active, finished):
        nonlocal first_decision_s
        if first_decision_s is None:
            first_decision_s = time.perf_counter() - t0
        if progress:  # episodes finished so far, those of an earlier (resumed) run included
            progress(len(episodes) - len(todo) + finished, d, active)

    for records, table in ev.run(todo, params, seed, [index[e.episode_id] for e in todo], on_decision):
        all_records += records
        if writer is not None:
            writer.append(records, table)
        if progress:
            progress(len(episodes) - len(todo) + len(all_records), None, None)
    wall = time.perf_counter() - t0
    all_records.sort(key=lambda r: index[r.episode_id])
    if writer is not None:
        metrics = writer.finalize()
    else:
        metrics = M.compute_metrics(all_records) if all_records else {}
    return all_records, metrics, {"wall_s": wall, "first_decision_s": first_decision_s or 0.0,
                                  "episodes": len(todo)}
