"""Answers to the real VLM client's requests that the surrogate with given (hidden) knobs would give: the
known-answer data for `ttsjax calibrate --from-record` (docs/record_fit.md, "Checking the recipe").

Design. A request carries the prompt (instruction, position to 0.01 m, heading to 0.1 degree, decision step,
hint, the last positions) and the views as images, but not the facts the surrogate reads (true target and
distractor positions, the depth views as numbers). So the replier is given the run's episodes, identifies the
episode of each request, and rebuilds the surrogate's state there (`states.DecisionStates`: the depth views at
the prompt's pose by the JAX caster at the run's resolution, the episode's `EpisodeInfo`):
  - the episode: at step 0 by instruction and start position (each must match one episode); at a later step by
    its last previous position, which this replier saw as the position of the episode's previous request;
  - a first-pass request (n choices) is answered by `SurrogateVLM.propose` with key
    fold_in(PRNGKey(request seed), choice index); a refinement by `SurrogateVLM.refine` of the quoted plan;
  - the answer is the body-frame waypoint (x forward, y right, z up) as JSON, 3 decimals.
The replies go back through a real HTTP server (tests/vlm_server.py, `ScriptedServer(reply=replier.reply)`),
the real client, its parser and its record. The surrogate's draws are keyed by the request's seed, not by the
evaluator's streams, so a run against this server differs draw by draw from an in-process surrogate run with
the same knobs, but not in distribution.
"""

from __future__ import annotations

import json
import threading

import jax
import numpy as np

from ttsjax.calibrate.states import DecisionStates, PromptError, read_prompt
from ttsjax.policy import proposers
from ttsjax.sim import frames


class SurrogateReplier:
    """`reply(body, choice_index) -> content` for `ScriptedServer`: the surrogate's answer (see the module).

    episodes: the run's episodes; params: the hidden `SurrogateParams`; resolution, max_distractors,
    assistant_level: the run's settings (its depth views, distractor slots and hint)."""

    def __init__(self, episodes, params: proposers.SurrogateParams, *, resolution: int = 16,
                 max_distractors: int | None = None, assistant_level: str = "L1"):
        self.states = DecisionStates(episodes, resolution, max_distractors, assistant_level)
        self.params = params
        self._by_text: dict[str, list] = {}
        for e in episodes:
            self._by_text.setdefault(e.instruction.strip(), []).append(e)
        self._seen: dict[str, str] = {}        # position as printed -> episode id
        self._lock = threading.Lock()
        self._fns = {}
        self.answered = 0

    def _surrogate(self, notice: bool):
        if notice not in self._fns:
            s = proposers.SurrogateVLM(safety_notice=notice, perception="apparent")
            self._fns[notice] = (jax.jit(s.propose), jax.jit(lambda k, o, i, p, c: s.refine(k, o, i, p, c, 1)))
        return self._fns[notice]

    def episode_of(self, prompt: dict) -> str:
        if prompt["step"] == 0:
            ids = [e.episode_id for e in self._by_text.get(prompt["instruction"], [])
                   if np.max(np.abs(np.asarray(e.start_pos) - prompt["position"])) < 0.011]
            if len(ids) != 1:
                raise PromptError(f"{len(ids)} episodes start at {_fmt(prompt['position'])} with this instruction")
            return ids[0]
        if not prompt["history"]:
            raise PromptError(f"step {prompt['step']} without previous positions")
        key = _fmt(prompt["history"][-1])
        with self._lock:
            if key not in self._seen:
                raise PromptError(f"no earlier request at {key}")
            return self._seen[key]

    def reply(self, body: dict, index: int) -> str:
        prompt = read_prompt(body["messages"])
        eid = self.episode_of(prompt)
        with self._lock:
            self._seen[_fmt(prompt["position"])] = eid
        obs = self.states.observation(eid, prompt["position"], prompt["yaw"], prompt["step"], prompt["hint"])
        info = self.states.info(eid)
        key = jax.random.fold_in(jax.random.PRNGKey(int(body.get("seed", 0)) % (2 ** 31)), index)
        propose, refine = self._surrogate(prompt["safety_notice"])
        if "plan" in prompt:
            plan = frames.instruction_to_world(prompt["plan"], prompt["position"], prompt["yaw"])
            world, _ = refine(key, obs, info, self.params, np.asarray(plan, np.float32))
        else:
            world, _ = propose(key, obs, info, self.params)
        body_xyz = frames.world_to_instruction(np.asarray(world, np.float64), prompt["position"], prompt["yaw"])
        with self._lock:
            self.answered += 1
        return json.dumps({k: round(float(v), 3) for k, v in zip("xyz", body_xyz, strict=True)})


def _fmt(p) -> str:
    return "({:.2f}, {:.2f}, {:.2f})".format(*(float(v) for v in p))
