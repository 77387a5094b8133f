"""`CMAProposer`: the trained CMA policy as a JAX-native proposer, so Explore-Refine-Select can scale it.

    CMAProposer(checkpoint_dir=None, greedy=False, temperature=1.0, step_max=15.0)

`default_params()` loads the checkpoint: the proposer's params pytree IS the network's params (traced
through jit, so a different checkpoint of the same architecture never recompiles). `propose` samples the
mixture (greedy: the mean of its most probable component), caps the step at `step_max` metres and turns the
body-frame waypoint (x forward, y left, z up) into a world waypoint. `refine` runs the same network in refine
mode, conditioned on the candidate under review; round_index is not used. Tokens are 0 (no language model).
Depth views at a resolution that is a multiple of the trained one are mean-pooled down to it.
A missing checkpoint raises `CheckpointMissing` naming the folder and `python experiments/train_cma.py`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import jax.numpy as jnp

from ttsjax.policy.learned import cma
from ttsjax.policy.learned import train as train_lib
from ttsjax.sim.frames import body_to_world, world_to_body


@functools.lru_cache(maxsize=4)
def _load(directory: str):
    return train_lib.load_checkpoint(directory)


def _resolve(checkpoint_dir) -> str:
    return str(Path(checkpoint_dir or train_lib.DEFAULT_CHECKPOINT_DIR).resolve())


@dataclasses.dataclass(frozen=True)
class CMAProposer:
    checkpoint_dir: str | None = None
    greedy: bool = False
    temperature: float = 1.0
    step_max: float = 15.0
    name: str = "cma"
    jax_native: bool = True
    model: cma.CMAConfig = dataclasses.field(default=None, compare=False, repr=False)

    def __post_init__(self):
        directory = Path(_resolve(self.checkpoint_dir))
        mfile = directory / "model.json"
        if not (mfile.exists() and (directory / "params.msgpack").exists()):
            raise train_lib.CheckpointMissing(
                f"CMA checkpoint not found at {directory} (needs params.msgpack and model.json); "
                f"build it with `{train_lib.BUILD_COMMAND}`")
        object.__setattr__(self, "model", cma.CMAConfig.from_dict(json.loads(mfile.read_text())["model"]))

    def default_params(self):
        return _load(_resolve(self.checkpoint_dir))[1]

    # ---- pieces
    def _depth(self, depth):
        r = self.model.resolution
        k, h, w = depth.shape
        if (h, w) == (r, r):
            return depth
        if h % r or w % r:
            raise ValueError(f"CMA policy trained on {r}x{r} depth; got {h}x{w} (use a multiple of {r})")
        return depth.reshape(k, r, h // r, r, w // r).mean(axis=(2, 4))

    def _mixture(self, obs, params, candidate_body, mode):
        instr = obs.instruction
        if instr is None:
            instr = jnp.zeros((self.model.max_tokens,), jnp.int32)
        return cma.apply_one(self.model, params, self._depth(obs.depth), instr, obs.hint,
                             world_to_body(obs.bearing, obs.yaw), obs.position[2], candidate_body, mode)

    def _decode(self, key, obs, mix):
        logits, means, ls = (a[None] for a in mix)
        body = (cma.greedy(logits, means, ls) if self.greedy
                else cma.sample(key, logits, means, ls, self.temperature))[0]
        n = jnp.linalg.norm(body)
        body = body * jnp.minimum(1.0, self.step_max / jnp.maximum(n, 1e-6))
        return obs.position + body_to_world(body, obs.yaw)

    # ---- proposer interface
    def propose(self, key, obs, info, params):
        mix = self._mixture(obs, params, jnp.zeros(3, jnp.float32), 0)
        return self._decode(key, obs, mix), jnp.int32(0)

    def refine(self, key, obs, info, params, candidate, round_index):
        del round_index
        cand_body = world_to_body(candidate - obs.position, obs.yaw)
        cand_body = jnp.where(jnp.all(jnp.isfinite(cand_body)), cand_body, 0.0)
        mix = self._mixture(obs, params, cand_body, 1)
        return self._decode(key, obs, mix), jnp.int32(0)
