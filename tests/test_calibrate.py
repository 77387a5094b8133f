"""`ttsjax calibrate` (docs/calibrate.md): the targets file and its one-line errors, the knob namespace and the knob
file `ttsjax run --surrogate-params` takes, the search space, the objective, a fit with a known answer (targets
made by flying a known non-default knob value), generation-level resume, and that `ttsjax run` with the fitted
file reproduces the residual table's simulated values."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ttsjax import cli
from ttsjax.calibrate import fit as F
from ttsjax.calibrate import space as SP
from ttsjax.calibrate import targets as T
from ttsjax.evaluation import knobs as K
from ttsjax.evaluation import runspec
from ttsjax.evaluation.options import RunOptions

ROOT = Path(__file__).resolve().parents[1]
# a tiny row, as the other evaluator tests (rigid, 8^2 views, 12 decisions of 3 s, 4 slots), on ci_ts
# base: the hand-set knobs (the known answers below were measured from them; a fit's default base is the protocol's)
SMALL = dict(episodes=8, resolution=8, max_decisions=12, decision_time=3.0, batch_size=4, engine="rigid",
             base="handset")
SMALL_FLAGS = ["--split", "ci_ts", "--episodes", "8", "--par", "1", "--ser", "1", "--engine", "rigid",
               "--resolution", "8", "--max-decisions", "12", "--decision-time", "3", "--batch-size", "4", "--quiet"]
KNOB = "surrogate.blind_bearing_noise"
TRUTH = 1.2                  # the knob value the targets are made with (default 0.6)


def refused(capsys, argv, fragment: str, out: Path | None = None) -> str:
    """The CLI exits 2 with one `ttsjax: error: ...` line containing `fragment`, no traceback, nothing written."""
    try:
        rc = cli.main(argv)
    except SystemExit as e:
        rc = e.code
    captured = capsys.readouterr()
    assert rc == 2, (argv, rc, captured.err)
    assert "Traceback" not in captured.err + captured.out
    line = captured.err.strip().splitlines()[-1]
    assert line.startswith("ttsjax: error: ") and fragment in line, (fragment, line)
    if out is not None:
        assert not out.exists()
    return line


def doc(fit=None, **top):
    return {"format": T.TARGETS_FORMAT, "fit": fit if fit is not None else
            {"ts": {"SR": {"value": 22.9, "interval": [20.8, 25.2]}}}, **top}


# ---- the targets file ------------------------------------------------------------------------------------

def test_the_default_targets_are_the_papers_single_pass_with_derived_intervals():
    tg = T.load_targets()
    assert tg.splits == ("ts", "uo", "um") and tg.metrics == ("NE", "SR", "OSR", "SPL") and len(tg.targets) == 12
    from experiments.table1 import PAPER

    sizes = {"ts": 1418, "uo": 629, "um": 958}
    rows = {"fit": "TravelUAV (Par 1, Ser 1)", "fixed_action": "Fixed Action", "random": "Random"}
    every = list(tg.targets) + [t for c in tg.checks for t in c.targets]
    assert len(every) == 36 and {c.name for c in tg.checks} == {"fixed_action", "random"}
    for t in every:
        value = PAPER[rows[t.row]][t.split][("NE", "SR", "OSR", "SPL").index(t.metric)]
        assert t.value == pytest.approx(value)
        derive = T.ne_interval if t.metric == "NE" else T.wilson_interval
        lo, hi = derive(value, sizes[t.split])
        assert (t.lo, t.hi) == (pytest.approx(lo, abs=0.006), pytest.approx(hi, abs=0.006)), t
    ts_sr = next(t for t in tg.targets if t.key == "fit/ts/SR")
    assert ts_sr.tolerance == pytest.approx((2.11, 2.26))          # the binomial half-widths, above the 2-point floor
    um_sr = next(t for t in tg.targets if t.key == "fit/um/SR")
    assert um_sr.tolerance == (2.0, 2.0)                            # the floor


def test_the_default_targets_are_package_data():
    text = (ROOT / "pyproject.toml").read_text()
    assert '"ttsjax.calibrate" = ["data/*.toml"]' in text
    assert T.DEFAULT_TARGETS.is_file() and T.DEFAULT_TARGETS.parent.parent.name == "calibrate"


def test_tolerance_residual_and_met_per_side():
    t = T.Target("fit", "ts", "SR", 20.0, 15.0, 21.0, floor=2.0)
    assert t.tolerance == (5.0, 2.0)                                # below: the interval; above: the floor
    assert t.residual(16.0) == pytest.approx(-0.8) and t.met(16.0)
    assert t.residual(23.0) == pytest.approx(1.5) and not t.met(23.0)
    assert t.residual(22.0) == pytest.approx(1.0) and t.met(22.0)
    assert math.isnan(t.residual(None)) and not t.met(None) and not t.met(float("nan"))


def test_objective_is_the_weighted_mean_of_squared_residuals():
    a = T.Target("fit", "ts", "SR", 20.0, 18.0, 22.0, weight=1.0)
    b = T.Target("fit", "ts", "NE", 100.0, 90.0, 110.0, weight=3.0)
    m = {"ts": {"SR": 24.0, "NE": 95.0}}
    assert F.objective([a, b], m) == pytest.approx((1 * 2.0**2 + 3 * 0.5**2) / 4)
    assert F.objective([a, b], {"ts": {"SR": 20.0}}) == pytest.approx(3 * F.MISSING_PENALTY / 4)


BAD_TARGETS = [
    (doc({"xx": {"SR": {"value": 1.0, "interval": [0.0, 2.0]}}}), "unknown split 'xx'"),
    (doc({"ts": {"SRR": {"value": 1.0, "interval": [0.0, 2.0]}}}), "unknown metric 'SRR'"),
    (doc({"ts": {"SR": {"value": float("nan"), "interval": [0.0, 2.0]}}}), "fit.ts.SR.value must be a finite number"),
    (doc({"ts": {"SR": {"value": 1.0, "interval": [0.0, float("nan")]}}}), "fit.ts.SR.interval must be two finite"),
    (doc({"ts": {"SR": {"value": 1.0}}}), "fit.ts.SR: missing interval"),
    (doc({"ts": {"SR": 22.9}}), "the interval is required"),
    (doc({"ts": {"SR": {"value": 5.0, "interval": [0.0, 2.0]}}}), "must contain the value 5.0"),
    (doc({"ts": {"SR": {"value": 1.0, "interval": [0.0, 2.0], "weight": -1}}}), "weight must be a finite number >= 0"),
    (doc({"ts": {"SR": {"value": 1.0, "interval": [0.0, 2.0], "intervall": 3}}}), "unknown key 'intervall'"),
    (doc({}), "fit has no targets"),
    (doc(extra=1), "unknown key 'extra'"),
    ({"fit": {}}, "format must be \"ttsjax.targets/1\""),
    (doc(check={"r": {"proposer": "nope", "ts": {"SR": {"value": 0.1, "interval": [0, 1]}}}}), "check.r.proposer"),
]


def toml_text(d: dict) -> str:
    """A minimal TOML writer for the documents above (inline tables, nan as TOML's nan)."""
    def val(v):
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + " }"
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, float) and math.isnan(v):
            return "nan"
        return json.dumps(v)
    return "\n".join(f"{k} = {val(v)}" for k, v in d.items()) + "\n"


@pytest.mark.parametrize("bad, fragment", BAD_TARGETS)
def test_a_bad_targets_file_is_a_one_line_error_and_writes_nothing(tmp_path, capsys, bad, fragment):
    path = tmp_path / "targets.toml"
    path.write_text(toml_text(bad))
    with pytest.raises(T.TargetsError) as e:
        T.load_targets(path)
    assert fragment in str(e.value) and "\n" not in str(e.value)
    out = tmp_path / "calib"
    refused(capsys, ["calibrate", "--targets", str(path), "--out", str(out)], fragment, out)


def test_targets_file_errors_of_the_file_itself(tmp_path, capsys):
    out = tmp_path / "calib"
    refused(capsys, ["calibrate", "--targets", str(tmp_path / "none.toml"), "--out", str(out)], "does not exist", out)
    (tmp_path / "bad.toml").write_text("fit = [")
    refused(capsys, ["calibrate", "--targets", str(tmp_path / "bad.toml"), "--out", str(out)], "not valid TOML", out)


@pytest.mark.parametrize("argv, fragment", [
    (["--knobs", "surrogate.nope"], "unknown knob 'surrogate.nope'"),
    (["--knobs", "surrogate.p_follow_hint=0:2"], "surrogate.p_follow_hint must be in [0, 1], got 2.0"),
    (["--knobs", "surrogate.p_follow_hint=0.5:0.1"], "LO < HI"),
    (["--knobs", "surrogate.down_bias=-1:1:log"], "a log scale needs LO > 0"),
    (["--knobs", "detector.px50,detector.px50"], "given twice"),
    (["--sigma0", "nan"], "--sigma0 must be in (0, 1]"),
    (["--seed", "-1"], "--seed must be in [0, 4294967295]"),
    (["--population", "1"], "--population must be >= 2"),
])
def test_bad_calibrate_options_are_one_line_errors(tmp_path, capsys, argv, fragment):
    out = tmp_path / "calib"
    refused(capsys, ["calibrate", *argv, "--out", str(out)], fragment, out)


# ---- knobs and the knob file ---------------------------------------------------------------------------

def test_the_knob_namespace_covers_the_surrogate_and_the_detector():
    names = K.knob_names()
    assert "surrogate.p_follow_hint" in names and "detector.px50" in names
    assert "detector.detect_prob" in names and "detector.false_stop_prob" in names
    assert K.knob_problem("detector.detect_prob", 1.5) == "detector.detect_prob must be in [0, 1], got 1.5"
    assert "did you mean surrogate.p_follow_hint" in K.knob_problem("surrogate.p_follow_hnt", 0.1)


def test_parse_knobs_bounds_and_unit_coordinates():
    dims = SP.parse_knobs("surrogate.p_follow_hint,detector.px50,surrogate.step_median=2:10,"
                          "detector.vis_power=0.5:2:log")
    assert [d.describe() for d in dims] == ["surrogate.p_follow_hint=0:1", "detector.px50=4:128:log",
                                            "surrogate.step_median=2:10", "detector.vis_power=0.5:2:log"]
    px = dims[1]
    assert px.value(0.5) == pytest.approx(math.sqrt(4 * 128)) and px.unit(16.0) == pytest.approx(0.4)
    assert px.value(px.unit(20.0)) == pytest.approx(20.0) and px.value(1.7) == pytest.approx(128.0)
    assert [d.name for d in SP.parse_knobs(None)] == list(SP.DEFAULT_KNOBS)


def _args(**kw):
    return __import__("argparse").Namespace(**{**vars(RunOptions()), "detector_param": [], **kw})


def test_a_knob_file_sets_the_run_parameters_and_explicit_flags_win(tmp_path):
    from ttsjax.evaluation import loop as EV

    path = tmp_path / "k.json"
    K.write_knob_file(path, {"surrogate.p_follow_hint": 0.35, "detector.px50": 24.0, "detector.detect_prob": 0.7,
                             "detector.false_stop_prob": 0.5}, fit={"note": "test"})
    assert K.read_knob_file(path) == {"surrogate.p_follow_hint": 0.35, "detector.detect_prob": 0.7,
                                      "detector.false_stop_prob": 0.5, "detector.px50": 24.0}
    ev = EV.Evaluator(runspec.eval_config(_args(), 4))
    p = runspec.eval_params(ev, _args(surrogate_params=str(path)))
    assert float(p.proposer.p_follow_hint) == pytest.approx(0.35) and float(p.detector.px50) == 24.0
    assert (float(p.detect_prob), float(p.false_stop_prob)) == pytest.approx((0.7, 0.5))
    assert float(p.proposer.p_obstacle_aware) == pytest.approx(0.85)            # not in the file: the default
    p = runspec.eval_params(ev, _args(surrogate_params=str(path), detect_prob=0.2, detector_param=["px50=30"]))
    assert float(p.detect_prob) == pytest.approx(0.2) and float(p.detector.px50) == 30.0   # explicit flags win
    assert float(p.false_stop_prob) == pytest.approx(0.5)
    rc = runspec.knob_file_record(_args(surrogate_params=str(path)))
    assert rc == {"surrogate_params_file": str(path), "surrogate_params_from": "--surrogate-params",
                  "surrogate_params_knobs": K.read_knob_file(path)}
    assert runspec.knob_file_record(_args())["surrogate_params_from"] == "protocol baseline"   # the protocol's set
    # TOML with the same tables
    (tmp_path / "k.toml").write_text('format = "ttsjax.knobs/1"\n[surrogate]\np_follow_hint = 0.5\n')
    assert K.read_knob_file(tmp_path / "k.toml") == {"surrogate.p_follow_hint": 0.5}


BAD_KNOB_FILES = [
    ({"format": "ttsjax.knobs/1", "surrogate": {"p_follow_hnt": 0.3}}, "unknown knob 'surrogate.p_follow_hnt'"),
    ({"format": "ttsjax.knobs/1", "detector": {"detect_prob": 1.5}}, "detector.detect_prob must be in [0, 1]"),
    ({"format": "ttsjax.knobs/1", "detector": {"px50": float("nan")}}, "detector.px50 must be finite"),
    ({"format": "ttsjax.knobs/1", "detector": {"px50": "16"}}, "detector.px50 must be a number"),
    ({"format": "ttsjax.knobs/1", "score": {"alpha": 3}}, "unknown section 'score'"),
    ({"surrogate": {"p_follow_hint": 0.3}}, "\"format\" must be \"ttsjax.knobs/1\""),
]


@pytest.mark.parametrize("content, fragment", BAD_KNOB_FILES)
def test_a_bad_knob_file_is_a_one_line_error_of_run(tmp_path, capsys, content, fragment):
    path = tmp_path / "k.json"
    path.write_text(json.dumps(content))          # json writes NaN for float("nan"), which json reads back
    out = tmp_path / "run"
    refused(capsys, ["run", "--surrogate-params", str(path), "--episodes", "1", "--out", str(out), "--quiet"],
            fragment, out)


def test_knob_file_combinations_no_run_can_make(tmp_path, capsys):
    path = tmp_path / "k.json"
    K.write_knob_file(path, {"surrogate.p_correct": 0.3})
    out = tmp_path / "run"
    refused(capsys, ["run", "--surrogate-params", str(path), "--proposer", "fixed", "--out", str(out), "--quiet"],
            "needs --proposer surrogate", out)
    refused(capsys, ["run", "--surrogate-params", str(path), "--reflection", "neutral", "--out", str(out),
                     "--quiet"], "--reflection neutral sets too", out)
    refused(capsys, ["run", "--surrogate-params", str(tmp_path / "none.json"), "--out", str(out), "--quiet"],
            "does not exist", out)
    (tmp_path / "bad.json").write_text("{")
    refused(capsys, ["run", "--surrogate-params", str(tmp_path / "bad.json"), "--out", str(out), "--quiet"],
            "not valid JSON", out)


# ---- a fit with a known answer ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def truth_targets():
    """Targets made by flying the small row with blind_bearing_noise = TRUTH (default 0.6): its NE on ci_ts, +- 2 m.
    NE rises with the knob (205 m at 0.6, 219 m at 1.2, 229 m at 1.6 on these 8 episodes and seed 0), with steps
    of a few metres where an episode's outcome changes: 2 m is about the nearest a 24-setting fit can land."""
    probe = T.parse_targets(doc({"ci_ts": {m: {"value": 1.0, "interval": [0.0, 2.0]} for m in ("NE", "SR", "OSR")}}))
    sim = F.Simulator(F.Setup(targets=probe, dims=[], population=6, **SMALL))
    truth, start = sim.evaluate([{KNOB: TRUTH}, {KNOB: 0.6}], seed=0)
    ne = truth["ci_ts"]["NE"]
    targets = T.parse_targets(doc({"ci_ts": {"NE": {"value": ne, "interval": [ne - 2.0, ne + 2.0]}}}))
    return targets, sim, start


def small_setup(targets, generations):
    return F.Setup(targets=targets, dims=SP.parse_knobs(KNOB), population=6, generations=generations, **SMALL)


@pytest.fixture(scope="module")
def fitted(truth_targets, tmp_path_factory):
    targets, sim, _ = truth_targets
    out = tmp_path_factory.mktemp("calib") / "fit"
    result = F.calibrate(small_setup(targets, 4), out, evaluator=sim.ev)
    return out, result


def test_the_fit_moves_to_a_known_knob_value(fitted, truth_targets):
    """24 settings on 8 episodes: the fit lands near the truth (the landscape is rough at this size: NE moves in
    steps of a few metres as single episodes change outcome; the slow test below fits a larger row)."""
    out, result = fitted
    truth = truth_targets
    gens = result["generations"]
    assert len(gens) == 4 and all(len(g["population"]) == 6 for g in gens)
    best = F.best_evaluated(gens)
    start = json.loads((out / "config.json").read_text())["start"][KNOB]
    assert start == pytest.approx(0.6)
    assert abs(best["knobs"][KNOB] - TRUTH) < 0.5 * abs(start - TRUTH)         # halfway to the truth at least
    targets, _sim, start_metrics = truth
    assert best["objective"] < F.objective(targets.targets, start_metrics) / 4  # on the same draws (seed 0)
    final = result["final"]
    assert final["candidates"][final["fitted"]]["objective"] < final["candidates"]["start"]["objective"]
    # each generation was one run_many program over every setting x episode
    assert all(g["simulation"]["settings"] == 6 and g["simulation"]["episodes"] == 8 for g in gens)


def test_the_outputs(fitted):
    out, result = fitted
    for name in ("config.json", "final.json", "fitted_knobs.json", "residuals.md", "residuals.json", "convergence.png"):
        assert (out / name).is_file(), name
    assert (out / "convergence.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    knobs = K.read_knob_file(out / "fitted_knobs.json")
    final = result["final"]
    assert knobs == pytest.approx(final["candidates"][final["fitted"]]["knobs"])
    res = json.loads((out / "residuals.json").read_text())
    (row,) = res["rows"]
    assert (row["split"], row["metric"]) == ("ci_ts", "NE") and row["simulated_ci"][0] <= row["simulated"]
    assert row["met"] == (abs(row["residual"]) <= 1) and res["targets_total"] == 1
    assert "| fit | ci_ts | NE |" in (out / "residuals.md").read_text()
    assert not (out / ".ttsjax.lock").exists()


def test_resume_continues_exactly_and_refuses_another_calibration(fitted, truth_targets, tmp_path, capsys):
    targets, sim, _ = truth_targets
    out = tmp_path / "fit"
    F.calibrate(small_setup(targets, 2), out, evaluator=sim.ev)
    with pytest.raises(F.CalibrationError, match="holds a calibration; pass --resume"):
        F.calibrate(small_setup(targets, 4), out, evaluator=sim.ev)
    other = small_setup(targets, 4)
    other.sigma0 = 0.1
    with pytest.raises(F.CalibrationError, match="holds another calibration .*sigma0"):
        F.calibrate(other, out, resume=True, evaluator=sim.ev)
    resumed = F.calibrate(small_setup(targets, 4), out, resume=True, evaluator=sim.ev)
    whole = fitted[1]
    for a, b in zip(resumed["generations"], whole["generations"]):
        assert [m["unit"] for m in a["population"]] == [m["unit"] for m in b["population"]]
        assert [m["objective"] for m in a["population"]] == pytest.approx([m["objective"] for m in b["population"]])
        assert a["sigma"] == pytest.approx(b["sigma"])
    assert resumed["final"]["fitted"] == whole["final"]["fitted"]
    assert len(F.generation_files(out)) == 4


def test_ttsjax_run_with_the_fitted_file_reproduces_the_residual_table(fitted, tmp_path, capsys):
    out, result = fitted
    final = result["final"]
    run = tmp_path / "run"
    argv = ["run", *SMALL_FLAGS, "--seed", str(final["seed"]), "--surrogate-params", str(out / "fitted_knobs.json"),
            "--out", str(run)]
    assert cli.main(argv) == 0
    capsys.readouterr()
    got = json.loads((run / "metrics.json").read_text())["ci_ts"]
    want = final["candidates"][final["fitted"]]["metrics"]["ci_ts"]
    assert got["NE"] == pytest.approx(want["NE"], abs=1e-3)
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["surrogate_params_file"] == str(out / "fitted_knobs.json")
    knob = final["candidates"][final["fitted"]]["knobs"][KNOB]
    assert cfg["proposer_params"]["blind_bearing_noise"] == pytest.approx(knob)
    fit_note = json.loads((out / "fitted_knobs.json").read_text())["fit"]
    assert f"--seed {final['seed']}" in fit_note["run"]


def test_a_calibration_folder_is_not_a_place_for_other_files(tmp_path, capsys):
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    out = tmp_path / "busy"
    line = refused(capsys, ["calibrate", "--out", str(out), "--episodes", "1", "--generations", "1"],
                   "holds no calibration")
    assert "notes.txt" in line and sorted(p.name for p in out.iterdir()) == ["notes.txt"]


@pytest.mark.slow
def test_a_kill_between_generations_loses_only_that_generation(fitted, tmp_path):
    """kill -9 just before generation 2's file is written, then --resume: the same generations as one run."""
    out, whole = fitted
    targets_file = tmp_path / "t.toml"          # the fixture's targets (built in memory), as a file
    (row,) = json.loads((out / "residuals.json").read_text())["rows"]
    targets_file.write_text(toml_text(doc({"ci_ts": {"NE": {"value": row["target"], "interval": row["interval"]}}})))
    argv = [sys.executable, "-m", "ttsjax.cli", "calibrate", "--targets", str(targets_file), "--knobs", KNOB,
            "--population", "6", "--generations", "4", "--episodes", "8", "--resolution", "8", "--max-decisions",
            "12", "--decision-time", "3", "--batch-size", "4", "--quiet", "--out", str(tmp_path / "k")]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TTSJAX_TEST_KILL_AT": "calibration_generation:3"}
    killed = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=900)
    assert killed.returncode == -9, killed.stderr
    assert len(F.generation_files(tmp_path / "k")) == 2
    env.pop("TTSJAX_TEST_KILL_AT")
    done = subprocess.run(argv + ["--resume"], env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    gens = F.load_generations(tmp_path / "k")
    assert [[m["unit"] for m in g["population"]] for g in gens] == [
        [m["unit"] for m in g["population"]] for g in whole["generations"]]


@pytest.mark.slow
def test_check_rows_fly_their_own_proposer_with_the_fitted_detector_knobs(truth_targets, tmp_path):
    """--checks: a Random and a Fixed Action row (their own compiled programs), in checks.json and the table."""
    targets, sim, _ = truth_targets
    text = toml_text(doc({"ci_ts": {"NE": {"value": targets.targets[0].value, "interval": [targets.targets[0].lo,
                                                                                           targets.targets[0].hi]}}}))
    text += ('[check.random]\nproposer = "random"\nassistant = "none"\n[check.random.ci_ts]\n'
             'SR = { value = 0.0, interval = [0.0, 1.0] }\n'
             '[check.fixed]\nproposer = "fixed"\nassistant = "none"\n[check.fixed.ci_ts]\n'
             'SR = { value = 2.0, interval = [1.0, 3.0] }\n')
    (tmp_path / "t.toml").write_text(text)
    setup = F.Setup(targets=T.load_targets(tmp_path / "t.toml"), dims=SP.parse_knobs("detector.detect_prob"),
                    population=4, generations=1, checks=True, **SMALL)
    result = F.calibrate(setup, tmp_path / "c", evaluator=sim.ev)
    rows = result["checks"]["rows"]
    assert set(rows) == {"random", "fixed"} and rows["fixed"]["proposer"] == "fixed"
    fitted = result["final"]["candidates"][result["final"]["fitted"]]["knobs"]
    assert rows["random"]["detector_knobs"]["detector.detect_prob"] == pytest.approx(fitted["detector.detect_prob"])
    res = json.loads((tmp_path / "c" / "residuals.json").read_text())
    assert res["checks_total"] == 2 and {r["row"] for r in res["checks"]} == {"check: random", "check: fixed"}
