"""Protocol presets (`--protocol`, `ttsjax.evaluation.protocol`): what each resolves to, explicit options on top,
and the one-line errors for a bad preset or detector knob."""

import argparse
import types

import numpy as np
import pytest

from ttsjax import cli
from ttsjax.evaluation import protocol, runspec, settings
from ttsjax.evaluation.options import RunOptions


def _args(**kw):
    return argparse.Namespace(**{**vars(RunOptions()), "detector_param": [], **kw})


@pytest.mark.parametrize("name", sorted(protocol.PROTOCOLS))
def test_each_preset_resolves_every_rule(name):
    config = runspec.eval_config(_args(protocol=name), 4)
    for key, value in protocol.PROTOCOLS[name]["config"].items():
        assert getattr(config, key) == value, key
    assert settings.EvalConfig(**protocol.PROTOCOLS["legacy"]["config"]).assistant == "L1_lookahead"


def test_explicit_options_override_the_protocol():
    config = runspec.eval_config(_args(protocol="legacy", assistant="none", detector="baseline"), 4)
    assert (config.assistant, config.detector, config.perception) == ("none", "baseline", "range")
    config = runspec.eval_config(_args(no_progress_rule="window", perception="range"), 4)
    assert (config.no_progress_rule, config.perception, config.detector) == ("window", "range", "baseline")


def test_stop_probabilities_and_detector_knobs_reach_the_parameters():
    from ttsjax.evaluation import loop as EV

    ev = EV.Evaluator(runspec.eval_config(_args(protocol="legacy"), 4))
    p = runspec.eval_params(ev, _args(protocol="legacy"))
    assert (float(p.detect_prob), float(p.false_stop_prob)) == pytest.approx((0.6, 0.0))   # the legacy defaults
    ev = EV.Evaluator(runspec.eval_config(_args(), 4))
    p = runspec.eval_params(ev, _args(false_stop_prob=0.25, detector_param=["px50=24", "sim_power=1"]))
    assert (float(p.detect_prob), float(p.false_stop_prob)) == pytest.approx((0.9, 0.25))
    assert (float(p.detector.px50), float(p.detector.sim_power), float(p.detector.px_scale)) == (24.0, 1.0, 0.5)
    knobs, problems = runspec.detector_knobs(_args(detector_param=["max_box_w=1.5", "px50=nan", "vis_power=-2"]))
    assert knobs == {} and len(problems) == 3
    assert problems[0] == "--detector-param max_box_w must be in (0, 1], got 1.5"


@pytest.mark.parametrize("argv, words", [
    (["--protocol", "strict"], ["--protocol", "'baseline'", "'legacy'"]),
    (["--detector-param", "px50=-1"], ["--detector-param px50 must be positive"]),
    (["--detector-param", "pixels=3"], ["--detector-param", "px50", "max_box_h"]),
    (["--detector-param", "px50"], ["NAME=VALUE"]),
    (["--detect-prob", "1.5"], ["--detect-prob must be in [0, 1], got 1.5"]),
    (["--false-stop-prob", "nan"], ["--false-stop-prob must be finite"]),
    (["--detector", "dino"], ["--detector", "'baseline'", "'oracle'"]),
])
def test_bad_protocol_options_are_one_line_errors(tmp_path, capsys, argv, words):
    out = tmp_path / "run"
    try:                       # argparse's own errors (a bad choice) exit through SystemExit, ours return 2
        rc = cli.main(["run", *argv, "--episodes", "1", "--out", str(out), "--quiet"])
    except SystemExit as e:
        rc = e.code
    assert rc == 2
    err = capsys.readouterr().err.strip()
    line = err.splitlines()[-1]     # (argparse's usage may come first, as for every usage error of the CLI)
    assert line.startswith("ttsjax: error:") and "Traceback" not in err, err
    assert all(w in line for w in words), err
    assert not out.exists()                                   # nothing written


def test_config_json_names_the_protocol(tmp_path):
    rc = runspec.run_config(_args(), ["ci_ts"], [], runspec.eval_config(_args(), 1),
                            types.SimpleNamespace(proposer=None), None, _FakeParams(), tmp_path)
    assert rc["protocol"] == "baseline" and rc["eval"]["detector"] == "baseline"
    assert rc["detect_prob"] == pytest.approx(0.9) and rc["detector_params"]["px50"] == 16.0


class _FakeParams:
    """Just what run_config reads of EvalParams."""

    def __init__(self):
        from ttsjax.sim.detector import DetectorParams

        self.proposer, self.detector = None, DetectorParams()
        self.false_stop_prob, self.detect_prob = np.float32(0.9), np.float32(0.9)


def test_a_configuration_names_the_preset_it_follows():
    assert protocol.name_of(settings.EvalConfig()) == "baseline"
    assert protocol.name_of(settings.EvalConfig(**protocol.PROTOCOLS["legacy"]["config"])) == "legacy"
    assert protocol.name_of(settings.EvalConfig(stuck=False)) == "custom"
