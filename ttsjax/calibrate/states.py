"""The surrogate's view of a recorded decision, rebuilt from the world: what `ttsjax calibrate --from-record`
and the loopback surrogate server share.

A record holds what a VLM was asked (pose, step, hint, history, images as hashes), not the episode facts behind
it. Both the record fit and the surrogate server rebuild them from the episode and its map: the depth views at
the pose (the JAX caster, the run's resolution: exactly what the run observed up to the prompt's 0.01 m / 0.1
degree rounding), the observation the surrogate reads (`proposers.Observation`) and the privileged facts
(`proposers.EpisodeInfo`: target and distractor positions, sample points, sizes, similarity).
"""

from __future__ import annotations

import math
import re

import jax
import jax.numpy as jnp
import numpy as np

from ttsjax.evaluation.env import bucket_size, episode_arrays
from ttsjax.evaluation.settings import EvalConfig
from ttsjax.policy import proposers
from ttsjax.sim import assistant
from ttsjax.sim import depth as depth_lib
from ttsjax.world import maps

_POSITION = re.compile(r"Current position \(world frame, metres\): x=(\S+), y=(\S+), z=(\S+) \(altitude .*\)\. "
                       r"Heading: (\S+) degrees\.")
_STEP = re.compile(r"^Decision step: (\d+)\.$", re.M)
_HINT = re.compile(r"^Assistant hint: (.+)\.$", re.M)
_HISTORY = re.compile(r"^Previous positions \(oldest first\): (.+)\.$", re.M)
_TRIPLE = re.compile(r"\(([-\d.]+), ([-\d.]+), ([-\d.]+)\)")


class PromptError(ValueError):
    """A request whose first-pass text is not the ttsjax prompt (`ttsjax.policy.vlm.prompts.first_messages`)."""


def read_prompt(messages: list) -> dict:
    """What the first-pass user text of `messages` states: instruction, position (3,), yaw (rad, from the
    heading), step, hint (a `assistant.HINTS` name), history [(3,), ...], safety_notice; for a refinement
    request also `plan` (3,) the body-frame plan under review (x forward, y right, z up, metres)."""
    user = next((m for m in messages if m.get("role") == "user"), None)
    content = user.get("content") if user else None
    text = content if isinstance(content, str) else next(
        (p.get("text") for p in content or [] if isinstance(p, dict) and p.get("type") == "text"), None)
    m = _POSITION.search(text or "")
    step = _STEP.search(text or "")
    if m is None or step is None:
        raise PromptError("the request has no ttsjax first-pass text (position, heading, step)")
    hint = _HINT.search(text)
    hist = _HISTORY.search(text)
    out = {"instruction": text[:m.start()].strip(), "position": np.array([float(v) for v in m.groups()[:3]]),
           "yaw": math.radians(float(m.group(4))), "step": int(step.group(1)),
           "hint": hint.group(1) if hint else "none",
           "history": [np.array([float(v) for v in t]) for t in _TRIPLE.findall(hist.group(1))] if hist else [],
           "safety_notice": "Safety notice:" in text}
    if out["hint"] not in assistant.HINTS:
        raise PromptError(f"unknown hint {out['hint']!r}")
    if len(messages) >= 4 and messages[-2].get("role") == "assistant":
        import json
        plan = json.loads(messages[-2]["content"])
        out["plan"] = np.array([float(plan["x"]), float(plan["y"]), float(plan["z"])])
    return out


class DecisionStates:
    """Rebuilds the surrogate's `Observation` and `EpisodeInfo` at any pose of the given episodes.

    `resolution`: the depth views' size (the run's `--resolution`); `max_distractors`, `assistant`: the run's
    (its `eval` config). One compiled depth program serves every episode (geoms padded to one bucket)."""

    def __init__(self, episodes, resolution: int = 16, max_distractors: int | None = None, assistant_level="L1"):
        kw = {} if max_distractors is None else {"max_distractors": int(max_distractors)}
        self.config = EvalConfig(resolution=int(resolution), assistant=assistant_level, **kw)
        self.episodes = {e.episode_id: e for e in episodes}
        n_geoms = max(len(maps.episode_map(e).geoms) + len(e.object_geoms()) for e in episodes)
        self.pad = bucket_size(n_geoms, self.config.geom_bucket)
        self._arrays: dict = {}
        self._depth = jax.jit(depth_lib.make_depth_fn("jax", self.config.resolution))
        self._frames = jax.jit(depth_lib.camera_frames)

    def arrays(self, episode_id: str):
        if episode_id not in self._arrays:
            self._arrays[episode_id] = episode_arrays(self.episodes[episode_id], 0, self.config, self.pad)
        return self._arrays[episode_id]

    def info(self, episode_id: str) -> proposers.EpisodeInfo:
        ep = self.arrays(episode_id)
        return proposers.EpisodeInfo(target=ep.target, distractors=ep.distractors,
                                     distractor_valid=ep.distractor_valid, map_unseen=ep.map_unseen,
                                     **{f: getattr(ep, f) for f in proposers.APPARENT_FIELDS})

    def observation(self, episode_id: str, position, yaw: float, step: int, hint: str) -> proposers.Observation:
        ep = self.arrays(episode_id)
        pos = jnp.asarray(np.asarray(position, np.float32))
        yaw = jnp.float32(yaw)
        depth = self._depth(ep.geoms, pos, yaw)
        cam_pos, cam_mat = self._frames(pos, yaw)
        return proposers.Observation(position=pos, yaw=yaw, depth=depth, cam_pos=cam_pos, cam_mat=cam_mat,
                                     fovy=jnp.float32(90.0), step=jnp.int32(step),
                                     hint=jnp.int32(assistant.HINTS.index(hint)), bearing=ep.bearing,
                                     instruction=ep.instruction)
