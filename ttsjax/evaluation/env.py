"""The decision environment, stateless in the waymax style: every method is a pure function of its arguments
(the environment holds only the static pieces built from the config: the flight function, the depth caster,
the proposer), so the evaluator, the score grid, benchmarks and figures compose the same steps.

    env = Environment(config, quad, proposer)
    state = env.init(ep, seed, index)                       # one episode's LoopState
    state, keys = env.split_keys(state)                     # batch: this decision's keys
    obs = env.observe(eps, state)                           # batch: depth views, hint
    decision = jax.vmap(env.decide)(keys, eps, obs, params) # one episode: Explore -> Refine -> Select
    state, end_position, stop = env.act(keys, eps, state, obs, decision, params)   # batch: fly, detect, end

`observe` and `act` take a leading batch axis B (they choose `lax.map` or `vmap` per piece); `decide` and
`init` are single-episode. The termination rules `act` applies are documented in `ttsjax.evaluation.loop`.
The one stateful piece is the MuJoCo C depth backend's scene table, filled by `load`.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ttsjax.evaluation import metrics as M
from ttsjax.evaluation.settings import (
    T_COLLISION,
    T_MAX_STEPS,
    T_NO_PROGRESS,
    T_STOPPED_FAR,
    T_STUCK,
    T_SUCCESS,
    TERM_RUNNING,
    EvalConfig,
    EvalParams,
)
from ttsjax.policy import pipeline, proposers
from ttsjax.policy.scoring import noisy_goal
from ttsjax.sim import assistant, collision, detector, flight
from ttsjax.sim import depth as depth_lib
from ttsjax.sim.quadrotor import QuadParams
from ttsjax.world import maps, objects, text
from ttsjax.world.episodes import Episode, episode_bearing
from ttsjax.world.scene import Geoms

MONOTONE_FRAMES = 10          # the baseline's target_distance_increasing_for_10frames: 10 logged distances
STUCK_CLOSE_DEPTH = 1 / 2.55  # m: uint8 depth <= 1 (the baseline's depth images are metres * 2.55)
STUCK_CLOSE_SHARE = 0.1       # "close": more than this share of a view's pixels that near
STUCK_MIN_MOVE = 0.1          # m: "distance": moved less than this during the decision
STUCK_TINY_DIFF = 3 / 2.55    # m: "tiny diff": mean |depth change| of the down view below this


@struct.dataclass
class EpisodeArrays:
    """One episode on the device. geoms (G): target, distractors, then the map; owner (G,) -1 map, 0 target,
    d >= 1 distractor d; target (3,) centre; distractors (D, 3) centres, distractor_valid (D,);
    ref_path (P, 3), ref_valid (P,); bearing (3,) world direction of the instruction's bearing;
    start (); host_id () int32 index for the host depth backend; instruction (L,) int32 token ids;
    real () False for batch padding.

    Object facts for perception (the "baseline" detector; `episode_arrays` always fills them, a hand-built
    episode may leave them None): target_points (S, 3) sample points (`objects.sample_points`: part centres,
    world metres), target_points_valid (S,); target_size (2,) (width, height) metres (`objects.object_size`);
    distractor_points (D, S, 3), distractor_points_valid (D, S), distractor_size (D, 2) (zeros / False for a
    padding distractor); distractor_similarity (D,) to the target type (`objects.similarity`, 0 padding);
    target_unseen () bool: the target type is of the "unseen" split; map_unseen () bool: the map is of role
    "unseen" (`maps.episode_map_unseen`: the `um` split's maps).
    The surrogate's "apparent" perception reads the same facts (`proposers.EpisodeInfo`).
    stream () int32: the episode's random-stream id under `streams="crn"` (`episode_stream` of its id;
    `episode_arrays` fills it; a hand-built episode must set it to run under "crn")."""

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
    target_points: jax.Array | None = None
    target_points_valid: jax.Array | None = None
    target_size: jax.Array | None = None
    distractor_points: jax.Array | None = None
    distractor_points_valid: jax.Array | None = None
    distractor_size: jax.Array | None = None
    distractor_similarity: jax.Array | None = None
    target_unseen: jax.Array | None = None
    stream: jax.Array | None = None
    map_unseen: jax.Array | None = None


def episode_stream(episode_id: str) -> int:
    """The random-stream id of an episode under `streams="crn"`: CRC-32 of its id, masked to 31 bits (a
    non-negative int32), so an episode draws the same numbers in any list, subset or order."""
    return zlib.crc32(str(episode_id).encode()) & 0x7FFFFFFF


OBJECT_SAMPLES = objects.SAMPLE_POINTS  # S: sample points per object


@struct.dataclass
class LoopState:
    """Per-episode loop state (batched). termination: -1 running, else an index into TERMINATIONS;
    dist_history: the distances to the target of the last decisions (a ring: decision k at k % length;
    length no_progress_window, or MONOTONE_FRAMES under the "monotone" rule); oracle: a commanded waypoint
    came within 20 m of the target (kept only under early_end); stop_source: who fired the first stop
    (-1 none, 0 the target, d >= 1 distractor d; the "oracle" detector reports 1 for any distractor).;
    for the baseline's assistant levels ("L1", "L2", `ttsjax.sim.assistant`): prev_position (3,) the
    position at the start of the previous decision (the start at first); help_history (L2_WINDOW,) bool the
    L2 help given at the last decisions, oldest first (True-filled at the start: `assistant.l2_help`);
    target_detected () bool whether the stop detector saw the target from the current position.
    With the stuck rules and the JAX depth caster (`Environment.carry_views`; None otherwise): depth (5, H, W)
    the views the last decision's stuck rules rendered at the current pose, depth_ok () bool whether they
    are that pose's (False at the start and after a collision): the next `observe` reuses them instead of
    rendering the same views again."""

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
    oracle: jax.Array
    stop_source: jax.Array
    prev_position: jax.Array
    help_history: jax.Array
    target_detected: jax.Array
    depth: jax.Array | None = None
    depth_ok: jax.Array | None = None


@struct.dataclass
class StepLog:
    """What one decision logs per episode (batched): active before it, where it was taken, the decision,
    where the UAV ended, whether it stopped."""

    active: jax.Array
    position: jax.Array
    decision: pipeline.DecisionRecord
    end_position: jax.Array
    stop: jax.Array


def episode_host_arrays(ep: Episode, host_id: int, config: EvalConfig, pad_geoms: int) -> EpisodeArrays:
    """One episode's `EpisodeArrays` as NumPy arrays, each leaf of the dtype JAX gives it (float32, int32, bool):
    what the batched loop stages on the host and scatters into slots. `episode_arrays` is the same on the
    device. The start state is `flight.UAVState.hover` computed by XLA (`hover_host`), so its quaternion has the
    bits of the device computation (NumPy's float32 cos and sin differ from XLA's in the last bit)."""
    parts = [ep.target.geoms("target")] + [d.geoms("distractor") for d in ep.distractors]
    geoms = Geoms.concatenate(parts + [maps.episode_map(ep).geoms])
    owner = np.full(pad_geoms, -1, np.int32)        # -1: the map (and padding)
    start = 0
    for i, g in enumerate(parts):                   # 0: the target, d >= 1: distractor d
        owner[start:start + len(g)] = i
        start += len(g)
    dmax = config.max_distractors
    dist = np.zeros((dmax, 3), np.float32)
    dvalid = np.zeros(dmax, bool)
    n_pts = objects.SAMPLE_POINTS
    tpts, tpv = objects.sample_points(ep.target.type, ep.target.pos, ep.target.yaw)
    dpts, dpv = np.zeros((dmax, n_pts, 3), np.float32), np.zeros((dmax, n_pts), bool)
    dsize, dsim = np.zeros((dmax, 2), np.float32), np.zeros(dmax, np.float32)
    for i, d in enumerate(ep.distractors[:dmax]):
        dist[i] = objects.object_centre(d.type, d.pos)
        dvalid[i] = True
        dpts[i], dpv[i] = objects.sample_points(d.type, d.pos, d.yaw)
        dsize[i] = objects.object_size(d.type)
        dsim[i] = objects.similarity(ep.target.type, d.type)
    p = assistant.level_reference(config.assistant, ep.reference_path)   # what the hint reads
    pmax = bucket_size(len(p), config.path_bucket)
    ref = np.concatenate([p, np.repeat(p[-1:], pmax - len(p), 0)]).astype(np.float32)
    host = _host_array
    return jax.tree.map(np.asarray, EpisodeArrays(   # numpy scalars -> 0-d arrays
        geoms=collision.host_geoms(geoms, pad_geoms), owner=owner,
        target=host(ep.target_position, np.float32), distractors=dist,
        distractor_valid=dvalid, ref_path=ref,
        ref_valid=np.arange(pmax) < len(p), bearing=host(bearing_direction(ep)),
        start=hover_host(np.asarray(ep.start_pos, np.float32), np.float32(ep.start_yaw)),
        host_id=np.int32(host_id), instruction=host(text.encode(ep.instruction)), real=np.bool_(True),
        target_points=host(tpts), target_points_valid=host(tpv),
        target_size=host(objects.object_size(ep.target.type), np.float32),
        distractor_points=dpts, distractor_points_valid=dpv,
        distractor_size=dsize, distractor_similarity=dsim,
        target_unseen=np.bool_(objects.get_type(ep.target.type).split == "unseen"),
        stream=np.int32(episode_stream(ep.episode_id)), map_unseen=np.bool_(maps.episode_map_unseen(ep))))


def episode_arrays(ep: Episode, host_id: int, config: EvalConfig, pad_geoms: int) -> EpisodeArrays:
    """Host -> device form of one episode (`episode_host_arrays` on the device)."""
    return jax.tree.map(jnp.asarray, episode_host_arrays(ep, host_id, config, pad_geoms))


def _host_array(value, dtype=None) -> np.ndarray:
    """`np.asarray(value, dtype)` in the dtype `jnp.asarray` would give it (64-bit types narrowed unless x64)."""
    a = np.asarray(value, dtype)
    return a.astype(jax.dtypes.canonicalize_dtype(a.dtype), copy=False)


@jax.jit
def _hover_jit(pos, yaw):
    return flight.UAVState.hover(pos, yaw)


def hover_host(pos, yaw) -> flight.UAVState:
    """`flight.UAVState.hover(pos, yaw)` by XLA, as NumPy arrays (one compiled call instead of nine eager ops;
    bit-identical to the eager ops: tests/test_batching.py)."""
    return jax.tree.map(np.asarray, _hover_jit(pos, yaw))


def bearing_direction(ep: Episode) -> np.ndarray:
    """(3,) world unit vector of the instruction's bearing: the start yaw turned by the stated angle (degrees,
    rounded as the instruction prints it; positive = to the right)."""
    world_yaw = ep.start_yaw - math.radians(round(episode_bearing(ep)))
    return np.array([math.cos(world_yaw), math.sin(world_yaw), 0.0], np.float32)


def bucket_size(n: int, step: int) -> int:
    """The padded size for n items: n rounded up to a multiple of `step`, at least `step` (one compiled shape
    serves every count in a bucket)."""
    return max(step, -(-n // step) * step)


class Environment:
    """The static pieces of one `EvalConfig` and the pure steps built on them. `proposer` is a JAX-native
    proposer, or a host proposer (then `decide` is not used: the evaluator calls the host once per round)."""

    def __init__(self, config: EvalConfig, quad: QuadParams, proposer):
        self.config = config
        self.quad = quad
        self.proposer = proposer
        self.pipe = pipeline.PipelineConfig(config.p_max, config.s_max, config.safety, config.goal_mode,
                                            config.streams)
        self.n_steps = max(1, int(round(config.decision_time / quad.timestep)))   # physics steps per decision
        self.fly = flight.make_flight(quad, config.engine, self.n_steps)
        self.depth_host = None
        if config.depth_backend == "mujoco":
            self.depth_host = depth_lib.DepthHost(config.resolution)
        self.depth_fn = depth_lib.make_depth_fn(config.depth_backend, config.resolution, host=self.depth_host)
        # the stuck rules render the views at the pose the next decision observes: carried in the loop state
        # (the host backend renders a whole batch per call, so it keeps rendering in observe)
        self.carry_views = config.stuck and config.depth_backend == "jax"

    def observe(self, eps: EpisodeArrays, state: LoopState) -> proposers.Observation:
        """Batch: depth views, then the rest per episode. The JAX caster runs under `lax.map`: its culling
        loops then stop per episode, not at the batch's slowest (measured ~2x faster than vmap), and an
        ended episode's slot costs nothing (its views are not used). With `carry_views`, a slot whose state
        holds its pose's views (depth_ok: rendered by the last decision's stuck rules, the same caster at the
        same pose) reuses them; only the others render."""
        if not self.carry_views:
            depth = self.render(eps, state.uav.position, state.uav.yaw, state.active)
        else:
            carried = state.active & state.depth_ok
            depth = self.render(eps, state.uav.position, state.uav.yaw, state.active & ~carried)
            depth = jnp.where(carried[:, None, None, None], state.depth, depth)
        return jax.vmap(self._observation_one)(eps, state, depth)

    def render(self, eps: EpisodeArrays, pos, yaw, active):
        """Batch: the five depth views (B, 5, H, W) at positions pos (B, 3), yaws (B,); an inactive slot's
        views are blank (100 m) with the JAX caster, which skips them."""
        if self.config.depth_backend == "mujoco":
            return jax.vmap(self.depth_fn)(eps.host_id, pos, yaw)      # one host call for the batch
        res = self.config.resolution
        blank = jnp.full((5, res, res), 100.0, jnp.float32)
        return jax.lax.map(lambda x: jax.lax.cond(x[3], lambda: self.depth_fn(x[0], x[1], x[2]), lambda: blank),
                           (eps.geoms, pos, yaw, active))

    def _observation_one(self, ep: EpisodeArrays, state: LoopState, depth) -> proposers.Observation:
        pos, yaw = state.uav.position, state.uav.yaw
        cam_pos, cam_mat = depth_lib.camera_frames(pos, yaw)
        hint = assistant.stage_hint(self.config.assistant, pos, yaw, state.step, ep.ref_path, ep.ref_valid, depth,
                                    prev_position=state.prev_position, help_history=state.help_history,
                                    target_detected=state.target_detected)
        return proposers.Observation(position=pos, yaw=yaw, depth=depth, cam_pos=cam_pos, cam_mat=cam_mat,
                                     fovy=jnp.float32(90.0), step=state.step, hint=hint, bearing=ep.bearing,
                                     instruction=ep.instruction)

    def goal(self, key, ep, obs):
        """(3,) what the scorer's `goal` means under the static goal mode (see `ttsjax.policy.scoring`)."""
        if self.config.goal_mode == "bearing":
            return ep.bearing
        if self.config.goal_mode == "estimate":
            return noisy_goal(key, ep.target, obs.position)
        return ep.target

    def decide(self, key, ep, obs, params: EvalParams):
        """One episode's decision (`pipeline.DecisionRecord`): Explore (Par calls) -> Refine (Ser - 1 rounds)
        -> Select, with this episode's `params` (no batch axis)."""
        k_goal, k_dec = jax.random.split(key)
        info = proposers.EpisodeInfo(target=ep.target, distractors=ep.distractors,
                                     distractor_valid=ep.distractor_valid,
                                     map_unseen=ep.map_unseen,
                                     **{f: getattr(ep, f) for f in proposers.APPARENT_FIELDS})
        geoms = ep.geoms if self.config.safety == "geometric" else None
        return pipeline.explore_refine_select(k_dec, obs, info, self.goal(k_goal, ep, obs), self.proposer,
                                              params.proposer, params.score, params.par, params.ser, self.pipe,
                                              geoms=geoms)

    def act(self, keys, eps: EpisodeArrays, state: LoopState, obs, decision, params: EvalParams):
        """Batch: fly (vmap), check every physics step for a collision (`lax.map`, so the culled loop stops
        per episode), then the stop detector and the termination rules (vmap). `params` is per slot: every
        leaf has the batch's leading axis (`take_params`)."""
        ok = jnp.all(jnp.isfinite(decision.waypoint), axis=-1, keepdims=True)
        waypoint = jnp.where(ok, decision.waypoint, obs.position)      # an unusable answer: hover in place
        result = self.fly_batch(state.uav, waypoint, params.gains, params.max_speed, state.active)
        positions = jnp.concatenate([obs.position[:, None], result.positions], axis=1)
        r = self.quad.body_radius
        hit = jax.lax.map(lambda x: jax.lax.cond(x[2], lambda: collision.first_collision(x[0], x[1], r),
                                                 lambda: jnp.int32(-1)), (eps.geoms, positions, state.active))
        views = None
        if self.config.stuck:       # the views after the flight (a collided slot's are not used)
            after = flight.UAVState(qpos=result.qpos, qvel=result.qvel)
            if self.config.stuck_tiny_diff and not hasattr(obs, "depth"):
                raise ValueError("stuck_tiny_diff needs the observation's depth views (obs.depth)")
            live = state.active & (hit < 0)
            if self.carry_views:    # the next decision's pose, as the state will hold it (see `_next_pose`)
                after = flight.UAVState(qpos=self._next_pose(state, result, positions, hit), qvel=result.qvel)
            views = (obs.depth if self.config.stuck_tiny_diff else None,
                     self.render(eps, after.position, after.yaw, live))
        det = None
        if self.config.detector == "baseline":
            det = self._baseline_detection(keys, eps, result, positions, hit, params, state.active)
        new, end_pos, stop = jax.vmap(self._finish_one)(keys, eps, state, decision, result, positions, hit, params,
                                                        views, det)
        helped = jax.vmap(assistant.push_help)(state.help_history, obs.hint != assistant.HINT_NONE)  # L2's deque
        new = new.replace(help_history=jnp.where(state.active[:, None], helped, new.help_history))
        if self.carry_views:        # the views at the end pose, for the next observe (a collided slot has none)
            new = new.replace(uav=new.uav.replace(qpos=after.qpos),
                              depth=jnp.where(state.active[:, None, None, None], views[1], state.depth),
                              depth_ok=jnp.where(state.active, hit < 0, state.depth_ok))
        return new, end_pos, stop

    def fly_batch(self, uav: flight.UAVState, waypoint, gains, max_speed, active) -> flight.FlightResult:
        """Batch: every slot's flight (`flight.make_flight`), leaves with the batch's leading axis B.
        `EvalConfig.flight_chunk` C = 0: one vmap over the batch. C > 0: `lax.map` over chunks of min(C, B)
        slots (the last one padded with copies of the last slot), one vmap within each, and a chunk with no
        active slot is not flown: its slots keep their state (hovering where they are, no thrust, never
        reached), which `_finish_one` discards as it discards every ended slot's. A slot's numbers depend on
        its chunk's width and its place in it, not on the other slots' values or on whether they have ended."""
        fly = jax.vmap(self.fly)
        b, chunk = active.shape[0], self.config.flight_chunk
        if chunk == 0:
            return fly(uav, waypoint, gains, max_speed)
        chunk = min(chunk, b)
        n = -(-b // chunk)

        def chunks(x):
            x = jnp.concatenate([x, jnp.repeat(x[-1:], n * chunk - b, axis=0)]) if n * chunk > b else x
            return x.reshape((n, chunk) + x.shape[1:])

        def one(x):
            u, w, g, m, live = x
            q = u.qpos.astype(jnp.float32)
            unflown = lambda: flight.FlightResult(  # noqa: E731
                qpos=q, qvel=u.qvel.astype(jnp.float32),
                positions=jnp.broadcast_to(q[:, None, :3], (chunk, self.n_steps, 3)),
                ctrl=jnp.zeros((chunk, self.n_steps, 4), jnp.float32),
                reached_step=jnp.full((chunk,), -1, jnp.int32))
            return jax.lax.cond(jnp.any(live), lambda: fly(u, w, g, m), unflown)

        out = jax.lax.map(one, jax.tree.map(chunks, (uav, waypoint, gains, max_speed, active)))
        return jax.tree.map(lambda y: y.reshape((n * chunk,) + y.shape[2:])[:b], out)

    def _next_pose(self, state: LoopState, result, positions, hit):
        """(B, 7) the qpos the new state holds (an ended slot keeps its own) as one materialized array
        (optimization barrier), which act both renders the carried views from and puts in the state: the
        heading is then computed from the same bits, laid out as the next observe reads them. (XLA:CPU rounds
        an arctan2 of quaternion products by context, FMA contraction included: a heading computed from the
        flight's own output can differ by an ulp from the next observe's and move some pixels by ~1e-4 m.)"""
        end = jax.vmap(self._end_pose)(result, positions, hit)[1]
        return jax.lax.optimization_barrier(jnp.where(state.active[:, None], end.qpos, state.uav.qpos))

    @staticmethod
    def _end_pose(result, positions, hit):
        """One episode after its flight: (end position (3,), UAV state), the first colliding step's if any."""
        collided = hit >= 0
        end_pos = jnp.where(collided, positions[jnp.maximum(hit, 0)], result.qpos[:3])
        uav = flight.UAVState(qpos=result.qpos.at[:3].set(end_pos), qvel=jnp.where(collided, 0.0, result.qvel))
        return end_pos, uav

    def _baseline_detection(self, keys, eps: EpisodeArrays, result, positions, hit, params: EvalParams, active):
        """Batch: the "baseline" detector at each slot's end pose, (detected, false stop, source) (B,). Under
        `lax.map`, one episode at a time (measured faster than vmap: its culling loops stop per episode, and
        the temporaries stay small); an ended slot is skipped (False, False, -1: its new state is not kept)."""
        cfg = self.config
        end_pos, uav = jax.vmap(self._end_pose)(result, positions, hit)
        objs = jax.vmap(self._objects)(eps)

        def one(x):
            key, geoms, owner, ob, pos, yaw, prm, detect_prob, false_stop_prob, live = x

            def run():
                cam_pos, cam_mat = depth_lib.camera_frames(pos, yaw)
                d = detector.detect_baseline(key, geoms, owner, ob, cam_pos, cam_mat, detect_prob, false_stop_prob,
                                             prm, cfg.stop_range)
                return d.target_stop, d.distractor_stop, d.source

            return jax.lax.cond(live, run, lambda: (jnp.bool_(False), jnp.bool_(False), jnp.int32(-1)))

        return jax.lax.map(one, (keys, eps.geoms, eps.owner, objs, end_pos, uav.yaw, params.detector,
                                 params.detect_prob, params.false_stop_prob, active))

    def _objects(self, ep: EpisodeArrays) -> detector.DetectorObjects:
        """The target and the distractors as the "baseline" detector's N = 1 + D objects."""
        if ep.target_points is None:
            raise ValueError('detector="baseline" needs the episode\'s object facts (target_points, ...): build '
                             "the EpisodeArrays with episode_arrays")
        cat = lambda a, b: jnp.concatenate([a[None], b])  # noqa: E731
        return detector.DetectorObjects(
            points=cat(ep.target_points, ep.distractor_points),
            points_valid=cat(ep.target_points_valid, ep.distractor_points_valid),
            size=cat(ep.target_size, ep.distractor_size), centre=cat(ep.target, ep.distractors),
            present=cat(jnp.bool_(True), ep.distractor_valid),
            similarity=cat(jnp.float32(1.0), ep.distractor_similarity))

    def stuck_rules(self, position_before, end_pos, views):
        """The baseline's `check_collision_by_depth` stuck rules for one episode (see `ttsjax.evaluation.loop`):
        "close" (more than 10 % of any view's pixels at <= 1/2.55 m), "distance" (moved < 0.1 m), and with
        stuck_tiny_diff "tiny diff" (mean |depth change| of the down view < 3/2.55 m). views: (depth before
        (5, H, W) or None, depth after (5, H, W))."""
        before, after = views
        pixels = after.shape[1] * after.shape[2]        # a count against 10 % of the count, as the baseline: exact
        close = jnp.any(jnp.sum(after <= STUCK_CLOSE_DEPTH, axis=(1, 2)) > STUCK_CLOSE_SHARE * pixels)
        stuck = close | (jnp.linalg.norm(end_pos - position_before) < STUCK_MIN_MOVE)
        if self.config.stuck_tiny_diff:
            stuck = stuck | (jnp.mean(jnp.abs(after[4] - before[4])) < STUCK_TINY_DIFF)
        return stuck

    def _finish_one(self, key, ep: EpisodeArrays, state: LoopState, decision, result, positions, hit,
                    params: EvalParams, views=None, det=None):
        """One episode's end of decision; det: the "baseline" detector's (detected, false stop, source) at the
        end pose (`_baseline_detection`; None: run here, as for the oracle detector)."""
        cfg = self.config
        collided = hit >= 0
        end_pos, uav = self._end_pose(result, positions, hit)
        if cfg.detector == "oracle":
            cam_pos, cam_mat = depth_lib.camera_frames(end_pos, uav.yaw)
            target_seen, distractor_seen = detector.detect(
                ep.geoms, ep.owner, ep.target, ep.distractors, ep.distractor_valid, end_pos, cam_pos, cam_mat,
                jnp.float32(90.0), cfg.resolution, cfg.stop_range)
            k_detect, k_false = jax.random.split(key)
            detected = target_seen & (jax.random.uniform(k_detect) < params.detect_prob)
            false_stop = distractor_seen & (jax.random.uniform(k_false) < params.false_stop_prob)
            source = jnp.where(detected, 0, jnp.where(false_stop, 1, -1)).astype(jnp.int32)
            seen = target_seen
        else:
            if det is None:         # one episode on its own (act passes the batch's, from _baseline_detection)
                cam_pos, cam_mat = depth_lib.camera_frames(end_pos, uav.yaw)
                d = detector.detect_baseline(key, ep.geoms, ep.owner, self._objects(ep), cam_pos, cam_mat,
                                             params.detect_prob, params.false_stop_prob, params.detector,
                                             cfg.stop_range)
                det = d.target_stop, d.distractor_stop, d.source
            detected, false_stop, source = det
            seen = detected     # the detector fired on the target (front or down view; the baseline's L2 asks all five)
        stop = ~collided & (detected | false_stop)
        dist = jnp.linalg.norm(end_pos - ep.target)
        step = state.step + 1
        if cfg.no_progress_rule == "monotone":       # the last MONOTONE_FRAMES distances never decrease
            n = MONOTONE_FRAMES
            history = state.dist_history.at[step % n].set(dist)
            last = history[(step - (n - 1) + jnp.arange(n)) % n]          # oldest first
            no_progress = (step >= n - 1) & jnp.all(jnp.diff(last) >= 0)
        else:
            w = cfg.no_progress_window
            past = state.dist_history[step % w]
            no_progress = (step >= w) & (dist >= past)
            history = state.dist_history.at[step % w].set(dist)
        stuck = ~collided & self.stuck_rules(state.uav.position, end_pos, views) if cfg.stuck else jnp.bool_(False)
        if cfg.stuck or cfg.no_progress_rule == "monotone":
            # the baseline applies these rules to the new observation before it reads the stop (update_metric
            # skips an episode they ended), so a stop in the same decision does not count
            stop = stop & ~stuck & ~(no_progress & (cfg.no_progress_rule == "monotone"))
        near = jnp.linalg.norm(end_pos - ep.target) <= M.SUCCESS_RADIUS
        first_stop = stop & (state.stop_index < 0)
        stop_index = jnp.where(first_stop, state.step, state.stop_index)
        stop_position = jnp.where(first_stop, end_pos, state.stop_position)
        success = first_stop & near
        rest = jnp.where(no_progress, T_NO_PROGRESS, jnp.where(step >= cfg.max_decisions, T_MAX_STEPS, TERM_RUNNING))
        oracle = state.oracle
        if cfg.early_end:       # a stop while the first stop was far (early_end) and an oracle success ends it
            oracle = oracle | (jnp.linalg.norm(decision.waypoint - ep.target) <= M.SUCCESS_RADIUS)
            early = (stop_index >= 0) & (jnp.linalg.norm(stop_position - ep.target) > M.SUCCESS_RADIUS)
            rest = jnp.where(stop & early & oracle, T_STOPPED_FAR, rest)
        term = jnp.where(success, T_SUCCESS, rest)
        if cfg.stuck:
            term = jnp.where(stuck, T_STUCK, term)
        term = jnp.where(collided, T_COLLISION, term)
        new = LoopState(uav=uav, step=step, active=term == TERM_RUNNING, termination=term, stop_index=stop_index,
                        stop_position=stop_position,
                        collision=state.collision | collided | stuck, tokens=state.tokens + decision.tokens,
                        dist_history=history, key=state.key, oracle=oracle,
                        stop_source=jnp.where(first_stop, source, state.stop_source),
                        prev_position=state.uav.position, help_history=state.help_history,
                        target_detected=seen,   # the L2 trigger's target detection (assistant.l2_help)
                        depth=state.depth, depth_ok=state.depth_ok)     # set by act (carry_views)
        new = jax.tree.map(lambda a, b: jnp.where(state.active, a, b), new, state)
        return new, end_pos, stop

    def split_keys(self, state: LoopState):
        """Batch: (state, keys (B, 3, 2)): keys[:, 1] for this decision (`decide`), keys[:, 2] for its flight,
        detector and termination (`act`). "crn": `split(fold_in(episode key, decision index), 3)`, the episode
        key carried unchanged, so decision t's draws depend on (episode, t) alone; "legacy": the carried key is
        split in three and keys[:, 0] carried to the next decision."""
        if self.config.streams == "legacy":
            keys = jax.vmap(lambda k: jax.random.split(k, 3))(state.key)
            return state.replace(key=keys[:, 0]), keys
        keys = jax.vmap(lambda k, t: jax.random.split(jax.random.fold_in(k, t), 3))(
            state.key, state.step.astype(jnp.uint32))
        return state, keys

    # ---- episodes in and out of slots ---------------------------------------------------------------------
    def init(self, ep: EpisodeArrays, seed: int, index: int) -> LoopState:
        """Initial loop state of one episode. Its key is `fold_in(PRNGKey(seed), s)` with s the episode's own
        stream id `ep.stream` (`episode_stream` of its id) under `streams="crn"`, its position `index` in the
        run's episode list under "legacy" (`index` is then unused by "crn")."""
        if self.config.streams == "legacy":
            stream = index
        elif ep.stream is None:
            raise ValueError('streams="crn" keys an episode by its stream id: build the EpisodeArrays with '
                             "episode_arrays, or set stream (episode_stream of its id)")
        else:
            stream = ep.stream
        dist0 = jnp.linalg.norm(ep.start.qpos[:3] - ep.target)
        n_hist = MONOTONE_FRAMES if self.config.no_progress_rule == "monotone" else self.config.no_progress_window
        return LoopState(uav=ep.start, step=jnp.int32(0), active=ep.real, termination=jnp.int32(TERM_RUNNING),
                         stop_index=jnp.int32(-1), stop_position=jnp.full(3, jnp.nan, jnp.float32),
                         collision=jnp.bool_(False), tokens=jnp.int32(0),
                         dist_history=jnp.full(n_hist, dist0, jnp.float32),
                         key=jax.random.fold_in(jax.random.PRNGKey(seed), stream), oracle=jnp.bool_(False),
                         stop_source=jnp.int32(-1), prev_position=ep.start.qpos[:3],
                         help_history=assistant.initial_help_history(), target_detected=jnp.bool_(False),
                         **self._no_views())

    def _no_views(self) -> dict:
        """LoopState's carried views at the start: none (depth_ok False), or the fields off (None)."""
        if not self.carry_views:
            return {}
        res = self.config.resolution
        return dict(depth=jnp.zeros((5, res, res), jnp.float32), depth_ok=jnp.bool_(False))

    def pads(self, episodes: Sequence[Episode]) -> tuple[int, int]:
        """(geoms, reference-path points) padded sizes that fit every episode given (one compiled shape)."""
        cfg = self.config
        n_geoms = max(len(maps.episode_map(e).geoms) + len(e.object_geoms()) for e in episodes)
        n_path = max(len(assistant.level_reference(cfg.assistant, e.reference_path)) for e in episodes)
        return bucket_size(n_geoms, cfg.geom_bucket), bucket_size(n_path, cfg.path_bucket)

    def load(self, ep: Episode, slot: int, pads) -> EpisodeArrays:
        """Episode `ep` put into batch slot `slot`, padded to `pads` (registered with the host depth backend)."""
        if self.depth_host is not None:
            self.depth_host.register(slot, Geoms.concatenate([ep.object_geoms(), maps.episode_map(ep).geoms]))
        return episode_arrays(ep, slot, dataclasses.replace(self.config, path_bucket=pads[1]), pads[0])
