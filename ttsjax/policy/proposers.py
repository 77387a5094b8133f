"""Waypoint proposers: the surrogate VLM (JAX-native, default), baselines, and host-side proposers.

A proposer answers one call for one episode: `propose(key, obs, info, params)` returns a candidate waypoint
(3,) in world metres and the tokens the call cost; `refine(key, obs, info, params, candidate, round)` returns
a revised waypoint for a plan under review. JAX-native proposers are pure functions that run inside `jit`;
the pipeline vmaps them over parallel calls and episodes. Host proposers (a real VLM server, a replay of
recorded answers) implement `propose_batch` / `refine_batch` on NumPy arrays and receive the whole batch of
episodes in one host call.

`EpisodeInfo` holds what the benchmark knows but a VLM does not see as numbers (target and distractor
positions, sizes, sample points, look-alike similarity). The surrogate uses it only through its perception model
(noise, visibility or apparent size, confusion; `ttsjax.policy.perception`); the Straight-to-goal bound uses it
directly and says so.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import jax
import jax.numpy as jnp
from flax import struct

from ttsjax.policy import perception as perception_lib

# The hint vocabulary is the assistant's; re-exported here because an Observation carries it.
from ttsjax.sim.assistant import (  # noqa: F401
    HINT_CRUISE,
    HINT_LANDING,
    HINT_LEFT,
    HINT_NONE,
    HINT_RIGHT,
    HINT_TAKEOFF,
    HINTS,
)
from ttsjax.sim.views import clean_depth, project_points


@struct.dataclass
class Observation:
    """What the UAV observes at one decision (one episode; batch axes are added by vmap).

    position (3,) m; yaw () rad; depth (K, H, W) m; cam_pos (K, 3); cam_mat (K, 3, 3) camera-to-world;
    fovy () degrees; step () int decision index; hint () int index into `ttsjax.sim.assistant.HINTS`;
    bearing (3,) unit world direction of the instruction's initial bearing (from the start pose);
    instruction (L,) int32 token ids of the instruction text (`ttsjax.world.text.encode`), or None.
    """

    position: jax.Array
    yaw: jax.Array
    depth: jax.Array
    cam_pos: jax.Array
    cam_mat: jax.Array
    fovy: jax.Array
    step: jax.Array
    hint: jax.Array
    bearing: jax.Array
    instruction: jax.Array | None = None


@struct.dataclass
class EpisodeInfo:
    """Privileged episode facts: target (3,) centre; distractors (D, 3) centres; distractor_valid (D,) bool.

    Read only by the surrogate's "apparent" perception (None where a caller has no such facts; "range" needs none):
    target_points (S, 3) world sample points of the target, target_points_valid (S,) which exist;
    target_size (2,) (width, height) metres; distractor_points (D, S, 3), distractor_points_valid (D, S);
    distractor_size (D, 2); distractor_similarity (D,) in [0, 1], how alike each distractor looks to the target
    (1 = indistinguishable); target_unseen () bool, the target's type never occurs in training.
    map_unseen () bool, the map is held out of training (read by either perception mode; None: a seen map).
    """

    target: jax.Array
    distractors: jax.Array
    distractor_valid: jax.Array
    target_points: jax.Array | None = None
    target_points_valid: jax.Array | None = None
    target_size: jax.Array | None = None
    distractor_points: jax.Array | None = None
    distractor_points_valid: jax.Array | None = None
    distractor_size: jax.Array | None = None
    distractor_similarity: jax.Array | None = None
    target_unseen: jax.Array | None = None
    map_unseen: jax.Array | None = None


APPARENT_FIELDS = ("target_points", "target_points_valid", "target_size", "distractor_points",
                   "distractor_points_valid", "distractor_size", "distractor_similarity", "target_unseen")


# Valid ranges of the surrogate's knobs, as metadata of the fields (`knob_ranges()`): the sweep's
# `surrogate.<field>` keys are checked against them with the run options' wording
# (`ttsjax.evaluation.options.range_problem`). low / high None: unbounded; low_open: low itself excluded.
PROBABILITY = dict(low=0.0, high=1.0)
POSITIVE = dict(low=0.0, low_open=True)
NON_NEGATIVE = dict(low=0.0)
ANY = {}


def knob(default: float, valid: dict):
    """A `SurrogateParams` field: its default and its valid range (`valid`, one of the dicts above)."""
    return struct.field(default=default, metadata={"range": dict(valid)})


def knob_ranges() -> dict[str, dict]:
    """{field: range dict (low, high, low_open)} of every `SurrogateParams` knob, in field order."""
    return {f.name: f.metadata.get("range", {}) for f in dataclasses.fields(SurrogateParams)}


@struct.dataclass
class SurrogateParams:
    """Knobs of the surrogate VLM (all traced; they can be swept without recompiling). Metres, radians.

    Perception, "range" mode (the default): the target is recognised when it is within `visibility_range` and its
    centre is visible in a depth view (in the image and not occluded: observed depth >= distance - 1 m); with
    probability `p_confuse` the model aims at a visible look-alike distractor (picked uniformly) instead.
    Perception, "apparent" mode (`ttsjax.policy.perception`; `visibility_range` unused): the target is recognised
    with probability sigmoid((ln px - ln px50) / `recog_px_scale`) * visible_fraction ** `recog_vis_power`, where
    px = (`vlm_px` / 2) * max(width, height) / distance is its apparent size in the `vlm_px`-square 90 degree
    views the VLM is given, visible_fraction the share of its sample points the depth views show unoccluded, and
    px50 = `recog_px50`, times `unseen_px_factor` for a target of a type unseen in training. Each valid distractor
    d is taken for the target with probability `p_confuse` * similarity_d ** `confuse_power` * (its own
    recognition probability, px50 = `recog_px50`), independently; when any is, the model aims at one of those
    (picked uniformly), whether or not it recognised the target.
    Either mode: the model aims at the target seen with bearing noise `bearing_noise` and relative range noise
    `range_noise`, stopping `approach_margin` short of it. When it does not see the target it flies by
    the instruction's initial bearing (noise `blind_bearing_noise`), or with probability `p_follow_hint` by the
    assistant's stage hint (left / right = turn 90 degrees, cruise = ahead, take off / landing = up / down).
    Obstacle awareness: with probability `p_obstacle_aware` the model looks where it is going: of the
    directions at yaw offsets 0, +-25, +-50, +-75 degrees from the intended one, it takes the nearest whose
    observed free distance (the depth image along that direction) is at least `clear_margin` + 1 m, and keeps
    the step `clear_margin` short of the surface; otherwise it flies the intended direction regardless.
    Step length ~ LogNormal(log(step_median), step_sigma), capped at `step_max` and at the perceived distance.
    Downward bias: each proposal drops by ~ N(down_bias, down_bias/2) metres, times `notice_factor` when the
    safety notice is in the first prompt (the failure the paper reports; the notice reduces it).
    Refinement, per round: with probability `p_correct` the plan is re-aimed at a fresh perception with noise
    scaled by `refine_noise_scale`; with probability `p_avoid` a plan whose segment runs into an observed
    surface is shortened to stop `avoid_margin` short of it; otherwise the answer is a fresh sample pulled
    toward the plan under review with weight `anchor` (anchor = 1: the plan is repeated). "Reflection is
    neutral" is p_correct = p_avoid = 0 (answers are new draws of the same distribution, anchored);
    "reflection helps" is p_correct, p_avoid > 0. The anchored draw of a neutral round shortens steps (the mean of
    two displacements in different directions is shorter than either): "reflection is a no-op"
    (`REFLECTION_NOOP`: p_correct = p_avoid = 0, anchor = 1) returns the plan under review unchanged, exactly.
    Candidate correlation: with probability `candidate_correlation` each Explore call after the first repeats the
    first call's answer (its random draws; `ttsjax.policy.pipeline.explore_keys`): 0 (the default) gives Par
    independent calls, 1 Par copies of one answer (a model whose sampling has collapsed onto one mode).
    Tokens per call: prompt = prompt_text_tokens + n_views * image_tokens + history_tokens * step
    (+ quote_tokens in a refinement prompt); completion = completion_tokens.
    """

    visibility_range: jax.Array = knob(40.0, POSITIVE)
    bearing_noise: jax.Array = knob(0.2, NON_NEGATIVE)
    range_noise: jax.Array = knob(0.15, NON_NEGATIVE)
    p_confuse: jax.Array = knob(0.3, PROBABILITY)
    blind_bearing_noise: jax.Array = knob(0.6, NON_NEGATIVE)
    p_follow_hint: jax.Array = knob(0.2, PROBABILITY)
    p_obstacle_aware: jax.Array = knob(0.85, PROBABILITY)
    clear_margin: jax.Array = knob(3.0, NON_NEGATIVE)
    approach_margin: jax.Array = knob(3.0, NON_NEGATIVE)
    step_median: jax.Array = knob(8.0, POSITIVE)
    step_sigma: jax.Array = knob(0.4, NON_NEGATIVE)
    step_max: jax.Array = knob(15.0, POSITIVE)
    down_bias: jax.Array = knob(0.8, ANY)
    notice_factor: jax.Array = knob(0.3, NON_NEGATIVE)
    p_correct: jax.Array = knob(0.4, PROBABILITY)
    p_avoid: jax.Array = knob(0.5, PROBABILITY)
    refine_noise_scale: jax.Array = knob(0.5, NON_NEGATIVE)
    anchor: jax.Array = knob(0.5, PROBABILITY)
    avoid_margin: jax.Array = knob(3.0, NON_NEGATIVE)
    prompt_text_tokens: jax.Array = knob(380.0, NON_NEGATIVE)
    image_tokens: jax.Array = knob(64.0, NON_NEGATIVE)
    history_tokens: jax.Array = knob(6.0, NON_NEGATIVE)
    quote_tokens: jax.Array = knob(60.0, NON_NEGATIVE)
    completion_tokens: jax.Array = knob(40.0, NON_NEGATIVE)
    # "apparent" perception (docs/surrogate.md, "Apparent perception", gives the reasoning behind each default)
    vlm_px: jax.Array = knob(256.0, POSITIVE)
    recog_px50: jax.Array = knob(12.0, POSITIVE)
    recog_px_scale: jax.Array = knob(0.5, POSITIVE)
    recog_vis_power: jax.Array = knob(1.0, NON_NEGATIVE)
    confuse_power: jax.Array = knob(1.0, NON_NEGATIVE)
    unseen_px_factor: jax.Array = knob(1.0, POSITIVE)
    # the generalisation gap to maps held out of training (docs/surrogate.md, "Unseen maps"); 1: none
    unseen_map_factor: jax.Array = knob(1.0, dict(low=1.0))
    candidate_correlation: jax.Array = knob(0.0, PROBABILITY)


REFLECTION_NEUTRAL = dict(p_correct=0.0, p_avoid=0.0, refine_noise_scale=1.0)
# A refinement that returns the plan unchanged: anchor = 1 makes the anchored answer 1 * plan + 0 * fresh draw,
# which is the plan to the bit (the fresh draw is finite); refine_noise_scale is then unused.
REFLECTION_NOOP = dict(p_correct=0.0, p_avoid=0.0, anchor=1.0)
# `--reflection` regimes and the knobs each sets ("helps": the defaults)
REFLECTION_REGIMES = {"helps": {}, "neutral": REFLECTION_NEUTRAL, "noop": REFLECTION_NOOP}


def _unit(v, eps=1e-6):
    n = jnp.sqrt(jnp.maximum(jnp.sum(v * v, -1, keepdims=True), eps * eps))
    return v / n


def _rotz(v, angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def observed_through(obs: Observation, points):
    """For world points (..., 3): the depth observed through each in every view (..., K), whether that view sees
    the point (..., K), and the point's distance from the camera (..., K)."""
    k, h, w = obs.depth.shape
    row, col, seen, dist = project_points(points, obs.cam_pos, obs.cam_mat, obs.fovy, h, w)
    return clean_depth(obs.depth).reshape(k, h * w)[jnp.arange(k), row * w + col], seen, dist


def visible(obs: Observation, point, max_range):
    """Whether `point` is within `max_range` and its line of sight is clear in some depth view."""
    observed, seen, dist = observed_through(obs, point)
    clear = seen & (observed >= dist - 1.0)
    return jnp.any(clear) & (jnp.linalg.norm(point - obs.position) <= max_range)


def apparent_recognition(obs: Observation, info: EpisodeInfo, params: SurrogateParams):
    """Recognition probabilities of the "apparent" perception: the target's `()` (px50 scaled by `unseen_px_factor`
    when `info.target_unseen`) and each distractor's `(D,)` (validity not applied). Distances are from the UAV
    position to each object's centre; visibility from `obs`'s depth views (`perception.visible_fraction`)."""

    def one(points, valid, size, centre, px50):
        observed, seen, dist = observed_through(obs, points)                    # (S, K) each
        fraction = perception_lib.visible_fraction(observed, seen, dist, valid)
        px = perception_lib.apparent_size_px(size, jnp.linalg.norm(centre - obs.position), params.vlm_px)
        return perception_lib.recognition_probability(px, fraction, px50, params.recog_px_scale,
                                                      params.recog_vis_power)

    px50 = params.recog_px50 * jnp.where(info.target_unseen, params.unseen_px_factor, 1.0)
    p_target = one(info.target_points, info.target_points_valid, info.target_size, info.target, px50)
    p_d = jax.vmap(lambda pts, v, s, c: one(pts, v, s, c, params.recog_px50))(
        info.distractor_points, info.distractor_points_valid, info.distractor_size, info.distractors)
    return p_target, p_d


def _unseen_map_gap(info: EpisodeInfo, params: SurrogateParams):
    """`unseen_map_factor` on a map held out of training (`info.map_unseen`), else 1: the factor on the bearing
    noises (target seen and blind) and on the probability of not looking where it flies (1 - p_obstacle_aware)."""
    if info.map_unseen is None:
        return jnp.float32(1.0)
    return jnp.where(info.map_unseen, params.unseen_map_factor, 1.0)


def _hint_direction(obs: Observation):
    heading = jnp.stack([jnp.cos(obs.yaw), jnp.sin(obs.yaw), 0.0])
    dirs = jnp.stack([heading, jnp.array([0.0, 0, 1]), jnp.array([0.0, 0, -1]),
                      _rotz(heading, jnp.pi / 2), _rotz(heading, -jnp.pi / 2), heading])
    return dirs[obs.hint]


def _tokens(obs, params, refine: bool):
    k = obs.depth.shape[0]
    prompt = params.prompt_text_tokens + k * params.image_tokens + params.history_tokens * obs.step
    return (prompt + (params.quote_tokens if refine else 0.0) + params.completion_tokens).astype(jnp.int32)


@dataclasses.dataclass(frozen=True)
class SurrogateVLM:
    """A stochastic model of how a navigation VLM proposes waypoints (see `SurrogateParams`).

    safety_notice: whether the first prompt carries the safety notice (default True).
    perception: static perception mode, "range" (default: within `visibility_range` with a clear centre) or
    "apparent" (apparent size and visible share at `vlm_px`; needs the `EpisodeInfo` fields `APPARENT_FIELDS`).
    """

    safety_notice: bool = True
    perception: str = "apparent"
    name: str = "surrogate"
    jax_native: bool = True

    def __post_init__(self):
        perception_lib.check_perception(self.perception)

    def default_params(self) -> SurrogateParams:
        return SurrogateParams()

    def _recognise_range(self, k_conf, k_pick, obs, info, params):
        sees_target = visible(obs, info.target, params.visibility_range)
        vis_d = jax.vmap(lambda d: visible(obs, d, params.visibility_range))(info.distractors)
        vis_d = vis_d & info.distractor_valid
        any_d = jnp.any(vis_d)
        logits = jnp.where(vis_d, 0.0, -jnp.inf)
        pick = jax.random.categorical(k_pick, jnp.where(any_d, logits, jnp.zeros_like(logits)))
        confused = any_d & (jax.random.uniform(k_conf) < params.p_confuse)
        return sees_target, confused, pick

    def _recognise_apparent(self, k_conf, k_pick, k_target, obs, info, params):
        missing = [f for f in APPARENT_FIELDS if getattr(info, f) is None]
        if missing:
            raise ValueError(f"perception='apparent' needs the EpisodeInfo fields {missing}")
        p_target, p_d = apparent_recognition(obs, info, params)
        q = perception_lib.confusion_probability(info.distractor_similarity, p_d, params.p_confuse,
                                                 params.confuse_power)
        taken = info.distractor_valid & (jax.random.uniform(k_conf, q.shape) < q)
        any_d = jnp.any(taken)
        logits = jnp.where(taken, 0.0, -jnp.inf)
        pick = jax.random.categorical(k_pick, jnp.where(any_d, logits, jnp.zeros_like(logits)))
        return jax.random.uniform(k_target) < p_target, any_d, pick

    def _perceive(self, key, obs, info, params, noise_scale):
        k_conf, k_pick, k_b, k_r, k_blind, k_hint = jax.random.split(key, 6)
        if self.perception == "range":
            sees_target, confused, pick = self._recognise_range(k_conf, k_pick, obs, info, params)
        else:
            sees_target, confused, pick = self._recognise_apparent(k_conf, k_pick, jax.random.fold_in(key, 11),
                                                                   obs, info, params)
        aim = jnp.where(confused, info.distractors[pick], info.target)
        sees = sees_target | confused
        rel = aim - obs.position
        dist = jnp.linalg.norm(rel)
        gap = _unseen_map_gap(info, params)
        seen_dir = _rotz(_unit(rel), noise_scale * gap * params.bearing_noise * jax.random.normal(k_b))
        seen_dist = dist * jnp.exp(noise_scale * params.range_noise * jax.random.normal(k_r))
        blind_dir = _rotz(obs.bearing, gap * params.blind_bearing_noise * jax.random.normal(k_blind))
        use_hint = (obs.hint != HINT_NONE) & (jax.random.uniform(k_hint) < params.p_follow_hint)
        blind_dir = jnp.where(use_hint, _hint_direction(obs), blind_dir)
        direction = jnp.where(sees, seen_dir, blind_dir)
        reach = jnp.where(sees, jnp.maximum(seen_dist - params.approach_margin, 0.0), jnp.inf)
        p_aware = jnp.where(gap != 1.0, jnp.clip(1.0 - (1.0 - params.p_obstacle_aware) * gap, 0.0, 1.0),
                            params.p_obstacle_aware)   # exactly p_obstacle_aware on a seen map
        aware = jax.random.uniform(jax.random.fold_in(key, 7)) < p_aware
        free_dir, free = _free_direction(obs, direction, params.clear_margin + 1.0)
        direction = jnp.where(aware, free_dir, direction)
        reach = jnp.where(aware, jnp.minimum(reach, jnp.maximum(free - params.clear_margin, 0.0)), reach)
        return direction, reach

    def _step(self, key, direction, reach, params, down):
        k_len, k_down = jax.random.split(key)
        length = params.step_median * jnp.exp(params.step_sigma * jax.random.normal(k_len))
        length = jnp.minimum(jnp.minimum(length, params.step_max), reach)
        drop = down * (1.0 + 0.5 * jax.random.normal(k_down))
        return length * direction - jnp.array([0.0, 0.0, 1.0]) * drop

    def propose(self, key, obs: Observation, info: EpisodeInfo, params: SurrogateParams):
        k_p, k_s = jax.random.split(key)
        direction, reach = self._perceive(k_p, obs, info, params, 1.0)
        down = params.down_bias * (params.notice_factor if self.safety_notice else 1.0)
        cand = obs.position + self._step(k_s, direction, reach, params, down)
        return cand, _tokens(obs, params, refine=False)

    def refine(self, key, obs, info, params, candidate, round_index):
        del round_index  # the surrogate's refinement model is the same each round
        k_mode, k_p, k_s, k_fresh = jax.random.split(key, 4)
        u = jax.random.uniform(k_mode)
        direction, reach = self._perceive(k_p, obs, info, params, params.refine_noise_scale)
        down = params.down_bias * params.notice_factor  # the notice stays in the conversation history
        corrected = obs.position + self._step(k_s, direction, reach, params, down)
        fresh, _ = self.propose(k_fresh, obs, info, params)
        anchored = params.anchor * candidate + (1 - params.anchor) * fresh
        avoided = _shorten_to_clearance(obs, candidate, params.avoid_margin)
        out = jnp.where(u < params.p_correct, corrected,
                        jnp.where(u < params.p_correct + params.p_avoid, avoided, anchored))
        return out, _tokens(obs, params, refine=True)


_AVOID_OFFSETS = jnp.deg2rad(jnp.array([0.0, 25.0, -25.0, 50.0, -50.0, 75.0, -75.0]))


def free_distance(obs: Observation, directions):
    """Observed free distance (m) along unit world directions (..., 3): the depth of the pixel each falls in,
    in the first view that sees it; `max_depth` (100 m) where no view does (e.g. straight up)."""
    observed, seen, _ = observed_through(obs, obs.position + directions)
    return jnp.min(jnp.where(seen, observed, 100.0), axis=-1)


def _free_direction(obs: Observation, direction, needed):
    """The direction nearest to `direction` (yaw offsets `_AVOID_OFFSETS`, in order) with at least `needed`
    metres free; `direction` itself when none has."""
    dirs = jax.vmap(lambda a: _rotz(direction, a))(_AVOID_OFFSETS)               # (7, 3)
    free = free_distance(obs, dirs)
    ok = free >= needed
    pick = jnp.where(jnp.any(ok), jnp.argmax(ok), 0)
    return dirs[pick], free[pick]


def _shorten_to_clearance(obs: Observation, candidate, margin, samples: int = 16):
    """Cut the segment position -> candidate where it first runs within `margin` of an observed surface."""
    t = jnp.arange(1, samples + 1) / samples
    q = obs.position + t[:, None] * (candidate - obs.position)
    observed, seen, dist = observed_through(obs, q)
    blocked = jnp.any(seen & (observed - dist < margin), axis=-1)               # (S,)
    first = jnp.argmax(blocked)
    keep = jnp.where(jnp.any(blocked), jnp.maximum(first, 0) / samples, 1.0)
    return obs.position + keep * (candidate - obs.position)


@struct.dataclass
class BaselineParams:
    """Step cap shared by the baselines (metres) and the Fixed Action step."""

    step_max: jax.Array = 15.0
    fixed_step: jax.Array = 5.0


class _Baseline:
    """Shared by the baselines: BaselineParams, and no refinement (a refinement round repeats the plan)."""

    jax_native = True

    def default_params(self):
        return BaselineParams()

    def refine(self, key, obs, info, params, candidate, round_index):
        return candidate, jnp.int32(0)


@dataclasses.dataclass(frozen=True)
class RandomProposer(_Baseline):
    """A random waypoint each decision: uniform direction on the sphere, length uniform in (0, step_max]."""

    name: str = "random"

    def propose(self, key, obs, info, params):
        k_d, k_l = jax.random.split(key)
        direction = _unit(jax.random.normal(k_d, (3,)))
        return obs.position + direction * params.step_max * jax.random.uniform(k_l, minval=1e-3), jnp.int32(0)


@dataclasses.dataclass(frozen=True)
class FixedActionProposer(_Baseline):
    """Keywords mapped to fixed manoeuvres: the first decision turns to the instruction's bearing; after that
    the assistant hint picks one of: cruise = `fixed_step` ahead, left / right = turn 90 degrees and step,
    take off / landing = `fixed_step` up / down; no hint = cruise."""

    name: str = "fixed"

    def propose(self, key, obs, info, params):
        hint_dir = _hint_direction(obs.replace(hint=jnp.where(obs.hint == HINT_NONE, HINT_CRUISE, obs.hint)))
        direction = jnp.where(obs.step == 0, obs.bearing, hint_dir)
        return obs.position + params.fixed_step * direction, jnp.int32(0)


@dataclasses.dataclass(frozen=True)
class StraightToGoal(_Baseline):
    """No VLM: fly at the target (privileged) with the same step cap; the bound a VLM must beat."""

    name: str = "straight"

    def propose(self, key, obs, info, params):
        rel = info.target - obs.position
        dist = jnp.linalg.norm(rel)
        return obs.position + _unit(rel) * jnp.minimum(dist, params.step_max), jnp.int32(0)


class ProposerUnavailable(RuntimeError):
    """A host proposer cannot answer at all (e.g. the VLM server went away after its retries). The evaluator
    stops cleanly: finished episodes are kept and `--resume` continues the run."""


class HostProposer(Protocol):
    """A proposer that runs on the host (a VLM server, a replay). One call sees the whole batch.

    `propose_batch(obs, n)` gets `obs` as a dict of NumPy arrays with a leading batch axis B (the fields of
    `Observation`, plus "instruction": list[str], "episode_id": list[str]) and returns candidates (B, n, 3) and
    tokens (B, n). `refine_batch(obs, candidates (B, n, 3), round_index)` returns revised (B, n, 3) and tokens.
    """

    name: str
    jax_native: bool

    def propose_batch(self, obs: dict, n: int) -> tuple[Any, Any]: ...

    def refine_batch(self, obs: dict, candidates, round_index: int) -> tuple[Any, Any]: ...
