"""Host proposers backed by a real VLM: `OpenAIProposer` (an OpenAI-compatible server, optionally recording)
and `ReplayProposer` (answers from a record, no server). Both implement `ttsjax.policy.proposers.HostProposer`.

One decision for a batch of B episodes: `propose_batch(obs, n)` sends one logical call per episode asking for
n replies (one HTTP request with `n`, or n seeded requests where the server lacks `n`); each of the Ser - 1
`refine_batch` rounds sends one call per candidate (its own conversation: the first prompt, the plan under
review, the self-reflective prompt). All calls of a round go out together, `max_concurrency` at a time.
Replies are waypoints in the instruction frame (x forward, y right, z up, metres;
`ttsjax.sim.frames.instruction_to_world`); unusable replies are counted per reason (`stats()["parse"]`) and
replaced by hover (the current position) in the first pass and by the plan under review in refinement. Slots
with episode_id "" (no episode) are skipped.

Images (`image_source`): "rgb" renders the five views with MuJoCo's renderer (`ttsjax.sim.render`, needs GL);
"depth" sends the observation's depth views as grayscale PNGs (near = bright, log scale), which needs no GL;
"auto" picks "rgb" when a GL backend works, else "depth". Seeds are derived from (seed, episode id, step,
round, candidate), so a rerun sends identical requests.
"""

from __future__ import annotations

import atexit
import hashlib
import warnings
import weakref
from pathlib import Path

import numpy as np

from ttsjax.policy.vlm import parse, prompts, store, tally
from ttsjax.policy.vlm.client import Call, ChatClient, Completion
from ttsjax.sim import frames, render
from ttsjax.sim.assistant import HINTS
from ttsjax.world import episodes as episodes_lib

IMAGE_SOURCES = ("auto", "rgb", "depth")


def _resolve_image_source(source: str) -> str:
    if source not in IMAGE_SOURCES:
        raise ValueError(f"image_source {source!r}; valid: {list(IMAGE_SOURCES)}")
    if source == "auto":
        return "rgb" if render.available()[0] else "depth"
    if source == "rgb":
        ok, why = render.available()
        if not ok:
            raise render.RenderUnavailable(why)
    return source


class _VLMProposer:
    """Shared prompt building, parsing and fallbacks; subclasses answer calls (`_answer`)."""

    jax_native = False

    def __init__(self, model: str, params: dict, image_source: str = "auto", image_size: int = 256,
                 safety_notice: bool = True, history: int = 4, seed: int = 0, cap: float = parse.CAP,
                 episodes=None, name: str = "vlm"):
        self.name, self.model, self.params = name, model, dict(params)
        self.image_source = image_source if image_source == "none" else _resolve_image_source(image_source)
        self.image_size, self.safety_notice, self.history, self.seed, self.cap = (
            int(image_size), bool(safety_notice), int(history), int(seed), float(cap))
        self.counters = parse.Counters()
        self.calls_answered = 0  # logical calls answered in this session (0: it changed nothing)
        self._episodes = {e.episode_id: e for e in (episodes or [])}
        self._loaded_splits: set[str] = set()
        self._positions: dict[str, dict[int, np.ndarray]] = {}
        self._first: dict[tuple, list] = {}
        self._renderer = None
        ref = weakref.ref(self)
        atexit.register(lambda: ref() and ref().close())  # GL contexts must close before interpreter teardown

    def settings(self) -> dict:
        """What a replay needs to rebuild the same requests (the record's header)."""
        return {"model": self.model, "params": self.params, "image_source": self.image_source,
                "image_size": self.image_size, "safety_notice": self.safety_notice, "history": self.history,
                "seed": self.seed, "cap": self.cap}

    # ---- episodes, images, prompts ----------------------------------------------------------------------
    def _episode(self, episode_id: str):
        if episode_id not in self._episodes:
            split = episode_id.split("-", 1)[0]
            if split not in self._loaded_splits and split in episodes_lib.SPLITS:
                self._loaded_splits.add(split)
                self._episodes.update({e.episode_id: e for e in episodes_lib.load_split(split)})
        if episode_id not in self._episodes:
            raise KeyError(f"episode {episode_id!r} not found (split {episode_id.split('-', 1)[0]!r}); pass "
                           "episodes=[...] to the proposer")
        return self._episodes[episode_id]

    def _pngs(self, obs: dict, b: int):
        if self.image_source == "none":
            return None
        if self.image_source == "depth":
            return [render.encode_png(render.depth_to_gray(v, size=self.image_size)) for v in obs["depth"][b]]
        if self._renderer is None:
            self._renderer = render.ViewRenderer(self.image_size)
        ep = self._episode(obs["episode_id"][b])
        rgb = self._renderer.episode_rgb(ep, obs["position"][b], float(obs["yaw"][b]))
        return [render.encode_png(v) for v in rgb]

    def _first_messages(self, obs: dict, b: int) -> list:
        eid, step = obs["episode_id"][b], int(obs["step"][b])
        key = (eid, step)
        if key not in self._first:
            past = self._positions.get(eid, {})
            hist = [past[s] for s in sorted(past) if s < step][-self.history:] if self.history else []
            hint = HINTS[int(obs["hint"][b])] if "hint" in obs else "none"
            self._first[key] = prompts.first_messages(
                obs["instruction"][b], obs["position"][b], float(obs["yaw"][b]), step, hint, hist,
                self._pngs(obs, b), self.safety_notice)
        return self._first[key]

    def request_seed(self, eid: str, step: int, round_index: int, index: int) -> int:
        """The sampling seed of one request: fixed by (proposer seed, episode, decision, round, call index)."""
        h = hashlib.sha256(f"{self.seed}|{eid}|{step}|{round_index}|{index}".encode()).digest()
        return int.from_bytes(h[:4], "big") & 0x3FFFFFFF

    def request_of(self, call: Call) -> dict:
        """The canonical request of a call (its record key is `store.request_key` of this)."""
        return {"model": self.model, "messages": prompts.canonical_messages(call.messages), "params": self.params,
                "n": int(call.n), "seed": int(call.seed)}

    def _answer(self, calls: list) -> list:
        raise NotImplementedError

    def record_path(self):
        """The call record that holds this run's replies (None: none is kept)."""
        return None

    def run_summary(self, episode_ids=None) -> dict | None:
        """The run's counts from its call record (`tally.summarize_file`), over `episode_ids`; None when no
        record is kept or none exists yet."""
        path = self.record_path()
        if path is None or not Path(path).exists():
            return None
        return tally.summarize_file(path, episode_ids)

    # ---- the HostProposer protocol ----------------------------------------------------------------------
    def _active(self, obs):
        return [b for b, eid in enumerate(obs["episode_id"]) if eid]

    def _read(self, comp: Completion, i: int, phase: str):
        if comp.error is not None:
            self.counters.add("request_failed", phase)
            return None
        res = parse.parse_waypoint(comp.texts[i] if i < len(comp.texts) else "", self.cap)
        self.counters.add(res.reason, phase)
        return res.xyz

    def propose_batch(self, obs: dict, n: int):
        pos = np.asarray(obs["position"], np.float64)
        bsz = pos.shape[0]
        cands = np.broadcast_to(pos[:, None], (bsz, n, 3)).copy()  # hover: the fallback
        tokens = np.zeros((bsz, n), np.int64)
        self._first = {}
        active = self._active(obs)
        calls = []
        for b in active:
            eid, step = obs["episode_id"][b], int(obs["step"][b])
            calls.append(Call(self._first_messages(obs, b), n=n, seed=self.request_seed(eid, step, 0, 0),
                              meta={"episode_id": eid, "step": step, "phase": "propose", "round": 0, "slot": b,
                                    "index": 0}))
        answers = self._answer(calls)
        self.calls_answered += len(calls)
        for b, comp in zip(active, answers, strict=True):
            yaw = float(obs["yaw"][b])
            for i in range(n):
                xyz = self._read(comp, i, "propose")
                if xyz is not None:
                    cands[b, i] = frames.instruction_to_world(xyz, pos[b], yaw)
                tokens[b, i] = comp.tokens[i] if i < len(comp.tokens) else 0
            self._positions.setdefault(obs["episode_id"][b], {})[int(obs["step"][b])] = pos[b].copy()
        return cands.astype(np.float32), tokens

    def refine_batch(self, obs: dict, candidates, round_index: int):
        cands_in = np.asarray(candidates, np.float64)
        pos = np.asarray(obs["position"], np.float64)
        out = cands_in.copy()  # the plan under review: the fallback
        bsz, n = cands_in.shape[:2]
        tokens = np.zeros((bsz, n), np.int64)
        calls, where = [], []
        for b in self._active(obs):
            eid, step, yaw = obs["episode_id"][b], int(obs["step"][b]), float(obs["yaw"][b])
            first = self._first_messages(obs, b)
            for i in range(n):
                plan = frames.world_to_instruction(cands_in[b, i], pos[b], yaw)
                calls.append(Call(prompts.refine_messages(first, plan), n=1,
                                  seed=self.request_seed(eid, step, round_index, i),
                                  meta={"episode_id": eid, "step": step, "phase": "refine", "round": int(round_index),
                                        "slot": b, "index": i}))
                where.append((b, i))
        answers = self._answer(calls)
        self.calls_answered += len(calls)
        for (b, i), comp in zip(where, answers, strict=True):
            xyz = self._read(comp, 0, "refine")
            if xyz is not None:
                out[b, i] = frames.instruction_to_world(xyz, pos[b], float(obs["yaw"][b]))
            tokens[b, i] = comp.tokens[0] if comp.tokens else 0
        return out.astype(np.float32), tokens

    def stats(self) -> dict:
        return {"parse": self.counters.as_dict(), "image_source": self.image_source}

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class OpenAIProposer(_VLMProposer):
    """A VLM behind an OpenAI-compatible `/v1/chat/completions` (vLLM, SGLang, Ollama, llama.cpp, OpenAI).

    `record`: a path (".jsonl" or ".jsonl.gz") where every call and reply is appended (`ttsjax.policy.vlm.store`;
    an existing record is repaired and continued, or replaced with `fresh_record=True`).
    Client options (`api_key_env`, `timeout`, `max_retries`, `backoff`, `max_concurrency`, `temperature`,
    `max_tokens`, `use_n`, `structured`) go to `ChatClient`; the rest to the shared base (`image_source`,
    `image_size`, `safety_notice`, `history`, `seed`, `cap`, `episodes`)."""

    def __init__(self, base_url, model: str, *, api_key_env: str = "OPENAI_API_KEY", timeout: float = 60.0,
                 max_retries: int = 4, backoff: float = 0.5, backoff_max: float = 8.0, max_concurrency: int = 8,
                 temperature: float = 0.7, max_tokens: int = 256, use_n: bool | None = None,
                 structured: bool | None = None, max_consecutive_failures: int = 16, record=None,
                 fresh_record: bool = False, **kwargs):
        self.client = ChatClient(base_url, model, api_key_env=api_key_env, timeout=timeout,
                                 max_retries=max_retries, backoff=backoff, backoff_max=backoff_max,
                                 max_concurrency=max_concurrency, temperature=temperature, max_tokens=max_tokens,
                                 use_n=use_n, structured=structured,
                                 max_consecutive_failures=max_consecutive_failures)
        kwargs.setdefault("name", "vlm:" + model)
        super().__init__(model, self.client.params(), **kwargs)
        urls = self.client.base_urls
        self.writer = store.RecordWriter(record, {**self.settings(), "base_url": urls[0], "base_urls": urls},
                                         fresh=fresh_record) if record else None

    def record_path(self):
        return None if self.writer is None else self.writer.path

    def _answer(self, calls: list) -> list:
        comps = self.client.complete_many(calls)
        if self.writer is not None:
            for call, comp in zip(calls, comps, strict=True):
                req = self.request_of(call)
                self.writer.add(store.request_key(req), call.meta, req, comp.to_dict())
        return comps

    def stats(self) -> dict:
        return {**super().stats(), "client": dict(self.client.stats), "use_n": self.client.use_n,
                "structured": self.client.structured, "endpoints": self.client.pool.stats()}

    def endpoint_lines(self) -> list[str]:
        """This session's requests and tokens per server, one line each (what `ttsjax run` prints)."""
        lines = []
        for url, c in self.client.pool.stats().items():
            moves = "".join(f", {what} {c[key]}x" for key, what in (("taken_out", "taken out"),
                                                                     ("put_back", "put back")) if c[key])
            lines.append(f"VLM server {url}: {c['http_requests']} requests ({c['failed_requests']} failed), "
                         f"{c['prompt_tokens'] + c['completion_tokens']:,} tokens{moves}")
        return lines

    def close(self) -> None:
        super().close()
        self.client.close()
        if self.writer is not None:
            self.writer.close()


class ReplayProposer(_VLMProposer):
    """Answers from a record written by `OpenAIProposer(record=...)`, with no server.

    match="request" (default): rebuilds each request exactly (same settings, from the record's header; same
    images, so an "rgb" record needs GL) and looks it up by its key, bit-for-bit. match="call": looks calls up
    by (episode id, step, phase, round, candidate) instead, building no images (for a machine without GL; it
    trusts that the run follows the recorded one). A call the record lacks raises `store.ReplayMissing`
    naming the key, the episode, the step and the round."""

    def __init__(self, path, *, match: str = "request", episodes=None, name: str | None = None):
        if match not in ("request", "call"):
            raise ValueError(f"match {match!r}; valid: ['request', 'call']")
        rec = store.read_record(path)
        header, self.records, self.dropped = rec.header, rec.calls, rec.dropped
        if header is None:
            raise ValueError(f"VLM record {path} has no readable header line"
                             + (f" ({'; '.join(rec.dropped[:3])})" if rec.dropped else ""))
        if rec.dropped:  # a damaged tail: the replay goes on, and stops at the first call it lacks
            warnings.warn(f"VLM record {path} is damaged; replaying what could be read: {'; '.join(rec.dropped)}",
                          stacklevel=2)
        self.path, self.match = path, match
        self.by_call = {self._call_id(r["meta"]): r for r in self.records.values()}
        source = "none" if match == "call" else header["image_source"]
        if source == "rgb" and not render.available()[0]:
            raise render.RenderUnavailable(f"{path} was recorded with RGB views: replaying it by request needs GL "
                                           f"({render.available()[1]}); or use match='call'")
        super().__init__(header["model"], header["params"], image_source=source,
                         image_size=header["image_size"], safety_notice=header["safety_notice"],
                         history=header["history"], seed=header["seed"], cap=header.get("cap", parse.CAP),
                         episodes=episodes, name=name or "replay:" + header["model"])

    def record_path(self):
        return self.path

    @staticmethod
    def _call_id(meta: dict) -> tuple:
        return (meta["episode_id"], int(meta["step"]), meta["phase"], int(meta["round"]), int(meta["index"]))

    def _answer(self, calls: list) -> list:
        out = []
        for call in calls:
            m = call.meta
            if self.match == "call":
                rec = self.by_call.get(self._call_id(m))
                key = "(by call)"
            else:
                key = store.request_key(self.request_of(call))
                rec = self.records.get(key)
            if rec is None:
                raise store.ReplayMissing(
                    f"{self.path}: no recorded reply for key {key} (episode {m['episode_id']}, step {m['step']}, "
                    f"{m['phase']} round {m['round']}, candidate {m['index']}): the run differs from the recorded "
                    "one (settings, images or an earlier answer)")
            out.append(Completion.from_dict(rec["reply"]))
        return out


def estimate_cost(n_episodes: int, par: int, ser: int, mean_decisions: float, tokens_per_call: float = 740.0,
                  n_supported: bool = True) -> dict:
    """Calls, HTTP requests and tokens of a run before it starts.

    Per decision: Par first-pass calls (one request with n = Par where the server supports n, else Par
    requests) and Par * (Ser - 1) refinement calls (one request each). `tokens_per_call` (prompt +
    completion; default 740 = the surrogate's model of a 5-image prompt) times the calls gives the tokens;
    with n supported vLLM counts a first-pass prompt once per request, so this is an upper bound there."""
    decisions = float(n_episodes) * float(mean_decisions)
    calls = decisions * par * ser
    requests = decisions * ((1 if n_supported else par) + par * (ser - 1))
    tokens = calls * float(tokens_per_call)
    return {"decisions": decisions, "calls": calls, "requests": requests, "tokens": tokens,
            "tokens_per_episode": tokens / max(n_episodes, 1)}


TYPICAL_DECISIONS = 20  # the surrogate's mean decisions per episode: what a run typically needs


def cost_line(n_episodes: int, par: int, ser: int, max_decisions: int) -> str:
    """The run's cost line: typical (TYPICAL_DECISIONS per episode, or max_decisions when that is fewer) and
    at most (max_decisions per episode), so "at most" is never below the typical figure."""
    typical_decisions = min(TYPICAL_DECISIONS, max_decisions)
    typical = estimate_cost(n_episodes, par, ser, mean_decisions=typical_decisions)
    worst = estimate_cost(n_episodes, par, ser, mean_decisions=max_decisions)
    why = "the surrogate's mean" if typical_decisions == TYPICAL_DECISIONS else "--max-decisions"
    return (f"estimated cost: {n_episodes} episodes x ~{typical_decisions} decisions ({why}; at most "
            f"{max_decisions}): ~{typical['requests']:,.0f} requests, ~{typical['tokens']:,.0f} tokens "
            f"(at most {worst['requests']:,.0f} requests, {worst['tokens']:,.0f} tokens)")
