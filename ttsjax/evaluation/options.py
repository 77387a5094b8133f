"""The options of a run, in one place: `RunOptions`, a frozen dataclass whose fields carry each option's kind,
default, help text, choices, valid range and sweep role. `ttsjax run`'s parser (cli/run.py) and the grid schema
of `ttsjax sweep` (sweep/spec.py) are both generated from it, so the two cannot drift, and run and sweep share
one range check (`Option.problem`).

Sweep roles: *static* selects the compiled program; *traced* is a batch axis of one program; *run* needs a
`run_many` call of its own (the seed); *episodes* chooses the items; *host* configures a real VLM; *sweep* is an
option of the command itself (--out, --resume, ...), which a grid cannot set.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

KINDS = ("bool", "posint", "int", "float", "weights", "str")
ROLES = ("static", "traced", "run", "episodes", "host", "sweep")


class SettingsError(ValueError):
    """Settings that cannot make a run (an unknown split, a value out of range): the CLI prints it and exits 2."""


@dataclasses.dataclass(frozen=True)
class Option:
    """One option. kind: one of KINDS; nullable: None is its default (the option may be left unset);
    low / high: the valid interval (None: unbounded), low_open / high_open: whether that end is excluded;
    cli: whether `ttsjax run` has the flag (p_max, s_max are grid keys only); group: "vlm" for the
    real-VLM options (their own help section); repeat: the flag may be given several times (a list on the
    command line, None when not given; a grid gives one value)."""

    name: str
    kind: str
    default: Any
    role: str
    help: str | None = None
    choices: tuple | None = None
    nullable: bool = False
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    cli: bool = True
    group: str | None = None
    repeat: bool = False

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def problem(self, value, name: str, ranges: bool = True) -> str | None:
        """What is wrong with a number (or weight triple) of this option, or None; `name` is how the message
        names it (`--max-speed` or `max_speed`). ranges=False: finiteness (and the weights' sign) only."""
        if value is None or self.kind not in ("float", "weights", "int", "posint"):
            return None
        if self.kind == "weights":
            if not all(math.isfinite(x) and x >= 0 for x in value):
                return f"{name} must be finite and non-negative, got {list(value)}"
            return None
        if self.kind == "float" and not math.isfinite(value):
            return f"{name} must be finite, got {value}"
        if not ranges:
            return None
        return range_problem(value, name, self.low, self.high, self.low_open, self.high_open)


def range_problem(value, name: str, low=None, high=None, low_open: bool = False, high_open: bool = False):
    """What is wrong with a finite number outside [low, high] (an end None: unbounded; *_open: excluded), or
    None. One wording for every range a user can break: run options and surrogate knobs alike."""
    below = low is not None and (value <= low if low_open else value < low)
    above = high is not None and (value >= high if high_open else value > high)
    if not (below or above):
        return None
    if high is None and low == 0 and low_open:
        return f"{name} must be positive, got {value}"
    if high is None and not low_open:
        return f"{name} must be >= {_num(low)}, got {value}"
    lo, hi = "(" if low_open else "[", ")" if high_open else "]"
    return f"{name} must be in {lo}{_num(low)}, {_num(high)}{hi}, got {value}"


def _num(x) -> str:
    if x is None:
        return "inf"
    return str(x) if isinstance(x, int) else f"{x:g}"


def opt(kind: str, default, role: str, help: str | None = None, **meta):
    """A `RunOptions` field: its default, with the `Option` metadata (less name, filled in by `options()`)."""
    assert kind in KINDS and role in ROLES, (kind, role)
    frozen_default = tuple(default) if isinstance(default, list) else default
    return dataclasses.field(default=frozen_default, metadata={"option": dict(
        kind=kind, default=default, role=role, help=help, nullable=default is None, **meta)})


POSITIVE = dict(low=0.0, low_open=True)
PROBABILITY = dict(low=0.0, high=1.0)
# `jax.random.PRNGKey` keeps the low 32 bits of a seed (without x64), so seeds 2**32 apart would draw the same
# episodes, and a seed from 2**63 up overflows: seeds are the uint32 range.
SEED_RANGE = dict(low=0, high=2**32 - 1)
# seconds; one decision is one `lax.scan` of decision_time / 0.01 s physics steps: 1e9 s overflowed its int32
# length mid-run, and a minute of blind flight per decision is far outside the paper's 5 s.
MAX_DECISION_TIME = 60.0


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """The settings of one `ttsjax run` (or one configuration of a sweep), in the parser's order."""

    split: str | None = opt("str", None, "episodes", "split name(s), comma-separated: ts, uo, um, ci_ts, ..., "
                            "or 'ci' (= ci_ts,ci_uo,ci_um) or 'all' (= ts,uo,um); unset: ci. With an episode "
                            "file: values of its episodes' split field (unset: every one)")
    episodes: int | None = opt("posint", None, "episodes", "first N episodes of each split")
    episodes_file: str | None = opt("str", None, "episodes", "an episode file of your own (.jsonl or .jsonl.gz, "
                                    "docs/formats.md); `--episodes FILE` says the same")
    maps: str | None = opt("str", None, "episodes", "maps of your own the episode file flies in: a folder of map "
                           "files (with or without index.json) or one map file")
    proposer: str = opt("str", "surrogate", "static",
                        "surrogate, random, fixed, straight, cma (sampled), cma_greedy (docs/learned.md)")
    protocol: str = opt("str", "baseline", "static", "evaluation rules: baseline (TravelUAV's, no oracles) or "
                        "legacy (ttsjax before 2026-12-15: oracle stop detector, look-ahead hint); "
                        "docs/protocol.md", choices=("baseline", "legacy"))
    par: int = opt("posint", 3, "traced", "parallel candidates N")
    ser: int = opt("posint", 2, "traced", "serial refinement rounds M (1 = none)")
    safety: str = opt("str", "paper", "static", "paper, paper_view, paper_pixel (readings of the published term, "
                      "docs/protocol.md), corridor, geometric")
    goal_mode: str = opt("str", "oracle", "static", "oracle, bearing, estimate")
    weights: tuple = opt("weights", [0.5, 0.3, 0.2], "traced", "w_obs,w_tar,w_prog")
    alpha: float = opt("float", 10.0, "traced", "progress scale alpha, metres", **POSITIVE)
    roi: float = opt("float", 0.5, "traced", "central fraction of each depth view for d_safe",
                     low=0.0, high=1.0, low_open=True)
    assistant: str | None = opt("str", None, "static", "hint level: L1, L2 (the baseline's), L3, none, "
                                "L1_lookahead, L2_lookahead (legacy); default: the protocol's")
    detector: str | None = opt("str", None, "static", "stop detector: baseline (GroundingDINO's failure modes) "
                               "or oracle (exact, the target only); default: the protocol's",
                               choices=("baseline", "oracle"))
    perception: str | None = opt("str", None, "static", "surrogate perception: apparent (size and visibility in "
                                 "the views) or range (40 m); default: the protocol's", choices=("apparent", "range"))
    no_progress_rule: str | None = opt("str", None, "static", "monotone (the baseline's: 10 distances never "
                                       "decreasing) or window; default: the protocol's",
                                       choices=("monotone", "window"))
    streams: str | None = opt("str", None, "static", "random streams: crn (common random numbers: every draw "
                              "keyed by seed, episode id, decision, round and candidate, so runs that differ in "
                              "Par, Ser or episode list share them) or legacy (keyed by the episode's position "
                              "in the list); default: the protocol's", choices=("crn", "legacy"))
    no_safety_notice: bool = opt("bool", False, "static", "omit the safety notice from the first prompt")
    reflection: str = opt("str", "helps", "traced", "surrogate refinement regime: helps (the defaults), neutral (a "
                          "fresh draw anchored to the plan) or noop (the plan returned unchanged)",
                          choices=("helps", "neutral", "noop"))
    depth_backend: str = opt("str", "jax", "static", "jax or mujoco")
    resolution: int = opt("posint", 16, "static", "depth view size (square)")
    engine: str = opt("str", "mjx", "static", "flight physics: mjx (default) or rigid")
    max_decisions: int = opt("posint", 200, "static")
    max_speed: float = opt("float", 2.0, "traced", "flight speed cap, m/s", **POSITIVE)
    decision_time: float = opt("float", 5.0, "static", "seconds flown per decision",
                                **POSITIVE, high=MAX_DECISION_TIME)
    false_stop_prob: float | None = opt("float", None, "traced", "probability that a fully visible, identical "
                                        "look-alike triggers a stop (scaled by size, visibility and similarity); "
                                        "default: the protocol's", **PROBABILITY)
    detect_prob: float | None = opt("float", None, "traced", "probability that the detector finds a large, fully "
                                    "visible target; default: the protocol's", **PROBABILITY)
    batch_size: int = opt("posint", 64, "static")
    tail: str | None = opt("str", None, "static", "the last episodes once the queue is empty: full (batch_size "
                           "slots to the end), shrink (smaller static batches; floats move as for a batch size "
                           "change) or compact (smaller batches, each episode kept in its place within its flight "
                           "chunk: the numbers of full; needs --flight-chunk > 0); default: the protocol's, else "
                           "compact with flight chunks, full without", choices=("full", "shrink", "compact"))
    flight_chunk: int | None = opt("int", None, "static", "slots per chunk of the batch's flights: a chunk whose "
                                   "episodes have all ended is not flown (floats move as for a batch size "
                                   "change); 0: one vmap over the batch; default: the protocol's, else 32 with mjx "
                                   "physics and 0 with rigid (legacy: 0)", low=0)
    seed: int = opt("int", 0, "run", "random seed of every episode's stream, 0 .. 2**32-1", **SEED_RANGE)
    out: str | None = opt("str", None, "sweep", "results folder (default results/runs/<time>)")
    resume: bool = opt("bool", False, "sweep", "continue an interrupted run in --out")
    overwrite: bool = opt("bool", False, "sweep", "replace an existing run in --out")
    quiet: bool = opt("bool", False, "sweep", "no progress bar")
    platform: str = opt("str", "auto", "sweep", "where JAX runs: auto (the accelerator when JAX finds one, "
                        "else the CPU), cpu or gpu", choices=("auto", "cpu", "gpu"))
    devices: str = opt("str", "all", "sweep", "devices the slots are split over: all (every device of the "
                       "platform; on a CPU the host devices XLA has, 1 unless XLA_FLAGS sets "
                       "--xla_force_host_platform_device_count) or N (on a CPU: N host devices, at most one per "
                       "core); the batch is padded to a multiple of N")
    # real VLM (docs/vlm.md)
    vlm: str | None = opt("str", None, "host", "answer with a real VLM: an OpenAI-compatible server, or a replay "
                          "of a record", choices=("openai", "replay"), group="vlm")
    base_url: str = opt("str", "http://127.0.0.1:8000/v1", "host", "server URL, e.g. http://host:8000/v1; "
                        "repeat it for several servers of the same model (each request goes to the one with "
                        "the fewest in flight; one that fails is taken out, docs/vlm.md)", group="vlm",
                        repeat=True)
    model: str | None = opt("str", None, "host", "model name as the server knows it", group="vlm")
    api_key_env: str = opt("str", "OPENAI_API_KEY", "host", "environment variable holding the API key", group="vlm")
    max_concurrency: int = opt("posint", 8, "host", "HTTP requests in flight at most", group="vlm")
    timeout: float = opt("float", 60.0, "host", "deadline of each request attempt (connect, headers and the "
                         "whole reply), seconds", group="vlm", **POSITIVE)
    max_retries: int = opt("int", 4, "host", "retries on 429/5xx/timeouts/connection errors", low=0,
                           group="vlm")
    temperature: float = opt("float", 0.7, "host", "sampling temperature (the OpenAI API's range)", low=0.0,
                             high=2.0, group="vlm")
    max_tokens: int = opt("posint", 256, "host", "completion tokens per reply at most", group="vlm")
    image_source: str = opt("str", "auto", "host", "rgb (MuJoCo renderer, needs GL), depth (grayscale depth "
                            "views), auto", choices=("auto", "rgb", "depth"), group="vlm")
    image_size: int = opt("posint", 256, "host", "rendered view size, pixels (square)", group="vlm")
    record: str | None = opt("str", None, "host", "append every call and reply to this JSONL(.gz) (default with "
                             "--vlm openai: <run folder>/vlm_calls.jsonl.gz)", group="vlm")
    replay: str | None = opt("str", None, "host", "record to answer from (--vlm replay)", group="vlm")
    replay_match: str = opt("str", "request", "host", "request: rebuild requests bit-for-bit; call: match by "
                            "episode/step/round (no GL)", choices=("request", "call"), group="vlm")
    # grid keys only: the compiled program's maxima (default: the group's largest par / ser)
    p_max: int | None = opt("posint", None, "static", cli=False)
    s_max: int | None = opt("posint", None, "static", cli=False)


def options() -> dict[str, Option]:
    """{name: Option} of every `RunOptions` field, in field order."""
    return {f.name: Option(name=f.name, **f.metadata["option"]) for f in dataclasses.fields(RunOptions)}


OPTIONS = options()
