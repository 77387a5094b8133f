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
from flax import struct

from ttsjax.evaluation import metrics as M
from ttsjax.policy import perception, pipeline, registry
from ttsjax.sim import assistant, flight
from ttsjax.sim import depth as depth_lib
from ttsjax.sim.quadrotor import ControllerGains
from ttsjax.world.episodes import MAX_DISTRACTORS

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
    perception: str = "range"        # the surrogate's perception mode: "range" or "apparent" (proposers.SurrogateVLM)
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

    def __post_init__(self):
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


def stack_params(params: Sequence[EvalParams]) -> EvalParams:
    """C parameter sets -> one EvalParams whose leaves have a leading configuration axis (C, ...)."""
    if not params:
        raise ValueError("no parameter sets given")
    return jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *params)


def take_params(stacked: EvalParams, index) -> EvalParams:
    """Per-slot parameters: configuration `index` (B,) of a stacked EvalParams -> leaves (B, ...)."""
    return jax.tree.map(lambda x: x[index], stacked)
