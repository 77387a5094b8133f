"""Sweep keys that change the surrogate (`reflection`, `surrogate.<field>`) or the stop detector
(`detector.<field>`) and `--overwrite`, in closed loop: each configuration equals a run whose parameters were
set by hand, and the knob has the effect it names."""

import dataclasses
import json
import math

import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
import pytest
from test_sweep import FIXED as SWEEP_FIXED
from test_sweep import protocol_params

from ttsjax import cli
from ttsjax import sweep as S
from ttsjax.evaluation import loop as EV
from ttsjax.evaluation import protocol, runspec
from ttsjax.policy import proposers as P
from ttsjax.world import episodes

FIXED = SWEEP_FIXED + "par = 2\n"   # tests/test_sweep.py's settings, two candidates
GRID = FIXED + """
[grid]
reflection = ["helps", "neutral"]

[[include]]
"surrogate.step_median" = 3.0
"""
CONFIG = EV.EvalConfig(p_max=2, s_max=2, engine="rigid", resolution=8, max_decisions=12, decision_time=3.0,
                       batch_size=4)


def _decisions(folder):
    return pq.read_table(folder / "decisions.parquet").sort_by([("episode_id", "ascending"), ("step", "ascending")])


def _step_lengths(folder):
    dec = _decisions(folder).to_pylist()
    return np.array([np.linalg.norm(np.subtract(d["waypoint"], d["position"])) for d in dec])


def test_reflection_and_surrogate_knobs_equal_hand_set_parameters_and_act(tmp_path):
    grid = tmp_path / "grid.toml"
    grid.write_text(GRID)
    result = S.run_sweep(grid, tmp_path / "out")
    configs = S.load_sweep(grid).configs
    names = [c.name for c in configs]
    assert len(names) == 3
    # the knob only the include sets is stated, at its default, by the other configurations
    assert [c.settings["surrogate.step_median"] for c in configs] == [P.SurrogateParams().step_median, 8.0, 3.0]
    ev = EV.Evaluator(CONFIG)
    base = protocol_params(ev, 2, 2)
    by_hand = {
        names[0]: base,
        names[1]: base.replace(proposer=base.proposer.replace(
            **{k: jnp.float32(v) for k, v in P.REFLECTION_NEUTRAL.items()})),
        names[2]: base.replace(proposer=base.proposer.replace(step_median=jnp.float32(3.0))),
    }
    eps = episodes.load_split("ci_ts")[:4]
    for name, params in by_hand.items():
        _, ref, _ = EV.evaluate(eps, CONFIG, params, evaluator=ev, out_dir=tmp_path / f"ref_{name}")
        got = json.loads((result["out"] / name / "metrics.json").read_text())
        for key in ("SR", "OSR", "NE", "SPL"):
            assert got["all"][key] == ref["all"][key], (name, key)
        assert _decisions(result["out"] / name).equals(_decisions(tmp_path / f"ref_{name}")), name
    helps, neutral, short = (result["out"] / n for n in names)
    # neutral reflection: the refined candidates are no longer pulled toward the target, so round 1 differs
    rounds = [[d["candidates"] for d in _decisions(f).to_pylist()] for f in (helps, neutral)]
    assert not np.allclose(np.asarray(rounds[0][0][1]), np.asarray(rounds[1][0][1]))
    # a 3 m median step instead of 8 m: the flown steps are shorter
    assert np.median(_step_lengths(short)) < 0.75 * np.median(_step_lengths(helps))


def test_overwrite_replaces_a_finished_sweep_with_the_new_grid(tmp_path, capsys):
    grid = tmp_path / "grid.toml"
    grid.write_text(FIXED + "\n[grid]\nalpha = [5.0, 10.0]\n")
    out = tmp_path / "out"
    assert cli.main(["sweep", str(grid), "--out", str(out), "--quiet"]) == 0
    old = sorted(p.name for p in out.iterdir() if p.is_dir())
    grid.write_text(FIXED + "\n[grid]\nalpha = [20.0]\n")
    assert cli.main(["sweep", str(grid), "--out", str(out), "--quiet"]) == 2       # refused without --overwrite
    assert "--overwrite" in capsys.readouterr().err
    assert cli.main(["sweep", str(grid), "--out", str(out), "--quiet", "--overwrite"]) == 0
    new = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert len(old) == 2 and len(new) == 1 and not set(old) & set(new)
    fresh = tmp_path / "fresh"
    assert cli.main(["sweep", str(grid), "--out", str(fresh), "--quiet"]) == 0
    assert (out / "summary.csv").read_text() == (fresh / "summary.csv").read_text()
    assert json.loads((out / new[0] / "metrics.json").read_text()) == json.loads(
        (fresh / new[0] / "metrics.json").read_text())


def test_a_host_vlm_group_runs_alone_against_the_server_and_equals_its_run(tmp_path, capsys):
    """A configuration with `vlm = "openai"` is a host group of its own; its folder equals `ttsjax run` of the
    same settings against the same (deterministic) loopback server, and the surrogate configuration beside it
    never calls the server."""
    from vlm_server import ScriptedServer

    settings = dict(split="ci_ts", episodes=2, engine="rigid", resolution=8, max_decisions=3, batch_size=2,
                    par=2, ser=1)
    fixed = "\n".join(f"{k} = {json.dumps(v)}" for k, v in settings.items())
    with ScriptedServer() as server:
        host = {"vlm": "openai", "base_url": server.url, "model": "scripted", "image_source": "depth",
                "image_size": 32, "timeout": 2.0, "max_retries": 1}
        grid = tmp_path / "grid.toml"
        grid.write_text(f"[fixed]\n{fixed}\n\n[grid]\nalpha = [10.0]\n\n[[include]]\n"
                        + "\n".join(f"{k} = {json.dumps(v)}" for k, v in host.items()) + "\n")
        sweep = S.load_sweep(grid)
        assert [c.settings["vlm"] for c in sweep.configs] == [None, "openai"]
        result = S.run_sweep(grid, tmp_path / "out")
        assert len(result["groups"]) == 2                                  # the host configuration alone
        calls = len(server.requests)
        assert calls > 0
        flags = [f"--{k.replace('_', '-')}={v}" for k, v in {**settings, **host}.items()]
        assert cli.main(["run", *flags, "--quiet", "--out", str(tmp_path / "alone")]) == 0, capsys.readouterr().err
        assert len(server.requests) == 2 * calls                          # the same calls again
    host_name = sweep.configs[1].name
    got = pq.read_table(result["out"] / host_name / "episodes.parquet").sort_by("episode_id")
    want = pq.read_table(tmp_path / "alone" / "episodes.parquet").sort_by("episode_id")
    for col in ("episode_id", "success", "termination", "decisions", "tokens", "waypoints"):
        assert got[col].to_pylist() == want[col].to_pylist(), col
    assert json.loads((result["out"] / host_name / "metrics.json").read_text())["vlm"]["calls"] > 0


def test_a_knob_set_by_some_configurations_is_stated_in_the_others_at_their_protocols_value(tmp_path):
    """The configurations that do not set a knob fly their protocol's knob set (as `ttsjax run` does), and state
    its value: the baseline's fit where the set has the knob, the built-in default where not; under legacy the
    built-in values."""
    grid = tmp_path / "grid.toml"
    grid.write_text(FIXED + '\n[grid]\nprotocol = ["baseline", "legacy"]\n\n[[include]]\n'
                    '"surrogate.p_follow_hint" = 0.9\n"surrogate.step_median" = 3.0\n')
    configs = S.load_sweep(grid).configs
    fitted = protocol.default_knobs("baseline")
    assert fitted["surrogate.p_follow_hint"] != P.SurrogateParams().p_follow_hint   # the test tells them apart
    assert "surrogate.step_median" not in fitted
    assert [(c.settings["protocol"], c.settings["surrogate.p_follow_hint"], c.settings["surrogate.step_median"])
            for c in configs] == [
        ("baseline", fitted["surrogate.p_follow_hint"], P.SurrogateParams().step_median),
        ("legacy", P.SurrogateParams().p_follow_hint, P.SurrogateParams().step_median),
        ("baseline", 0.9, 3.0)]


def _target_ahead(ep, distance=10.0):
    """The episode with its target moved onto the ground `distance` m ahead of the start (in the front view)."""
    ahead = np.array([math.cos(ep.start_yaw), math.sin(ep.start_yaw)])
    pos = np.array([*(np.asarray(ep.start_pos)[:2] + distance * ahead), 0.0])
    return dataclasses.replace(ep, target=dataclasses.replace(ep.target, pos=pos))


def test_detector_knobs_reach_each_slot_and_act(tmp_path, monkeypatch):
    """`detector.<field>` keys are traced: a grid over one is a batch axis of one program, each configuration's
    DetectorParams is its own (equal to a run with them set by hand), config.json records them. Hand-built
    episodes (the target 10 m ahead of the start): with the default px50 the detector stops at the target; with
    px50 = 10^6 px every box's size factor is ~0, so nothing ever stops."""
    load_split = episodes.load_split
    monkeypatch.setattr(episodes, "load_split", lambda name: [_target_ahead(e) for e in load_split(name)])
    grid = tmp_path / "grid.toml"
    grid.write_text(FIXED + "\n[grid]\ndetector.px50 = [16.0, 1.0e6]\n\n[[include]]\n\"detector.max_box_w\" = 0.5\n")
    evaluators = {}
    result = S.run_sweep(grid, tmp_path / "out", evaluators=evaluators)
    configs = result["sweep"].configs
    # a knob a configuration does not set is stated at the value it flies: the protocol's set's (px50, fitted),
    # else the field's default (max_box_w)
    px50 = protocol.default_knobs("baseline")["detector.px50"]
    assert [c.settings["detector.px50"] for c in configs] == [16.0, 1.0e6, px50]
    assert [c.settings["detector.max_box_w"] for c in configs] == [0.6, 0.6, 0.5]
    assert [g["configurations"] for g in result["groups"]] == [[c.name for c in configs]]   # one run_many call
    (ev,) = evaluators.values()
    eps = episodes.load_split("ci_ts")[:4]
    base = protocol_params(ev, 2, 2)
    for c in configs:
        folder = result["out"] / c.name
        stored = json.loads((folder / "config.json").read_text())
        assert stored["settings"]["detector.px50"] == c.settings["detector.px50"]
        knobs = {k: c.settings[f"detector.{k}"] for k in ("px50", "max_box_w")}
        assert stored["detector_params"] == pytest.approx({**runspec.params_dict(base.detector), **knobs})
        params = base.replace(detector=base.detector.replace(**{k: jnp.float32(v) for k, v in knobs.items()}))
        _, ref, _ = EV.evaluate(eps, ev.config, params, evaluator=ev, out_dir=tmp_path / f"ref_{c.name}")
        assert json.loads((folder / "metrics.json").read_text())["all"] == ref["all"], c.name
        assert _decisions(folder).equals(_decisions(tmp_path / f"ref_{c.name}")), c.name
    default, blind, _ = (pq.read_table(result["out"] / c.name / "episodes.parquet").to_pylist() for c in configs)
    assert any(e["termination"] == "success_stop" for e in default)
    assert all(e["stop_index"] == -1 for e in blind) and not any(_decisions(result["out"] / configs[1].name)["stop"])
