"""Protocol presets (`--protocol`, `ttsjax.evaluation.protocol`): what each resolves to, explicit options on top,
and the one-line errors for a bad preset or detector knob."""

import argparse
import types

import numpy as np
import pytest

from ttsjax import cli
from ttsjax.evaluation import knobs as K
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


def test_the_batching_defaults_follow_the_protocol_and_yield_to_explicit_options():
    # baseline: EvalConfig's flight chunks and compacting tail; legacy: one vmap to the end, as before 2026-12-23
    assert [(c.flight_chunk, c.tail) for c in (runspec.eval_config(_args(protocol=p), 4)
                                               for p in ("baseline", "legacy"))] == [(32, "compact"), (0, "full")]
    assert [(c.flight_chunk, c.tail) for c in (runspec.eval_config(_args(**kw), 4) for kw in (
        dict(flight_chunk=0), dict(flight_chunk=16, tail="full"), dict(protocol="legacy", flight_chunk=8),
        dict(engine="rigid"), dict(engine="rigid", flight_chunk=32)))] == [
        (0, "full"), (16, "full"), (8, "full"), (0, "full"), (32, "compact")]
    # batching sets floats, not rules: the preset a configuration follows does not depend on it
    legacy = protocol.PROTOCOLS["legacy"]["config"]
    assert protocol.name_of(settings.EvalConfig(**{**legacy, "flight_chunk": 32, "tail": "compact"})) == "legacy"
    assert protocol.name_of(settings.EvalConfig(flight_chunk=0)) == "baseline"


def test_stop_probabilities_and_detector_knobs_reach_the_parameters():
    from ttsjax.evaluation import loop as EV

    ev = EV.Evaluator(runspec.eval_config(_args(protocol="legacy"), 4))
    p = runspec.eval_params(ev, _args(protocol="legacy"))
    assert (float(p.detect_prob), float(p.false_stop_prob)) == pytest.approx((0.6, 0.0))   # the legacy defaults
    ev = EV.Evaluator(runspec.eval_config(_args(), 4))
    p = runspec.eval_params(ev, _args(false_stop_prob=0.25, detector_param=["px50=24", "sim_power=1"]))
    fitted = K.read_knob_file("paper_single_pass")                            # the baseline protocol's knob set
    assert (float(p.detect_prob), float(p.false_stop_prob)) == pytest.approx((fitted["detector.detect_prob"], 0.25))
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


def test_each_protocol_applies_its_knob_set_and_a_knob_file_replaces_it():
    """baseline: the shipped fit to the paper's single pass; legacy and `--surrogate-params handset`: the built-in
    field defaults; another proposer keeps only the detector's knobs; a named file replaces the whole set."""
    from ttsjax.evaluation import loop as EV

    ev = EV.Evaluator(runspec.eval_config(_args(), 4))
    builtin = K.knobs_of(ev.default_params(1, 1))
    fitted = K.read_knob_file("paper_single_pass")
    assert {k.split(".")[0] for k in fitted} == {"surrogate", "detector"} and len(fitted) >= 7
    got = K.knobs_of(runspec.eval_params(ev, _args()))
    for name, value in builtin.items():
        assert got[name] == pytest.approx(fitted.get(name, value), rel=1e-6), name
    assert any(abs(builtin[k] - v) > 1e-3 for k, v in fitted.items())              # the set changes something
    assert K.knobs_of(runspec.eval_params(ev, _args(surrogate_params="handset"))) == builtin
    legacy_args = _args(protocol="legacy")
    legacy = K.knobs_of(runspec.eval_params(EV.Evaluator(runspec.eval_config(legacy_args, 4)), legacy_args))
    assert legacy == {**builtin, "detector.detect_prob": pytest.approx(0.6), "detector.false_stop_prob": 0.0}
    fixed_args = _args(proposer="fixed")
    fixed_ev = EV.Evaluator(runspec.eval_config(fixed_args, 4))
    fixed = runspec.eval_params(fixed_ev, fixed_args)
    assert K.get_knob(fixed, "detector.px50") == pytest.approx(fitted["detector.px50"])
    assert runspec.knob_file(fixed_args) == ({k: v for k, v in fitted.items() if k.startswith("detector.")}, [])
    rec = runspec.knob_file_record(_args())
    assert rec["surrogate_params_file"] == "paper_single_pass" and rec["surrogate_params_from"] == "protocol baseline"
    from ttsjax.calibrate import fit, targets

    assert fit.Setup(targets=targets.load_targets(), dims=[]).base == "paper_single_pass"   # a fit starts there
    assert fit.Setup(targets=targets.load_targets(), dims=[], protocol="legacy").base == "handset"


def test_the_shipped_fit_is_the_committed_calibration():
    """The built-in set is a copy of the calibration's fitted_knobs.json (results/calibration/README.md)."""
    from pathlib import Path

    committed = Path(__file__).resolve().parents[1] / "results/calibration/paper_single_pass_128/fitted_knobs.json"
    assert K.read_knob_file("paper_single_pass") == K.read_knob_file(committed)
    assert K.read_knob_file("handset") == {}


def test_an_unknown_knob_set_names_the_built_in_ones(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["run", "--surrogate-params", "paper_single", "--episodes", "1", "--out", str(out), "--quiet"]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("ttsjax: error: --surrogate-params") and "handset, paper_single_pass" in line, line
    assert not out.exists()
