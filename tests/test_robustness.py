"""The robustness ensemble and the sensitivity tools (ttsjax.calibrate.robust, experiments/robustness.py,
experiments/sensitivity.py): summary statistics against NumPy, the ensemble's tolerance filter on hand-built
generations, resume after a partial run, the `--reflection noop` regime, and bad input as one error line."""

import argparse
import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ttsjax.calibrate import robust as R
from ttsjax.calibrate import targets as T

ROOT = Path(__file__).resolve().parents[1]
TARGETS = """format = "ttsjax.targets/1"
name = "tiny"
[fit]
label = "tiny"
[fit.ci_ts]
SR = { value = 20.0, interval = [15.0, 26.0] }
NE = { value = 100.0, interval = [90.0, 110.0] }
"""


def tiny_targets(tmp_path):
    path = tmp_path / "targets.toml"
    path.write_text(TARGETS)
    return T.load_targets(path), path


# ---- summary statistics ----------------------------------------------------------------------------------

def test_summary_statistics_equal_a_plain_numpy_recomputation():
    rng = np.random.default_rng(3)
    s = 37
    rows = {}
    for c in R.CONCLUSIONS:
        e = np.round(rng.normal(c.claim * 2.0, 4.0, s) * 4) / 4          # ties and exact zeros occur
        e[:3] = 0.0
        lo, hi = e - rng.uniform(0, 8, s), e + rng.uniform(0, 8, s)
        rows[c.name] = {"effect": e, "ci": np.stack([lo, hi], 1)}
    got = {r["name"]: r for r in R.summarise(rows)}
    for c in R.CONCLUSIONS:
        e, ci = rows[c.name]["effect"], rows[c.name]["ci"]
        ref_holds = sum(1 for v in e if (v > 0 if c.claim > 0 else v < 0)) / s
        srt = np.sort(e)
        # linear-interpolation percentiles by hand: rank p (n - 1)
        def pct(p, srt=srt):
            k = p * (s - 1)
            f = math.floor(k)
            return srt[f] + (srt[min(f + 1, s - 1)] - srt[f]) * (k - f)
        sure = sum(1 for lo_, hi_ in ci if (lo_ > 0 if c.claim > 0 else hi_ < 0)) / s
        r = got[c.name]
        assert r["n"] == s
        assert r["holds"] == pytest.approx(ref_holds)
        assert r["positive"] == pytest.approx(np.count_nonzero(e > 0) / s)
        assert r["negative"] == pytest.approx(np.count_nonzero(e < 0) / s)
        assert r["median"] == pytest.approx(srt[s // 2])
        assert r["p05"] == pytest.approx(pct(0.05)) and r["p95"] == pytest.approx(pct(0.95))
        assert r["significant"] == pytest.approx(sure)


def test_effects_are_paired_differences_with_a_paired_interval():
    rng = np.random.default_rng(0)
    c = R.CONCLUSIONS[0]
    a = rng.random((3, 40)) < 0.3
    b = a.copy()
    b[:, :5] = True                                   # b succeeds wherever a does, and on 5 more at most
    out = R.effects({c.a.key: a, c.b.key: b}, conclusions=[c], bootstrap=500, seed=1)[c.name]
    np.testing.assert_allclose(out["effect"], 100 * (b.mean(1) - a.mean(1)))
    diff = 100 * (b.astype(float) - a)
    idx = np.random.default_rng(1).integers(0, 40, size=(500, 40))
    for s in range(3):
        means = diff[s][idx].mean(1)
        np.testing.assert_allclose(out["ci"][s], np.percentile(means, [2.5, 97.5]))
        assert out["ci"][s][0] >= 0                   # every paired resample is >= 0
    pooled = diff.mean(0)                             # per episode, averaged over the settings
    mean, lo, hi = out["pooled"]
    assert mean == pytest.approx(np.mean(out["effect"]))
    np.testing.assert_allclose([lo, hi], np.percentile(pooled[idx].mean(1), [2.5, 97.5]))


def test_spread_net_of_noise_is_zero_for_pure_noise_and_the_true_sd_for_a_real_spread():
    rng = np.random.default_rng(5)
    se = 4.0
    noise = rng.normal(0, se, 4000)
    ci = np.stack([noise - 1.96 * se, noise + 1.96 * se], 1)
    assert R.spread_sd(noise, ci) < 0.5                               # all of it is episode noise
    true = rng.normal(0, 3.0, 4000)
    assert R.spread_sd(true + noise, ci + true[:, None]) == pytest.approx(3.0, abs=0.3)
    assert R.spread_sd(np.array([1.0]), np.array([[0.0, 2.0]])) == 0.0


# ---- the ensemble filter ---------------------------------------------------------------------------------

def member(sr, ne, knob):
    return {"knobs": {"surrogate.p_follow_hint": knob}, "metrics": {"ci_ts": {"SR": sr, "NE": ne}}, "unit": [0.0]}


def test_generation_filter_keeps_only_settings_within_the_effective_tolerance(tmp_path):
    targets, _ = tiny_targets(tmp_path)
    n = {"ci_ts": 100}
    # by hand: SR 20 %, tolerance below 5, above 6; NE 100 m, +-10. At n = 100 the simulated value's 95 %
    # half-width is 1.96 sqrt(q (1 - q) / n) for SR, 1.96 v / sqrt(n) for NE.
    def eff_tol(tol, se):
        return math.sqrt(tol ** 2 + (1.96 * se) ** 2)
    # SR 27: 7 above, tolerance 6, se 100 sqrt(.27 .73 / 100) = 4.44: 7 / sqrt(36 + 8.70^2) = 0.66, kept
    assert 7 / eff_tol(6, 100 * math.sqrt(0.27 * 0.73 / 100)) < 1
    # NE 128: 28 above, se 12.8: 28 / sqrt(100 + 25.1^2) = 1.04, out at scale 1, in at 1.2
    assert 1 < 28 / eff_tol(10, 12.8) < 1.2
    gens = [{"generation": 0, "population": [member(20.0, 100.0, 0.1), member(27.0, 100.0, 0.2),
                                             member(20.0, 130.0, 0.3), member(5.0, 100.0, 0.4)]},
            {"generation": 1, "population": [member(20.0, 128.0, 0.5), member(20.0, None, 0.6),
                                             member(20.0, 100.0, 0.1)]}]         # a duplicate of the first
    kept = R.from_generations(gens, targets.targets, n, scale=1.0)
    assert [k["knobs"]["surrogate.p_follow_hint"] for k in kept] == [0.1, 0.2]
    assert kept[0]["source"] == "generation 0 member 0"
    # NE 130: 30 m off, effective tolerance sqrt(10^2 + (1.96 * 13)^2) = 27.4 m: out; at scale 1.2 in
    assert R.consistency(targets.targets, gens[0]["population"][2]["metrics"], n) == pytest.approx(
        30 / eff_tol(10, 13.0))
    wider = R.from_generations(gens, targets.targets, n, scale=1.2)
    assert [k["knobs"]["surrogate.p_follow_hint"] for k in wider] == [0.1, 0.2, 0.3, 0.5]
    # without the sampling term only the exact hit passes (27 is 7 points above a tolerance of 6)
    strict = R.from_generations(gens, targets.targets, n, scale=1.0, noise=False)
    assert [k["knobs"]["surrogate.p_follow_hint"] for k in strict] == [0.1]


def test_prior_draws_stay_in_the_box_around_the_default():
    from ttsjax.calibrate import space as SP

    dims = SP.parse_knobs("surrogate.p_follow_hint,surrogate.recog_px50,surrogate.candidate_correlation")
    start = {"surrogate.p_follow_hint": 0.2, "surrogate.recog_px50": 12.0, "surrogate.candidate_correlation": 0.0}
    draws = R.prior_draws(dims, start, 500, 0.25, seed=4)
    u = np.array([SP.to_unit(dims, d) for d in draws])
    u0 = np.array(SP.to_unit(dims, start))
    assert np.all(np.abs(u - u0) <= 0.25 + 1e-9) and np.all((u >= 0) & (u <= 1))
    assert draws == R.prior_draws(dims, start, 500, 0.25, seed=4)          # deterministic in the seed
    assert min(d["surrogate.candidate_correlation"] for d in draws) == 0.0  # clipped at the range's end


# ---- the no-op reflection through the run options --------------------------------------------------------

def test_reflection_noop_sets_the_noop_knobs_and_neutral_is_unchanged():
    from ttsjax.evaluation import loop as EV
    from ttsjax.evaluation import runspec
    from ttsjax.evaluation.options import RunOptions
    from ttsjax.policy import proposers as P

    args = argparse.Namespace(**{**vars(RunOptions()), "split": "ci_ts", "episodes": 2, "engine": "rigid",
                                 "detector_param": [], "surrogate_params": None})
    ev = EV.Evaluator(runspec.eval_config(args, 2))
    got = {}
    for regime in ("helps", "neutral", "noop"):
        got[regime] = runspec.eval_params(ev, argparse.Namespace(**{**vars(args), "reflection": regime})).proposer
    for k, v in P.REFLECTION_NOOP.items():
        assert float(getattr(got["noop"], k)) == v
    assert float(got["noop"].refine_noise_scale) == float(got["helps"].refine_noise_scale)
    for k, v in P.REFLECTION_NEUTRAL.items():
        assert float(getattr(got["neutral"], k)) == v
    assert float(got["neutral"].anchor) == 0.5


def test_a_runs_plan_names_its_arms_so_a_claim_can_change_without_reflying():
    edited = [dataclasses.replace(c, claim=-c.claim, source="edited") for c in R.CONCLUSIONS]
    assert R.plan_arms(edited) == R.plan_arms()
    extra = R.Conclusion("x", "x", R.SINGLE, R.Arm("geometric"), +1, "test")
    assert R.plan_arms([*R.CONCLUSIONS, extra]) == R.plan_arms() + [R.Arm("geometric").key]
    assert len(set(R.plan_arms())) == len(R.plan_arms())


def test_hint_free_arms_compile_without_hints_and_the_rest_with_the_protocols(tmp_path):
    from ttsjax.calibrate import fit
    from ttsjax.evaluation import runspec

    targets, _ = tiny_targets(tmp_path)
    args = fit.Setup(targets=targets, dims=[], engine="rigid", resolution=8, batch_size=8,
                     max_decisions=6).run_args(split="ci_ts", episodes=2, surrogate_params=None)
    _s, episodes = runspec.load_episodes(args)
    names = ("ers_vs_single_paper", "ers_vs_single_paper_no_hints")
    chosen = [c for c in R.CONCLUSIONS if c.name in names]
    bench = R.ConclusionBench(args, episodes, max_settings=1, conclusions=chosen)
    levels = {arm.key: bench.base[arm][0].config.assistant for arms in bench.groups.values() for arm in arms}
    assert levels == {R.SINGLE.key: "L1", R.Arm("paper").key: "L1",
                      R.SINGLE_NO_HINTS.key: "none", R.Arm("paper", assistant="none").key: "none"}
    assert len(bench.groups) == 4                      # hints are static: their own programs
    # every hint-free conclusion pairs two hint-free arms, and has a hinted twin with the same arms otherwise
    for c in R.CONCLUSIONS:
        if c.name.endswith("_no_hints"):
            assert c.a.assistant == c.b.assistant == "none"
            twin = next(t for t in R.CONCLUSIONS if t.name == c.name.removesuffix("_no_hints"))
            assert (twin.a, twin.b) == (dataclasses.replace(c.a, assistant=None),
                                        dataclasses.replace(c.b, assistant=None))


# ---- resume ----------------------------------------------------------------------------------------------

def test_chunks_resume_after_a_partial_run_with_identical_results(tmp_path):
    from ttsjax.calibrate import fit

    targets, _ = tiny_targets(tmp_path)
    args = fit.Setup(targets=targets, dims=[], engine="rigid", resolution=8, batch_size=8,
                     max_decisions=6).run_args(split="ci_ts", episodes=4, surrogate_params=None)
    from ttsjax.evaluation import runspec

    _s, episodes = runspec.load_episodes(args)
    bench = R.ConclusionBench(args, episodes, max_settings=1, conclusions=R.CONCLUSIONS[:1])
    settings = [{"surrogate.p_follow_hint": v} for v in (0.0, 0.5, 1.0)]

    def compute(knob_sets):
        return {"success": {k: v.astype(int) for k, v in bench.evaluate(knob_sets, 0).items()}}

    whole = R.run_chunks(tmp_path / "a", "chunk", settings, 1, compute, log=lambda line: None)
    # a run killed after its first chunk: the chunk files are written whole, so only finished ones exist
    calls = []
    R.run_chunks(tmp_path / "b", "chunk", settings[:1], 1, compute, log=lambda line: None)
    first = (tmp_path / "b" / "chunk-00000.json").read_bytes()
    resumed = R.run_chunks(tmp_path / "b", "chunk", settings, 1, lambda ks: calls.append(ks) or compute(ks),
                           log=lambda line: None)
    assert calls == [settings[1:2], settings[2:3]]                     # the finished chunk was not flown again
    assert (tmp_path / "b" / "chunk-00000.json").read_bytes() == first
    strip = [{k: v for k, v in d.items() if k != "wall_s"} for d in resumed]
    assert strip == [{k: v for k, v in d.items() if k != "wall_s"} for d in whole]


# ---- bad input -------------------------------------------------------------------------------------------

def run_script(script, *argv):
    return subprocess.run([sys.executable, str(ROOT / "experiments" / script), *argv], capture_output=True,
                          text=True, timeout=600, cwd=ROOT)


def one_error_line(res, needle):
    assert res.returncode == 2, res.stderr[-2000:]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ttsjax: error: "), res.stderr
    assert needle in lines[0], lines[0]
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize("script, argv, needle", [
    ("robustness.py", ["--prior-knobs", "surrogate.p_follow_hnt"], "unknown knob 'surrogate.p_follow_hnt'"),
    ("sensitivity.py", ["--knobs", "surrogate.bogus=0:1"], "unknown knob 'surrogate.bogus'"),
    ("sensitivity.py", ["--knobs", "surrogate.anchor=nan:1"], "bounds must be finite"),
    ("robustness.py", ["--prior-knobs", "surrogate.anchor=0:nan"], "bounds must be finite"),
    ("robustness.py", ["--tolerance-scale", "nan"], "--tolerance-scale must be a finite number > 0"),
    ("robustness.py", ["--prior-width", "0"], "--prior-width must be in (0, 1]"),
    ("robustness.py", ["--fit-splits", "um,xx"], "--fit-splits: xx"),
])
def test_bad_input_is_one_error_line_and_writes_nothing(tmp_path, script, argv, needle):
    out = tmp_path / "out"
    one_error_line(run_script(script, *argv, "--out", str(out)), needle)
    assert not out.exists()


def test_an_empty_ensemble_is_one_error_line_and_writes_nothing(tmp_path):
    _targets, path = tiny_targets(tmp_path)
    cal = tmp_path / "cal"
    (cal / "generations").mkdir(parents=True)
    (cal / "config.json").write_text(json.dumps({"format": "ttsjax.calibration/1", "episodes_per_split": 64}))
    (cal / "generations" / "gen-00000.json").write_text(json.dumps(
        {"generation": 0, "population": [member(80.0, 10.0, 0.1), member(90.0, 300.0, 0.2)]}))
    out = tmp_path / "out"
    res = run_script("robustness.py", "--calibration", str(cal), "--targets", str(path), "--fit-splits", "ci_ts",
                     "--split", "ci_ts", "--out", str(out))
    one_error_line(res, "empty ensemble: none of the 2 settings screened meets the targets")
    assert not out.exists()


@pytest.mark.slow  # both scripts end to end on ci_ts (~5 compiles each): `pytest -m slow`
def test_scripts_end_to_end_summary_recomputed_from_the_per_setting_file(tmp_path):
    _targets, path = tiny_targets(tmp_path)
    out = tmp_path / "rob"
    common = ["--split", "ci_ts", "--episodes", "4", "--resolution", "8", "--batch-size", "64"]
    res = run_script("robustness.py", *common, "--settings", "2", "--candidates", "6", "--fit-episodes", "4",
                     "--fit-splits", "ci_ts", "--targets", str(path), "--tolerance-scale", "50", "--chunk", "2",
                     "--out", str(out), "--quiet")
    assert res.returncode == 0, res.stderr[-3000:]
    per = json.loads((out / "per_setting.json").read_text())
    summary = {r["name"]: r for r in json.loads((out / "summary.json").read_text())["rows"]}
    chunk = json.loads((out / "effects" / "chunk-00000.json").read_text())
    assert len(per["settings"]) == 2
    for c in R.CONCLUSIONS:
        e = np.array([s["effects"][c.name]["effect"] for s in per["settings"]])
        a = np.array(chunk["success"][c.a.key], float)
        b = np.array(chunk["success"][c.b.key], float)
        np.testing.assert_allclose(e, 100 * (b.mean(1) - a.mean(1)))
        assert summary[c.name]["median"] == pytest.approx(float(np.median(e)))
        assert summary[c.name]["holds"] == pytest.approx(float(np.mean(np.sign(e) == c.claim)))
    for name in ("config.json", "ensemble.json", "summary.md", "robustness.png"):
        assert (out / name).exists()
    before = (out / "per_setting.json").read_text()
    (out / "effects" / "chunk-00000.json").unlink()           # as if killed before its chunk was written
    res = run_script("robustness.py", *common, "--settings", "2", "--candidates", "6", "--fit-episodes", "4",
                     "--fit-splits", "ci_ts", "--targets", str(path), "--tolerance-scale", "50", "--chunk", "2",
                     "--out", str(out), "--quiet")
    assert res.returncode == 0, res.stderr[-3000:]
    assert (out / "per_setting.json").read_text() == before
    sens = tmp_path / "sens"
    res = run_script("sensitivity.py", *common, "--knobs", "surrogate.anchor=0:1", "--out", str(sens), "--quiet")
    assert res.returncode == 0, res.stderr[-3000:]
    rows = json.loads((sens / "effects.json").read_text())["settings"]
    assert [(r["knob"], r["end"]) for r in rows] == [(None, "default"), ("surrogate.anchor", "low"),
                                                     ("surrogate.anchor", "high")]
    assert (sens / "tornado.png").exists() and "neutral operator" in (sens / "summary.md").read_text()
