"""Navigation metrics (SR, OSR, NE, SPL and named variants) as pure kernels, plus bootstrap aggregation.

Semantics follow the TravelUAV / OpenUAV baseline (see docs/results.md):

- SR: success iff the FIRST stop happens within 20 m (3-D) of the target centre and the episode had no
  collision. A stop within 20 m ends the episode (termination "success_stop"); a stop farther away marks
  the episode "stopped early": it flies on but can no longer succeed.
- OSR: any commanded waypoint within 20 m of the target; a success also counts.
- NE: distance from the final logged position to the last point of the reference path.
- SPL: successes only; L = reference length - 20 m, P = flown length (sum of the segment lengths of the
  logged path), SPL = max(0, L / max(L, P)); 0 when L <= 0.

Metrics are decided from the geometry in the record (stop position, waypoints, path), never from the
`termination` string, which is only reported (the `term_*` fractions) and read by the failure causes.

Failure causes (`primary_cause`, metrics `cause_<name>` in %, summing to 100 % over any group): each episode
gets the first that applies, in this order of precedence:
  "success"      a success (as SR);
  "false_stop"   the first stop was farther than 20 m from the target (the baseline's early end);
  "missed_stop"  an oracle success (a waypoint within 20 m of the target) but the UAV never stopped;
  "collision"    termination "collision";
  "stuck"        termination "stuck" (the baseline's depth-based stuck rules, EvalConfig.stuck);
  "no_progress"  termination "no_progress";
  "max_steps"    everything else (termination "max_steps").
So an episode that passed its target without stopping and later crashed counts as "missed_stop": the cause
is what lost the success first-hand (the detector), not how the flight ended.

Each kernel maps an `EpisodeBatch` (NumPy or JAX arrays, works under `jax.jit`) to
`(value (B,) float, valid (B,) bool)`; `compute_metrics` averages the valid values per group and adds
a percentile bootstrap interval.
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

SUCCESS_RADIUS = 20.0  # metres, 3-D, to the target centre (and the SPL path-length allowance)
# Termination codes (index = the code); new codes are appended, so stored records stay readable.
TERMINATIONS = ("success_stop", "collision", "no_progress", "max_steps", "stuck", "stopped_far")
_FIRST_TERMINATIONS = TERMINATIONS[:4]  # the codes before the baseline rules (their term_* are default metrics)
DIFFICULTIES = ("easy", "hard")


@dataclasses.dataclass(frozen=True)
class EpisodeRecord:
    """What the evaluator hands over for one finished episode (host side, NumPy, metres).

    episode_id, split, difficulty ("easy" | "hard"),
    target (3,): target object centre, reference_path (P, 3), reference_length: float,
    path (T, 3): every logged UAV position, start first (T >= 1),
    waypoints (D, 3): every commanded waypoint, one per decision (D may be 0),
    stop_index: decision index of the first stop, -1 if the UAV never stopped,
    stop_position (3,): position at the first stop (ignored, may be NaN, when stop_index == -1),
    collision: bool, termination: one of TERMINATIONS, tokens: total VLM tokens, decisions: count.
    """

    episode_id: str
    split: str
    difficulty: str
    target: np.ndarray
    reference_path: np.ndarray
    reference_length: float
    path: np.ndarray
    waypoints: np.ndarray
    stop_index: int
    stop_position: np.ndarray
    collision: bool
    termination: str
    tokens: int
    decisions: int

    def __post_init__(self):
        f = lambda name, v: object.__setattr__(self, name, v)  # noqa: E731
        f("target", np.asarray(self.target, np.float64).reshape(3))
        f("reference_path", np.asarray(self.reference_path, np.float64).reshape(-1, 3))
        f("path", np.asarray(self.path, np.float64).reshape(-1, 3))
        f("waypoints", np.asarray(self.waypoints, np.float64).reshape(-1, 3))
        f("stop_position", np.asarray(self.stop_position, np.float64).reshape(3))
        f("reference_length", float(self.reference_length))
        f("stop_index", int(self.stop_index))
        f("collision", bool(self.collision))
        f("tokens", int(self.tokens))
        f("decisions", int(self.decisions))
        self.validate()

    def validate(self) -> None:
        if self.path.shape[0] < 1:
            raise ValueError(f"{self.episode_id}: path needs at least the start position")
        if self.reference_path.shape[0] < 1:
            raise ValueError(f"{self.episode_id}: empty reference_path")
        if self.termination not in TERMINATIONS:
            raise ValueError(f"{self.episode_id}: termination {self.termination!r} not in {TERMINATIONS}")
        if self.difficulty not in DIFFICULTIES:
            raise ValueError(f"{self.episode_id}: difficulty {self.difficulty!r} not in {DIFFICULTIES}")
        if self.stop_index < -1:
            raise ValueError(f"{self.episode_id}: stop_index {self.stop_index} < -1")
        if not np.all(np.isfinite(self.path)) or not np.all(np.isfinite(self.waypoints)):
            raise ValueError(f"{self.episode_id}: non-finite path or waypoints")


@struct.dataclass
class EpisodeBatch:
    """B episodes padded to common lengths, the input of every metric kernel. A pytree (jit-able).

    target (B, 3); path (B, T, 3), padded by repeating the last position; path_count (B,) int valid points;
    waypoints (B, D, 3), padded with zeros; waypoint_mask (B, D) bool; reference_end (B, 3) last point of
    the reference path; reference_length (B,) m; stop_index (B,) int (-1 never stopped);
    stop_position (B, 3) (NaN where never stopped); collision (B,) bool; termination (B,) int index into
    TERMINATIONS; tokens (B,); decisions (B,).
    """

    target: Any
    path: Any
    path_count: Any
    waypoints: Any
    waypoint_mask: Any
    reference_end: Any
    reference_length: Any
    stop_index: Any
    stop_position: Any
    collision: Any
    termination: Any
    tokens: Any
    decisions: Any

    def validate(self) -> None:
        b = self.target.shape[0]
        assert self.target.shape == (b, 3) and self.path.shape[0] == b and self.path.shape[2] == 3
        assert self.waypoints.shape[:1] == (b,) and self.waypoint_mask.shape == self.waypoints.shape[:2]
        assert self.path_count.shape == (b,) and int(np.min(self.path_count)) >= 1


def stack_records(
    records: Sequence[EpisodeRecord], pad_path_to: int | None = None, pad_waypoints_to: int | None = None
) -> EpisodeBatch:
    """Pads and stacks records into an `EpisodeBatch` of NumPy arrays (fixed pads avoid jit recompiles)."""
    if len(records) == 0:
        raise ValueError("stack_records needs at least one record")
    t = max(max(r.path.shape[0] for r in records), pad_path_to or 1)
    d = max(max(r.waypoints.shape[0] for r in records), pad_waypoints_to or 0, 1)
    b = len(records)
    path = np.zeros((b, t, 3))
    waypoints = np.zeros((b, d, 3))
    wmask = np.zeros((b, d), bool)
    for i, r in enumerate(records):
        n = r.path.shape[0]
        path[i, :n] = r.path
        path[i, n:] = r.path[-1]  # zero-length segments: flown length and final position unchanged
        waypoints[i, : r.waypoints.shape[0]] = r.waypoints
        wmask[i, : r.waypoints.shape[0]] = True
    stop_position = np.stack([r.stop_position if r.stop_index >= 0 else np.full(3, np.nan) for r in records])
    return EpisodeBatch(
        target=np.stack([r.target for r in records]),
        path=path,
        path_count=np.array([r.path.shape[0] for r in records], np.int32),
        waypoints=waypoints,
        waypoint_mask=wmask,
        reference_end=np.stack([r.reference_path[-1] for r in records]),
        reference_length=np.array([r.reference_length for r in records]),
        stop_index=np.array([r.stop_index for r in records], np.int32),
        stop_position=stop_position,
        collision=np.array([r.collision for r in records], bool),
        termination=np.array([TERMINATIONS.index(r.termination) for r in records], np.int32),
        tokens=np.array([r.tokens for r in records], np.float64),
        decisions=np.array([r.decisions for r in records], np.float64),
    )


# ---- kernels -------------------------------------------------------------------------------------------

def _xp(x):
    return jnp if isinstance(x, jax.Array) else np


def _norm(xp, v):
    return xp.sqrt(xp.sum(v * v, axis=-1))


def _all(b: EpisodeBatch):
    return _xp(b.target).ones(b.target.shape[0], bool)


def _final_position(b: EpisodeBatch):
    xp = _xp(b.path)
    idx = (b.path_count - 1)[:, None, None]
    return xp.take_along_axis(b.path, xp.broadcast_to(idx, (b.path.shape[0], 1, 3)), axis=1)[:, 0]


def flown_length(b: EpisodeBatch):
    """(B,) sum of segment lengths over the valid part of the path, metres."""
    xp = _xp(b.path)
    seg = _norm(xp, b.path[:, 1:] - b.path[:, :-1])
    valid = xp.arange(1, b.path.shape[1])[None, :] < b.path_count[:, None]
    return xp.sum(xp.where(valid, seg, 0.0), axis=1)


def _stop_distance(b: EpisodeBatch):
    xp = _xp(b.target)
    stopped = b.stop_index >= 0
    d = _norm(xp, xp.where(stopped[:, None], b.stop_position, 0.0) - b.target)
    return d, stopped


def _success(b: EpisodeBatch):
    d, stopped = _stop_distance(b)
    return stopped & (d <= SUCCESS_RADIUS) & ~b.collision


def _spl(b: EpisodeBatch, shortest):
    xp = _xp(b.target)
    p = flown_length(b)
    safe_den = xp.where(xp.maximum(shortest, p) > 0, xp.maximum(shortest, p), 1.0)
    spl = xp.where(shortest > 0, xp.maximum(0.0, shortest / safe_den), 0.0)
    return xp.where(_success(b), spl, 0.0)


def success_rate(b):
    return _success(b).astype(float), _all(b)


def oracle_success_rate(b):
    xp = _xp(b.target)
    near = (_norm(xp, b.waypoints - b.target[:, None]) <= SUCCESS_RADIUS) & b.waypoint_mask
    return (xp.any(near, axis=1) | _success(b)).astype(float), _all(b)


def navigation_error(b):
    return _norm(_xp(b.target), _final_position(b) - b.reference_end), _all(b)


def navigation_error_target(b):
    return _norm(_xp(b.target), _final_position(b) - b.target), _all(b)


def spl(b):
    return _spl(b, b.reference_length - SUCCESS_RADIUS), _all(b)


def spl_shortest(b):
    return _spl(b, _norm(_xp(b.target), b.target - b.path[:, 0])), _all(b)


def collision_rate(b):
    return b.collision.astype(float), _all(b)


def stopped_early_rate(b):
    d, stopped = _stop_distance(b)
    return (stopped & ~(d <= SUCCESS_RADIUS)).astype(float), _all(b)


def stop_distance(b):
    return _stop_distance(b)


def path_length(b):
    return flown_length(b), _all(b)


def tokens_per_episode(b):
    return b.tokens.astype(float), _all(b)


def decisions_per_episode(b):
    return b.decisions.astype(float), _all(b)


def tokens_per_decision(b):
    xp = _xp(b.target)
    valid = b.decisions > 0
    return b.tokens / xp.where(valid, b.decisions, 1.0), valid


CAUSES = ("success", "false_stop", "missed_stop", "collision", "stuck", "no_progress", "max_steps")


def primary_cause(b: EpisodeBatch):
    """(B,) int index into CAUSES: each episode's primary failure cause (see the module docstring)."""
    xp = _xp(b.target)
    d, stopped = _stop_distance(b)
    oracle = xp.any((_norm(xp, b.waypoints - b.target[:, None]) <= SUCCESS_RADIUS) & b.waypoint_mask, axis=1)
    term = lambda name: b.termination == TERMINATIONS.index(name)  # noqa: E731
    rules = [_success(b), stopped & (d > SUCCESS_RADIUS), oracle & ~stopped, term("collision"), term("stuck"),
             term("no_progress")]
    cause = xp.full(b.target.shape[0], len(CAUSES) - 1, xp.int32)
    for k in range(len(rules) - 1, -1, -1):      # the first rule that applies wins
        cause = xp.where(rules[k], k, cause)
    return cause


def _cause_fraction(k: int):
    def kernel(b):
        return (primary_cause(b) == k).astype(float), _all(b)

    kernel.__name__ = f"cause_{CAUSES[k]}"
    kernel.__doc__ = f"Fraction of episodes whose primary cause is {CAUSES[k]!r} (`primary_cause`)."
    return kernel


def _termination_fraction(code: int):
    def kernel(b):
        return (b.termination == code).astype(float), _all(b)

    kernel.__name__ = f"termination_{TERMINATIONS[code]}"
    kernel.__doc__ = f"Fraction of episodes that ended with termination {TERMINATIONS[code]!r}."
    return kernel


MetricFn = Callable[[EpisodeBatch], tuple[Any, Any]]


@dataclasses.dataclass(frozen=True)
class Metric:
    """A named kernel plus how it is reported: `scale` multiplies the mean (100 for percentages)."""

    fn: MetricFn
    unit: str
    scale: float = 1.0

    def __call__(self, batch: EpisodeBatch):
        return self.fn(batch)


METRICS: dict[str, Metric] = {
    "SR": Metric(success_rate, "%", 100.0),
    "OSR": Metric(oracle_success_rate, "%", 100.0),
    "NE": Metric(navigation_error, "m"),
    "SPL": Metric(spl, "%", 100.0),
    "NE_target": Metric(navigation_error_target, "m"),
    "SPL_shortest": Metric(spl_shortest, "%", 100.0),
    "collision": Metric(collision_rate, "%", 100.0),
    "stopped_early": Metric(stopped_early_rate, "%", 100.0),
    "stop_distance": Metric(stop_distance, "m"),
    "path_length": Metric(path_length, "m"),
    "tokens": Metric(tokens_per_episode, "tokens"),
    "decisions": Metric(decisions_per_episode, "decisions"),
    "tokens_per_decision": Metric(tokens_per_decision, "tokens"),
    **{f"term_{t}": Metric(_termination_fraction(i), "%", 100.0) for i, t in enumerate(TERMINATIONS)},
    **{f"cause_{c}": Metric(_cause_fraction(k), "%", 100.0) for k, c in enumerate(CAUSES)},
}

DEFAULT_METRICS = (
    "SR", "OSR", "NE", "SPL", "NE_target", "SPL_shortest", "collision", "stopped_early",
    *(f"term_{t}" for t in _FIRST_TERMINATIONS), "tokens", "decisions",
)
# Reported besides DEFAULT_METRICS when a run uses any baseline rule (`settings.metric_names`): the new
# termination codes and the failure causes.
BASELINE_RULE_METRICS = (
    *(f"term_{t}" for t in TERMINATIONS[len(_FIRST_TERMINATIONS):]), *(f"cause_{c}" for c in CAUSES),
)


def get_metric(name: str) -> Metric:
    try:
        return METRICS[name]
    except KeyError:
        raise KeyError(f"unknown metric {name!r}; valid: {', '.join(sorted(METRICS))}") from None


def per_episode(batch: EpisodeBatch | Sequence[EpisodeRecord], names: Sequence[str] = DEFAULT_METRICS):
    """{name: (value (B,), valid (B,))} for the named kernels; NumPy in, NumPy out (JAX in, JAX out)."""
    if not isinstance(batch, EpisodeBatch):
        batch = stack_records(batch)
    return {n: get_metric(n)(batch) for n in names}


# ---- aggregation ---------------------------------------------------------------------------------------

def _bootstrap(values: np.ndarray, valid: np.ndarray, n_boot: int, rng: np.random.Generator):
    """Percentile 95 % intervals of the masked mean, all metrics sharing the resamples.

    values, valid: (M, n). Returns (M, 2) with NaN where a metric has no valid value."""
    m, n = values.shape
    v = np.where(valid, values, 0.0)
    w = valid.astype(np.float64)
    means = np.empty((m, n_boot))
    chunk = max(1, 4_000_000 // max(1, m * n))
    for lo in range(0, n_boot, chunk):
        idx = rng.integers(0, n, size=(min(chunk, n_boot - lo), n))
        s, c = v[:, idx].sum(-1), w[:, idx].sum(-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            means[:, lo : lo + idx.shape[0]] = s / c
    out = np.full((m, 2), np.nan)
    for k in range(m):
        finite = means[k][np.isfinite(means[k])]
        if finite.size:
            out[k] = np.percentile(finite, [2.5, 97.5])
    return out


def _f(x) -> float | None:
    return None if not np.isfinite(x) else float(x)


def aggregate(
    values: Mapping[str, tuple[np.ndarray, np.ndarray]],
    index: np.ndarray,
    key: str,
    bootstrap: int,
    seed: int,
) -> dict:
    """Mean (scaled), interval and valid count of each metric over the episodes `index` of one group."""
    names = list(values)
    v = np.stack([np.asarray(values[k][0], np.float64)[index] for k in names])
    w = np.stack([np.asarray(values[k][1], bool)[index] for k in names])
    out: dict[str, Any] = {"n": int(index.size)}
    ci = None
    if bootstrap > 0 and index.size > 0:
        ci = _bootstrap(v, w, bootstrap, np.random.default_rng([seed, zlib.crc32(key.encode())]))
    for k, name in enumerate(names):
        scale = get_metric(name).scale
        cnt = int(w[k].sum())
        out[name] = _f(v[k][w[k]].mean() * scale) if cnt else None
        if ci is not None:
            out[f"{name}_ci"] = [_f(ci[k, 0] * scale), _f(ci[k, 1] * scale)]
        out[f"{name}_n"] = cnt
    return out


def compute_metrics(
    records: Sequence[EpisodeRecord],
    names: Sequence[str] = DEFAULT_METRICS,
    by: Sequence[str] = ("split", "difficulty"),
    bootstrap: int = 1000,
    seed: int = 0,
) -> dict:
    """Aggregates per group: "all", then every prefix of `by` ("TS", "TS/easy", ...).

    Returns {group: {"n": episodes, name: mean, f"{name}_ci": [lo, hi], f"{name}_n": valid count}}.
    Percentages for SR/OSR/SPL/rates, metres for NE. Deterministic for a given seed and independent of the
    order of `records` (each group's resamples depend only on the seed and the group's key). None where a
    metric has no valid episode."""
    names = tuple(names)
    for n in names:
        get_metric(n)
    if len(records) == 0:
        return {}
    # a fixed order, so the bootstrap intervals do not depend on the order episodes finished or were written
    records = sorted(records, key=lambda r: (str(r.split), str(r.episode_id)))
    kernels = per_episode(stack_records(records), names)
    values = {k: (np.asarray(v), np.asarray(ok)) for k, (v, ok) in kernels.items()}
    labels = {field: np.array([str(getattr(r, field)) for r in records]) for field in by}
    groups: dict[str, np.ndarray] = {"all": np.arange(len(records))}
    for depth in range(1, len(by) + 1):
        keys = np.array(["/".join(labels[f][i] for f in by[:depth]) for i in range(len(records))])
        for key in sorted(set(keys)):
            groups[key] = np.flatnonzero(keys == key)
    return {key: aggregate(values, idx, key, bootstrap, seed) for key, idx in groups.items()}
