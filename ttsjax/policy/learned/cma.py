"""The CMA policy (flax linen): cross-modal attention over depth views and the instruction, a mixture of
Gaussians over the 3-D body-frame waypoint (x forward, y left, z up; metres).

Inputs of one sample (the network is written for a batch; `apply_one` adds the batch axis):
  depth (5, H, W) metres            -> log-depth image per view -> a small shared CNN -> one token per view,
                                       plus a learned view embedding (front, left, right, rear, down);
  instruction (L,) int32 ids        -> embedding + positions + a CLS token, `text_layers` masked
                                       self-attention blocks (padding id 0 masked);
  cross-modal attention             -> view tokens attend to the text, text tokens attend to the views;
  pose features                     -> hint one-hot (6), the instruction's bearing in the body frame (3),
                                       altitude / 50, and the candidate under review in the body frame / 10
                                       with a refine flag (both 0 in a first proposal);
  head                              -> K mixture logits, K means (metres), K diagonal log-scales.
`mode` = 0 propose, 1 refine: the same network, conditioned on the candidate, predicts the expert waypoint,
so refinement corrects a perturbed plan.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from ttsjax.sim.assistant import HINTS

N_HINTS = len(HINTS)  # the one-hot width of the assistant's hint
LOG_SCALE_MIN, LOG_SCALE_MAX = math.log(0.05), math.log(20.0)


@dataclasses.dataclass(frozen=True)
class CMAConfig:
    vocab_size: int = 77
    max_tokens: int = 64
    n_views: int = 5
    resolution: int = 16
    dim: int = 64
    heads: int = 4
    text_layers: int = 1
    cnn_channels: tuple = (16, 32, 64)
    hidden: int = 128
    components: int = 4
    mean_scale: float = 8.0       # metres: the head's raw means are multiplied by this

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["cnn_channels"] = list(self.cnn_channels)
        return d

    @staticmethod
    def from_dict(d: dict) -> "CMAConfig":
        d = dict(d)
        d["cnn_channels"] = tuple(d["cnn_channels"])
        return CMAConfig(**d)


class _Block(nn.Module):
    """Pre-norm attention block: x attends to kv (self-attention when kv is None), then an MLP."""

    dim: int
    heads: int

    @nn.compact
    def __call__(self, x, kv=None, mask=None):
        h = nn.LayerNorm()(x)
        src = h if kv is None else nn.LayerNorm()(kv)
        h = nn.MultiHeadDotProductAttention(num_heads=self.heads, qkv_features=self.dim)(h, src, mask=mask)
        x = x + h
        h = nn.LayerNorm()(x)
        h = nn.Dense(2 * self.dim)(h)
        h = nn.Dense(self.dim)(nn.gelu(h))
        return x + h


class CMAPolicy(nn.Module):
    cfg: CMAConfig

    @nn.compact
    def __call__(self, depth, instruction, hint, bearing_body, altitude, candidate_body, mode):
        """Batch: depth (B, V, H, W) m; instruction (B, L) int; hint (B,) int; bearing_body (B, 3);
        altitude (B,) m; candidate_body (B, 3) m; mode (B,) 0/1. Returns (logits (B, K), means (B, K, 3) m,
        log_scales (B, K, 3))."""
        c = self.cfg
        b, v = depth.shape[:2]
        # views: log depth in [0, 1], shared CNN, view embedding
        x = jnp.log1p(jnp.clip(depth.astype(jnp.float32), 0.0, 100.0)) / math.log(101.0)
        x = x.reshape(b * v, depth.shape[2], depth.shape[3], 1)
        for ch in c.cnn_channels:
            x = nn.relu(nn.Conv(ch, (3, 3), strides=(2, 2))(x))
        x = nn.Dense(c.dim)(x.reshape(b * v, -1)).reshape(b, v, c.dim)
        views = x + self.param("view_embed", nn.initializers.normal(0.02), (c.n_views, c.dim))[None, :v]
        # text: embedding + positions + CLS, masked self-attention
        ids = instruction.astype(jnp.int32)
        t = nn.Embed(c.vocab_size, c.dim)(ids)
        t = t + self.param("pos_embed", nn.initializers.normal(0.02), (c.max_tokens, c.dim))[None, : ids.shape[1]]
        cls = jnp.broadcast_to(self.param("cls", nn.initializers.normal(0.02), (1, 1, c.dim)), (b, 1, c.dim))
        t = jnp.concatenate([cls, t], axis=1)
        valid = jnp.concatenate([jnp.ones((b, 1), bool), ids > 0], axis=1)            # (B, 1+L)
        self_mask = valid[:, None, None, :] & valid[:, None, :, None]
        for _ in range(c.text_layers):
            t = _Block(c.dim, c.heads)(t, mask=self_mask)
        # cross-modal attention: views <- text, text <- views
        v2t = _Block(c.dim, c.heads)(views, kv=t, mask=jnp.broadcast_to(valid[:, None, None, :], (b, 1, v, t.shape[1])))
        t2v = _Block(c.dim, c.heads)(t, kv=views)
        w = valid.astype(jnp.float32)[..., None]
        text_pool = jnp.sum(t2v * w, 1) / jnp.sum(w, 1)
        view_pool = jnp.mean(v2t, 1)
        # pose features
        pose = jnp.concatenate([jax.nn.one_hot(hint, N_HINTS), bearing_body, (altitude / 50.0)[:, None],
                                candidate_body / 10.0, mode.astype(jnp.float32)[:, None]], -1)
        p = nn.gelu(nn.Dense(c.dim)(pose))
        h = jnp.concatenate([p, view_pool, text_pool, v2t.reshape(b, -1)], -1)
        h = nn.gelu(nn.Dense(c.hidden)(h))
        h = nn.gelu(nn.Dense(c.hidden)(h)) + h
        k = c.components
        logits = nn.Dense(k)(h)
        means = nn.Dense(3 * k)(h).reshape(b, k, 3) * c.mean_scale
        log_scales = nn.Dense(3 * k, bias_init=nn.initializers.constant(0.5))(h).reshape(b, k, 3)
        log_scales = jnp.clip(log_scales, LOG_SCALE_MIN, LOG_SCALE_MAX)
        return logits, means, log_scales


def init_params(cfg: CMAConfig, key):
    b = 2
    dummy = (jnp.zeros((b, cfg.n_views, cfg.resolution, cfg.resolution)), jnp.zeros((b, cfg.max_tokens), jnp.int32),
             jnp.zeros((b,), jnp.int32), jnp.zeros((b, 3)), jnp.zeros((b,)), jnp.zeros((b, 3)), jnp.zeros((b,)))
    return CMAPolicy(cfg).init(key, *dummy)["params"]


def count_params(params) -> int:
    return int(sum(x.size for x in jax.tree.leaves(params)))


def mixture_nll(logits, means, log_scales, target):
    """Per-sample negative log-likelihood (nats) of target (B, 3) under the diagonal Gaussian mixture."""
    z = (target[:, None, :] - means) * jnp.exp(-log_scales)
    comp = -0.5 * jnp.sum(z * z, -1) - jnp.sum(log_scales, -1) - 1.5 * math.log(2 * math.pi)   # (B, K)
    return -jax.nn.logsumexp(jax.nn.log_softmax(logits, -1) + comp, -1)


def greedy(logits, means, log_scales):
    """The mean of the most probable component (B, 3)."""
    k = jnp.argmax(logits, -1)
    return jnp.take_along_axis(means, k[:, None, None], 1)[:, 0]


def sample(key, logits, means, log_scales, temperature=1.0):
    """One draw per sample (B, 3); `temperature` scales the component scales (1 = the model's)."""
    k_c, k_n = jax.random.split(key)
    k = jax.random.categorical(k_c, logits, -1)
    mu = jnp.take_along_axis(means, k[:, None, None], 1)[:, 0]
    sd = jnp.exp(jnp.take_along_axis(log_scales, k[:, None, None], 1)[:, 0])
    return mu + temperature * sd * jax.random.normal(k_n, mu.shape)


def apply_one(cfg: CMAConfig, params, depth, instruction, hint, bearing_body, altitude, candidate_body, mode):
    """One unbatched sample -> (logits (K,), means (K, 3), log_scales (K, 3))."""
    out = CMAPolicy(cfg).apply({"params": params}, depth[None], instruction[None], jnp.asarray(hint)[None],
                               bearing_body[None], jnp.asarray(altitude)[None], candidate_body[None],
                               jnp.asarray(mode)[None])
    return jax.tree.map(lambda a: a[0], out)
