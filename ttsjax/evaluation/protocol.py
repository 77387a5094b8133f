"""Evaluation protocols: named presets of the static settings and traced defaults that decide what an agent is
given and when an episode ends. One name selects them all, so a table row names its protocol and an old table
can be regenerated exactly.

  "baseline" (the default): TravelUAV's own evaluation rules, read from its code (docs/protocol.md):
      the L1 hint of `Assist.get_assist_notice_with_gt` at every decision; a stop detector with the failure
      modes of GroundingDINO on the 1024^2 front and down images (apparent size, visible fraction, the box-size
      rule, the depth at the box centre, look-alike false stops); the surrogate recognises what its 256^2 views
      show (apparent size, visible fraction, similarity); the 10-value monotone distance rule; the "stuck" rules
      of `check_collision_by_depth` (as collisions); the early-end rule of `update_metric`; common random
      numbers (`streams="crn"`: draws keyed by episode id, decision, round and candidate). Its knobs are the
      built-in knob set "paper_single_pass": the surrogate and detector fitted to the paper's single pass
      (results/calibration/README.md); until 2026-12-22 they were the hand-set ones ("handset").
  "legacy": ttsjax before the protocol work (results up to 2026-12-14): an exact ray-test stop detector
      (18 m, the target only, recognised with probability 0.6), the hint toward the reference path point 10 m
      ahead, range-based perception (40 m), the "no closer than 10 decisions ago" rule, no stuck rules, no false
      stops. Oracles a real VLM never has: a stop is then always a success. Its random streams too
      (`streams="legacy"`: keyed by the episode's position in the list), and its batching: one vmap over the
      batch's flights to the last episode (`flight_chunk=0, tail="full"`, the defaults before 2026-12-23; they
      set floats, not rules).

`PROTOCOLS[name]` is {"config": EvalConfig field overrides, "params": EvalParams defaults, "knobs": the knob set
(`ttsjax.evaluation.knobs`: a built-in name or a knob file) applied over them}. An option the user sets
explicitly (e.g. `--assistant L3`) overrides its protocol's value, and `--surrogate-params FILE` replaces the
protocol's knob set (knobs FILE does not name keep their built-in values, as when the file was made);
`config.json` records the protocol, the knob set and every resolved value.
"""

from __future__ import annotations

PROTOCOLS: dict[str, dict] = {
    "baseline": {
        "config": dict(assistant="L1", detector="baseline", perception="apparent", no_progress_rule="monotone",
                       stuck=True, stuck_tiny_diff=False, early_end=True, streams="crn"),
        "params": dict(detect_prob=0.9, false_stop_prob=0.9),   # = settings.STOP_DEFAULTS["baseline"]
        "knobs": "paper_single_pass",
    },
    "legacy": {
        "config": dict(assistant="L1_lookahead", detector="oracle", perception="range", no_progress_rule="window",
                       stuck=False, stuck_tiny_diff=False, early_end=False, streams="legacy",
                       flight_chunk=0, tail="full"),
        "params": dict(detect_prob=0.6, false_stop_prob=0.0),
        "knobs": "handset",
    },
}
DEFAULT_PROTOCOL = "baseline"


def protocol(name: str) -> dict:
    """The preset `name`; ValueError names the valid ones."""
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise ValueError(f"unknown protocol {name!r}; valid: {', '.join(PROTOCOLS)}") from None


def config_overrides(name: str, explicit: dict) -> dict:
    """EvalConfig overrides of protocol `name`, with the explicitly set options (`explicit`, None = unset) on top."""
    out = dict(protocol(name)["config"])
    out.update({k: v for k, v in explicit.items() if v is not None})
    return out


def param_defaults(name: str) -> dict:
    """Traced defaults of protocol `name` ({EvalParams field: value}); the evaluator's own defaults otherwise."""
    return dict(protocol(name)["params"])


def knob_set(name: str) -> str:
    """The knob set protocol `name` applies unless `--surrogate-params` names another."""
    return protocol(name)["knobs"]


def default_knobs(name: str, surrogate: bool = True, spec: str | None = None) -> dict[str, float]:
    """{knob: value} a run under protocol `name` applies over its parameters: those of `spec` (a knob file or
    built-in set; default the protocol's own), without the surrogate's knobs when the proposer is not the
    surrogate VLM (`surrogate=False`: a learned policy, Fixed Action, a real VLM keep only the detector's)."""
    from ttsjax.evaluation import knobs as K

    values = K.read_knob_file(knob_set(name) if spec is None else spec)
    return {k: v for k, v in values.items() if surrogate or not k.startswith("surrogate.")}


# Settings a preset pins for its floats, not its rules: a configuration follows the preset whatever they are.
BATCHING = ("flight_chunk", "tail")


def name_of(config) -> str:
    """The preset whose rules `config` (an EvalConfig) follows, or "custom" when it matches none."""
    for name, preset in PROTOCOLS.items():
        if all(getattr(config, k) == v for k, v in preset["config"].items() if k not in BATCHING):
            return name
    return "custom"
