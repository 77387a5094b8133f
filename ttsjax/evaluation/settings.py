"""Evaluator settings: the static config (changing it recompiles), the traced parameters (sweeping them never
recompiles, and they may carry a configuration or batch axis), and the episode-end codes.

`TERMINATIONS[t]` names termination code t; `TERM_RUNNING` (-1) marks an episode still flying. When each one
happens is documented in `ttsjax.evaluation.loop`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ttsjax.evaluation import metrics as M
from ttsjax.policy import perception, pipeline, registry
from ttsjax.sim import assistant, flight
from ttsjax.sim import depth as depth_lib
from ttsjax.sim.detector import DetectorParams
from ttsjax.sim.quadrotor import ControllerGains
from ttsjax.world.episodes import MAX_DISTRACTORS

TERM_RUNNING = -1
# How a run's last episodes are batched once the queue is empty (ttsjax.evaluation.batching): "full" keeps
# batch_size slots to the end (the baseline loop), "shrink" moves them into smaller static batches, "compact"
# too but each episode keeps its place within its flight chunk, which leaves every number as "full" has it.
TAIL_MODES = ("full", "shrink", "compact")
TERMINATIONS = M.TERMINATIONS  # ("success_stop", "collision", "no_progress", "max_steps", "stuck", "stopped_far")
T_SUCCESS, T_COLLISION, T_NO_PROGRESS, T_MAX_STEPS, T_STUCK, T_STOPPED_FAR = range(6)
DETECTORS = ("oracle", "baseline")           # EvalConfig.detector (ttsjax.sim.detector)
# EvalParams (detect_prob, false_stop_prob) defaults per detector. "baseline": a large, fully visible target is
# found with probability 0.9 per decision it is in view (GroundingDINO at box threshold 0.6 misses some clear
# views); a look-alike identical to the target (similarity 1) would be taken for it as readily (0.9, scaled by
# similarity ** sim_power, size and visibility). Reasoned, not fitted (issue 14 fits them). "oracle": the
# legacy values (a visible target recognised with probability 0.6, no false stops).
STOP_DEFAULTS = {"baseline": (0.9, 0.9), "oracle": (0.6, 0.0)}
NO_PROGRESS_RULES = ("window", "monotone")   # EvalConfig.no_progress_rule (ttsjax.evaluation.loop)
# EvalConfig.flight_chunk when unset, per engine: chunks pay where the flight is most of a decision (MJX); rigid
# flights are cheap, and its ended slots skip the rest already (EvalConfig's docstring has the measurements).
DEFAULT_FLIGHT_CHUNK = {"mjx": 32, "rigid": 0}


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Static evaluator settings (changing one recompiles). Traced values live in `EvalParams`.

    The stop detector and the termination rules (what each does: `ttsjax.evaluation.loop`; the baseline's
    rules they model: docs/protocol.md, "Stop detector and termination"). The defaults are the "baseline"
    protocol (`ttsjax.evaluation.protocol`); `EvalConfig(**protocol.PROTOCOLS["legacy"]["config"])` gives the
    rules of ttsjax before 2026-12-15:
      detector: "baseline" (default: GroundingDINO's failure modes: apparent size, visibility, the box-size
        rule, depth at the box centre; `ttsjax.sim.detector`, knobs `EvalParams.detector`) | "oracle" (line of
        sight to the object's centre within stop_range).
      no_progress_rule: "monotone" (default, the baseline's: the last 10 logged distances, the start's
        included, never decrease) | "window" (the distance is not below the one `no_progress_window`
        decisions ago).
      stuck: True (default) | False: the baseline's depth-based stuck rules "close" and "distance" end the
        episode "stuck", counted as a collision.
      stuck_tiny_diff: False (default) | True: also its "tiny diff" rule (needs `stuck`; docs/protocol.md says
        why it is off).
      early_end: True (default) | False: the baseline's early-end rule: a stop farther than 20 m from the
        target ends the episode ("stopped_far") once an oracle success has happened (a waypoint within 20 m).
      perception: "apparent" (default: the surrogate recognises what its views show, `ttsjax.policy.perception`)
        | "range" (anything within 40 m with a clear centre pixel).
    Random streams:
      streams: "crn" (default: common random numbers; an episode's key is `fold_in(PRNGKey(seed),
        episode_stream(episode_id))`, decision t's `fold_in(episode key, t)`, candidate i's and refinement
        round r's by `fold_in` too (`ttsjax.policy.pipeline`), so a draw depends on (seed, episode id, decision,
        round, candidate) only: not on the episode's position in the list, Par, Ser, p_max or s_max) |
        "legacy" (the derivation of results made before it: the episode's position in the list, a chain of
        splits per decision, `split` over the compiled p_max / s_max).
    Physics batching and the tail:
      flight_chunk: slots per chunk of the batch's flights (`Environment.fly_batch`): `lax.map` over chunks,
        one vmap within each, and a chunk whose slots have all ended is not flown, so a run's tail pays only for
        the chunks still live. 0: one vmap over the whole batch. Unset (None): 32 with MJX physics, 0 with
        rigid (since 2026-12-23; 0 for both before, and under the "legacy" protocol). A slot's floats depend on
        the chunk size as they do on the batch size (docs/results.md), never on which other slots have ended.
        MJX, Table-1 size, one session: 67.3 s against 77.8 s at 0, every metric equal; rigid: 41.3 s against
        40.9 s warm, 60.3 s against 44.4 s cold (three more tail sizes to compile), and one episode of 3,005
        decided once more (results/bench/table1_*_2026-12-23_*.json), hence 0 for rigid. A run whose floats
        must equal one made before 2026-12-23 passes flight_chunk=0, tail="full" (its config.json says so).
      tail: how the last episodes are batched once the queue is empty (`ttsjax.evaluation.batching`): "full"
        (batch_size slots to the end, the baseline's loop), "shrink" (smaller static batches; floats move as
        for a batch size change) or "compact" (smaller batches, each episode kept in its lane of its flight
        chunk: the numbers of "full" at the same flight_chunk, bit for bit; needs flight_chunk > 0). Unset
        (None): "compact" when flight_chunk > 0, else "full". With both defaults the MJX loop over 768 `ts`
        episodes at B = 256 (16²) ran at 1.48x the rate of flight_chunk 0, tail "full" in one session
        (results/bench/loop_mjx_{compact32,full0}_2026-12-23.json).
    """

    proposer: str = "surrogate"
    p_max: int = 3
    s_max: int = 2
    safety: str = "paper"
    goal_mode: str = "oracle"
    assistant: str = "L1"
    safety_notice: bool = True
    perception: str = "apparent"     # the surrogate's perception mode: "apparent" or "range" (proposers.SurrogateVLM)
    depth_backend: str = "jax"
    resolution: int = 16
    engine: str = "mjx"
    decision_time: float = 5.0
    max_decisions: int = 200
    batch_size: int = 64
    no_progress_window: int = 10
    stop_range: float = 18.0
    max_distractors: int = MAX_DISTRACTORS
    geom_bucket: int = 256
    path_bucket: int = 64
    tail: str | None = None          # None: "compact" when flight_chunk > 0, else "full" (__post_init__)
    detector: str = "baseline"
    no_progress_rule: str = "monotone"
    stuck: bool = True
    stuck_tiny_diff: bool = False
    early_end: bool = True
    streams: str = "crn"
    flight_chunk: int | None = None  # None: 32 with engine "mjx", 0 with "rigid" (__post_init__)

    def __post_init__(self):
        if self.flight_chunk is None:
            object.__setattr__(self, "flight_chunk", DEFAULT_FLIGHT_CHUNK.get(self.engine, 0))
        if isinstance(self.flight_chunk, bool) or not isinstance(self.flight_chunk, (int, np.integer)) \
                or self.flight_chunk < 0:
            raise ValueError(f"flight_chunk must be an integer >= 0 (0: one vmap over the batch), "
                             f"got {self.flight_chunk!r}")
        object.__setattr__(self, "flight_chunk", int(self.flight_chunk))   # a NumPy integer recorded as int
        if self.tail is None:
            object.__setattr__(self, "tail", "compact" if self.flight_chunk else "full")
        if self.assistant not in assistant.LEVELS:
            raise ValueError(f"unknown assistant level {self.assistant!r}; valid: {assistant.LEVELS}")
        if self.depth_backend not in depth_lib.BACKENDS:
            raise ValueError(f"unknown depth backend {self.depth_backend!r}; valid: {depth_lib.BACKENDS}")
        if self.engine not in flight.ENGINES:
            raise ValueError(f"unknown flight engine {self.engine!r}; valid: {flight.ENGINES}")
        perception.check_perception(self.perception)
        if self.proposer not in registry.PROPOSERS:
            raise ValueError(f"unknown proposer {self.proposer!r}; valid: {sorted(registry.PROPOSERS)}")
        if not (1 <= self.resolution <= 256):
            raise ValueError(f"resolution must be in 1..256, got {self.resolution}")
        if self.tail not in TAIL_MODES:
            raise ValueError(f"unknown tail mode {self.tail!r}; valid: {TAIL_MODES}")
        if self.tail == "compact" and self.flight_chunk == 0:
            raise ValueError("tail 'compact' needs flight_chunk > 0 (unset, it is 0 with rigid physics): it moves "
                             "episodes between flight chunks (with one vmap over the batch, moving an episode "
                             "changes its floats; use tail 'shrink')")
        if self.max_decisions < 1 or self.batch_size < 1:
            raise ValueError("max_decisions and batch_size must be >= 1")
        if self.detector not in DETECTORS:
            raise ValueError(f"unknown detector {self.detector!r}; valid: {DETECTORS}")
        if self.no_progress_rule not in NO_PROGRESS_RULES:
            raise ValueError(f"unknown no_progress_rule {self.no_progress_rule!r}; valid: {NO_PROGRESS_RULES}")
        for name in ("stuck", "stuck_tiny_diff", "early_end"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if self.stuck_tiny_diff and not self.stuck:
            raise ValueError("stuck_tiny_diff=True needs stuck=True (it is one of the stuck rules)")
        pipeline.PipelineConfig(self.p_max, self.s_max, self.safety, self.goal_mode, self.streams)

    @property
    def baseline_rules(self) -> bool:
        """Whether any of the baseline's detector / termination options is on (then the results also report
        the new termination codes and the failure causes: `metric_names`)."""
        return (self.detector != "oracle" or self.no_progress_rule != "window" or self.stuck
                or self.early_end)


@struct.dataclass
class EvalParams:
    """Traced evaluator parameters: sweeping them never recompiles. detect_prob: probability that a
    detectable target is recognised per decision (the "baseline" detector's peak probability); false_stop_prob:
    the same for a seen look-alike distractor (the baseline detector scales it by similarity ** sim_power);
    detector: the "baseline" detector's knobs (`DetectorParams`, defaults reasoned, not fitted; unused by
    the "oracle" detector)."""

    par: jax.Array
    ser: jax.Array
    score: pipeline.ScoreParams
    proposer: Any
    gains: ControllerGains
    max_speed: jax.Array = 2.0
    false_stop_prob: jax.Array = 0.0
    detect_prob: jax.Array = 0.6
    detector: DetectorParams = DetectorParams()


def metric_names(config: EvalConfig) -> tuple[str, ...]:
    """The metrics a run of `config` reports: `metrics.DEFAULT_METRICS`, plus the new termination codes and the
    failure causes (`metrics.BASELINE_RULE_METRICS`) when any baseline rule is on (a default run's
    metrics.json stays as it was)."""
    return M.DEFAULT_METRICS + (M.BASELINE_RULE_METRICS if config.baseline_rules else ())


# The configuration axis of the stacked parameters is padded to a bucket (`config_bucket`), so runs of 1 to 8
# parameter sets, then of 9 to 16, ..., share one compiled step (a calibration's generations and its final
# candidates, a sweep's groups, a single run).
CONFIG_BUCKET_MIN = 8


def config_bucket(n: int) -> int:
    """The padded size of a configuration axis of n >= 1 sets: the next power of two, at least CONFIG_BUCKET_MIN."""
    return max(CONFIG_BUCKET_MIN, 1 << (int(n) - 1).bit_length())


def stack_params(params: Sequence[EvalParams], pad: bool = False) -> EvalParams:
    """C parameter sets -> one EvalParams whose leaves have a leading configuration axis (C, ...). Every leaf
    is strongly typed (its canonical dtype, weak type dropped): a parameter set by hand (`jnp.float32(3.0)`)
    and the default one (a weak-typed Python float) then share one compiled step instead of compiling it
    once per weak-type pattern (measured: 4 step compiles of ~10 s in one sweep test before, 2 after).
    pad: the axis holds `config_bucket(C)` sets, the last one repeated (indices 0..C-1 are the given sets; a
    slot only ever takes one of those, so no number changes)."""
    if not params:
        raise ValueError("no parameter sets given")
    params = list(params)
    if pad:
        params += [params[-1]] * (config_bucket(len(params)) - len(params))
    return jax.tree.map(lambda *a: jnp.asarray(np.stack([np.asarray(jnp.asarray(x)) for x in a])), *params)


def take_params(stacked: EvalParams, index) -> EvalParams:
    """Per-slot parameters: configuration `index` (B,) of a stacked EvalParams -> leaves (B, ...)."""
    return jax.tree.map(lambda x: x[index], stacked)
