"""Explore -> Refine -> Select for one decision.

Explore: Par independent proposer calls. Refine: each candidate goes through Ser - 1 self-reflective rounds
(Ser = 1: none). Select: the scorer's argmax over the final candidates. Par and Ser are traced integers up to
static maxima (`p_max`, `s_max`), so one compiled program serves every Par <= p_max and Ser <= s_max; calls
beyond Par or Ser are computed but masked out of the selection and the token count.

Random streams (`PipelineConfig.streams`): "crn" (default) gives call i of the Explore round the key
`fold_in(k_explore, i)` and call i of refinement round r `fold_in(fold_in(k_refine, r), i)`, so candidate i's
draws depend on neither Par nor p_max, and round r's on neither Ser nor s_max (common random numbers: Par 3
shares its first candidate with Par 1, Ser 3 its first refinement with Ser 2). "legacy" keeps the derivation
of the results made before it, `split(k_explore, p_max)` and `split(split(k_refine, s_max - 1)[r - 1], p_max)`
(which, with JAX's default partitionable threefry, happens to be prefix-stable too: `split(k, n)[i]` equals
`fold_in(k, i)` there; it is not with `jax_threefry_partitionable=False`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ttsjax.policy import scoring

STREAMS = ("crn", "legacy")     # PipelineConfig.streams / EvalConfig.streams (module docstring)


@struct.dataclass
class ScoreParams:
    """Traced score parameters: weights (3,) = (w_obs, w_tar, w_prog), alpha () metres, roi () fraction."""

    weights: jax.Array = struct.field(default_factory=lambda: jnp.asarray(scoring.DEFAULT_WEIGHTS, jnp.float32))
    alpha: jax.Array = 10.0
    roi: jax.Array = 0.5


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Static pipeline settings (changing them recompiles)."""

    p_max: int = 3
    s_max: int = 2
    safety: str = "paper"
    goal_mode: str = "oracle"
    streams: str = "crn"

    def __post_init__(self):
        if self.p_max < 1 or self.s_max < 1:
            raise ValueError(f"p_max and s_max must be >= 1, got {self.p_max}, {self.s_max}")
        scoring.check_modes(self.safety, self.goal_mode)
        check_streams(self.streams)


def check_streams(streams: str) -> None:
    """ValueError naming the valid values unless `streams` is one of STREAMS."""
    if streams not in STREAMS:
        raise ValueError(f"unknown streams {streams!r}; valid: {STREAMS}")


def call_keys(key, n: int, streams: str):
    """(n, 2) keys of n parallel calls: call i's is `fold_in(key, i)` ("crn"), or `split(key, n)[i]` ("legacy")."""
    if streams == "legacy":
        return jax.random.split(key, n)
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n, dtype=jnp.uint32))


# The stream of the candidate-correlation draws (`explore_keys`): never a call index (p_max is small)
CORRELATION_STREAM = 2**31 - 1


def explore_keys(k_explore, p_max: int, streams: str, proposer_params):
    """(p_max, 2) keys of the Explore calls: `call_keys`, except that where the proposer's parameters have a
    `candidate_correlation` rho (the surrogate's), each call after the first takes the first call's key with
    probability rho (a uniform draw per call from `fold_in(k_explore, CORRELATION_STREAM)`), so it repeats the first
    answer. rho = 0 leaves every key as `call_keys` gives it; call 0, hence the single pass, never depends on rho."""
    keys = call_keys(k_explore, p_max, streams)
    rho = getattr(proposer_params, "candidate_correlation", None)
    if rho is None or p_max == 1:
        return keys
    u = jax.random.uniform(jax.random.fold_in(k_explore, CORRELATION_STREAM), (p_max,))
    copy = (u < rho) & (jnp.arange(p_max) > 0)
    return jnp.where(copy[:, None], keys[0][None], keys)


@struct.dataclass
class DecisionRecord:
    """One decision. candidates (s_max, p_max, 3): round 0 is Explore, round r the r-th refinement (rounds
    at or beyond Ser repeat the last active one); valid (p_max,) the calls within Par; scores: final-round
    ScoreTerms (p_max,); chosen () index; waypoint (3,); tokens () and calls () spent on this decision."""

    candidates: jax.Array
    valid: jax.Array
    scores: scoring.ScoreTerms
    chosen: jax.Array
    waypoint: jax.Array
    tokens: jax.Array
    calls: jax.Array


def explore_refine_select(key, obs, info, goal, proposer, proposer_params, score_params: ScoreParams, par, ser,
                          config: PipelineConfig, geoms=None) -> DecisionRecord:
    """One decision of one episode with a JAX-native proposer (pure; vmap over episodes outside).

    obs: `proposers.Observation`; info: `proposers.EpisodeInfo`; goal (3,) as `config.goal_mode` defines it.
    """
    p_max, s_max = config.p_max, config.s_max
    valid = jnp.arange(p_max) < par
    k_explore, k_refine = jax.random.split(key)
    first, tok0 = jax.vmap(lambda k: proposer.propose(k, obs, info, proposer_params))(
        explore_keys(k_explore, p_max, config.streams, proposer_params))
    tokens = jnp.sum(jnp.where(valid, tok0, 0))

    def round_step(carry, xs):
        cand, tokens = carry
        r, k = xs
        new, tok = jax.vmap(lambda kk, c: proposer.refine(kk, obs, info, proposer_params, c, r))(
            call_keys(k, p_max, config.streams), cand)
        active = r < ser
        cand = jnp.where(active, new, cand)
        tokens = tokens + jnp.sum(jnp.where(valid & active, tok, 0))
        return (cand, tokens), cand

    rounds = jnp.arange(1, s_max)
    if config.streams == "legacy":
        round_keys = jax.random.split(k_refine, max(s_max - 1, 1))[: s_max - 1]
    else:                                   # round r's key from r alone, not from s_max
        round_keys = jax.vmap(lambda r: jax.random.fold_in(k_refine, r))(rounds.astype(jnp.uint32))
    (final, tokens), later = jax.lax.scan(round_step, (first, tokens), (rounds, round_keys))
    candidates = jnp.concatenate([first[None], later], axis=0)
    sel = scoring.select(final, obs.position, goal, obs.depth, valid=valid, weights=score_params.weights,
                         alpha=score_params.alpha, roi=score_params.roi, safety=config.safety,
                         goal_mode=config.goal_mode, cam_pos=obs.cam_pos, cam_mat=obs.cam_mat, fovy=obs.fovy,
                         geoms=geoms)
    calls = par * jnp.minimum(ser, s_max)
    return DecisionRecord(candidates=candidates, valid=valid, scores=sel.scores, chosen=sel.index,
                          waypoint=sel.waypoint, tokens=tokens, calls=calls)


def explore_refine_select_host(proposer, obs_host: dict, obs, goal, score_params: ScoreParams, par: int,
                               ser: int, config: PipelineConfig, select_fn, geoms=None) -> DecisionRecord:
    """One decision for a whole batch with a host proposer: one host call per round sees every episode.

    obs_host: the batch as NumPy (see `proposers.HostProposer`); obs: the same as a batched `Observation` on the
    device; select_fn: a jitted batched `scoring.select` with the config's modes bound (see `make_select`).
    """
    if not (1 <= par <= config.p_max and 1 <= ser <= config.s_max):
        raise ValueError(f"par={par}, ser={ser} exceed the configured maxima ({config.p_max}, {config.s_max})")
    cand, tok = proposer.propose_batch(obs_host, par)
    cand = np.asarray(cand, np.float32)
    rounds, tokens = [cand], np.asarray(tok, np.int64).sum(-1)
    for r in range(1, ser):
        cand, tok = proposer.refine_batch(obs_host, cand, r)
        cand = np.asarray(cand, np.float32)
        rounds.append(cand)
        tokens = tokens + np.asarray(tok, np.int64).sum(-1)
    rounds += [rounds[-1]] * (config.s_max - ser)
    b = cand.shape[0]
    padded = np.full((config.s_max, b, config.p_max, 3), np.nan, np.float32)
    padded[:, :, :par] = np.stack(rounds)
    valid = np.broadcast_to(np.arange(config.p_max) < par, (b, config.p_max))
    sel = select_fn(padded[-1], obs, goal, valid, score_params, geoms)
    return DecisionRecord(candidates=jnp.asarray(np.swapaxes(padded, 0, 1)), valid=jnp.asarray(valid),
                          scores=sel.scores, chosen=sel.index, waypoint=sel.waypoint,
                          tokens=jnp.asarray(tokens, jnp.int32), calls=jnp.full((b,), par * ser, jnp.int32))


def make_select(config: PipelineConfig):
    """A jitted batched select(final (B, P, 3), obs, goal (B, 3), valid (B, P), score_params, geoms)."""

    @jax.jit
    def select_fn(final, obs, goal, valid, score_params, geoms):
        return scoring.select(final, obs.position, goal, obs.depth, valid=valid, weights=score_params.weights,
                              alpha=score_params.alpha, roi=score_params.roi, safety=config.safety,
                              goal_mode=config.goal_mode, cam_pos=obs.cam_pos, cam_mat=obs.cam_mat,
                              fovy=obs.fovy, geoms=geoms)

    return select_fn
