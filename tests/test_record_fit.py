"""`ttsjax calibrate --from-record`: the estimators on synthetic data with a known answer (fast), bad run
folders (fast), and the whole recipe (slow): hidden non-default surrogate knobs behind a loopback server ->
`ttsjax run --vlm openai` (the real client and record) -> `ttsjax calibrate --from-record` -> each knob back
within its tolerance, and the malformed replies and responses without usage counted and excluded.

Tolerances (the slow test): |estimate - hidden| <= 3 bootstrap standard errors (the 95 % interval's half-width
/ 1.96, times 3), and the interval itself must be informative (half-width below a stated bound), so a knob
the data cannot pin down fails instead of passing with a huge interval. The run is deterministic (the server's
draws are keyed by the request seeds), so the test is too.
"""

import json
import math
import sys

import numpy as np
import pytest

from ttsjax import cli
from ttsjax.calibrate import record_fit


def _synthetic(rng, n, p):
    """Features drawn from the mixture `case_likelihoods` describes, with parameters p."""
    d = 2
    f = {"px_t": np.exp(rng.uniform(0, 4.5, n)), "vf_t": rng.choice([0.0, 0.5, 1.0], n, p=[0.2, 0.2, 0.6]),
         "px_d": np.exp(rng.uniform(0, 4, (n, d))), "vf_d": rng.choice([0.0, 1.0], (n, d)),
         "sim_d": rng.choice([0.3, 1.0], (n, d)), "valid_d": rng.random((n, d)) < 0.7,
         "theta_t": rng.uniform(-np.pi, np.pi, n), "theta_d": rng.uniform(-np.pi, np.pi, (n, d)),
         "theta_b": rng.uniform(-np.pi, np.pi, n), "theta_h": rng.uniform(-np.pi, np.pi, n),
         "hint": rng.choice(np.array(["none", "cruise", "left", "take off"], object), n), "h": np.full(n, 8.0),
         "dz": np.zeros(n)}
    rho = record_fit.recognised(f["px_t"], f["vf_t"], p["recog_px50"], p["recog_px_scale"])
    q = p["p_confuse"] * f["sim_d"] * record_fit.recognised(f["px_d"], f["vf_d"], p["recog_px50"],
                                                             p["recog_px_scale"]) * f["valid_d"]
    phi = np.zeros(n)
    for i in range(n):
        taken = np.flatnonzero(rng.random(d) < q[i])
        if rng.random() < p["p_other"]:
            phi[i] = rng.uniform(-np.pi, np.pi)
        elif len(taken):
            phi[i] = f["theta_d"][i, rng.choice(taken)] + p["bearing_noise"] * rng.normal()
        elif rng.random() < rho[i]:
            phi[i] = f["theta_t"][i] + p["bearing_noise"] * rng.normal()
        elif f["hint"][i] != "none" and rng.random() < p["p_follow_hint"]:
            if f["hint"][i] == "take off":
                f["h"][i], f["dz"][i] = 0.0, 6.0
            phi[i] = f["theta_h"][i] + p["sigma_hint"] * rng.normal()
        else:
            phi[i] = f["theta_b"][i] + p["blind_bearing_noise"] * rng.normal()
    f["phi"] = record_fit.wrap_angle(phi)
    return f


def test_mixture_recovers_known_parameters():
    p = {"bearing_noise": 0.12, "blind_bearing_noise": 0.4, "sigma_hint": 0.03, "p_other": 0.05,
         "p_follow_hint": 0.45, "recog_px50": 9.0, "recog_px_scale": 0.4, "p_confuse": 0.5}
    f = _synthetic(np.random.default_rng(3), 4000, p)
    got = record_fit.fit_mixture(f)
    # standard errors at n = 4000 (a few hundred to a couple of thousand replies per case): sigma / sqrt(2 n_case)
    # ~0.003-0.01 rad, proportions ~0.02; the tolerances are ~3-4 of them (px50 and the curve's width: the
    # recognition curve is read through a mixture, a looser 20 %)
    assert abs(got["bearing_noise"] - 0.12) < 0.015
    assert abs(got["blind_bearing_noise"] - 0.4) < 0.03
    assert abs(got["p_follow_hint"] - 0.45) < 0.05
    assert abs(got["p_other"] - 0.05) < 0.02
    assert abs(got["recog_px50"] / 9.0 - 1) < 0.2
    assert abs(got["recog_px_scale"] / 0.4 - 1) < 0.3
    assert abs(got["p_confuse"] - 0.5) < 0.12


def test_censored_steps_and_drop_recover_known_values():
    rng = np.random.default_rng(0)
    h = np.minimum(6.0 * np.exp(0.3 * rng.normal(size=3000)), 9.0)   # ~9 % censored at the 9 m cap
    assert record_fit.step_cap(h) == pytest.approx(9.0)
    median, sigma = record_fit.fit_steps(h, 9.0)
    assert abs(median - 6.0) < 0.1 and abs(sigma - 0.3) < 0.02     # se: 0.03 m, 0.004
    naive = float(np.std(np.log(h)))
    assert naive < 0.29                                           # the censoring the fit undoes
    drop = 0.45 * (1 + 0.5 * rng.normal(size=2000))
    assert abs(record_fit.fit_drop(drop) - 0.45) < 0.02            # se ~0.005 m


def test_refinement_shares_and_slope():
    rng = np.random.default_rng(1)
    rows = []
    for g in range(300):
        m = rng.normal(size=3) * 4
        for _ in range(3):
            plan = m + rng.normal(size=3) * 3
            u = rng.random()
            if u < 0.3:
                body = plan.copy()
            elif u < 0.4:
                body = 0.5 * plan
            else:
                body = 0.6 * plan + 0.4 * (m + rng.normal(size=3) * 3)
            rows.append({"episode_id": "e", "step": g, "round": 1, "plan": np.round(plan, 2),
                         "body": np.round(body, 3)})
    s = record_fit.refinement_stats(rows)
    assert abs(s["p_keep_or_shorten"] - 0.4) < 0.05
    assert abs(s["anchor_slope"] - 0.6) < 0.05


def test_bad_run_folders_are_one_line_errors(tmp_path, capsys):
    assert cli.main(["calibrate", "--from-record", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ttsjax: error:") and "not a folder" in err and err.count("\n") == 1
    assert cli.main(["calibrate", "--from-record", str(tmp_path)]) == 2
    assert "not a ttsjax run folder" in capsys.readouterr().err
    (tmp_path / "config.json").write_text(json.dumps({"format": "ttsjax.run/1", "vlm": None}))
    assert cli.main(["calibrate", "--from-record", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "has no VLM record" in err and "Traceback" not in err
    assert cli.main(["calibrate", "--from-record", str(tmp_path), "--record", str(tmp_path / "x.jsonl.gz")]) == 2
    assert "x.jsonl.gz does not exist" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json"]     # nothing written


# ---- the recipe end to end (slow) ---------------------------------------------------------------------------

# the server's hidden knobs (every other knob at its default). recog_px50 5 (default 12) so that enough replies
# see the target for bearing_noise; its own value and p_confuse are reported but not identified at this size
HIDDEN = {"bearing_noise": 0.1, "blind_bearing_noise": 0.35, "p_follow_hint": 0.5, "step_median": 6.0,
          "step_sigma": 0.25, "down_bias": 1.6, "p_avoid": 0.3, "recog_px50": 5.0}
# recovered knob -> bound on its 95 % interval's half-width (an estimate this loose says nothing about the knob)
INFORMATIVE = {"bearing_noise": 0.06, "blind_bearing_noise": 0.12, "p_follow_hint": 0.2, "step_median": 1.0,
               "step_sigma": 0.1, "down_bias": 0.6, "p_avoid": 0.12}


def _recipe(tmp_path, splits, n, decisions, bootstrap):
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from vlm_server import ScriptedServer

    from ttsjax.calibrate.surrogate_server import SurrogateReplier
    from ttsjax.policy.proposers import SurrogateParams
    from ttsjax.world.episodes import load_split

    eps = [e for s in splits.split(",") for e in load_split(s)[:n]]
    replier = SurrogateReplier(eps, SurrogateParams(**HIDDEN), resolution=16)
    sent = {"no_usage": 0, "garbled": 0}

    def response(body, count):          # every 13th response has no usage, every 17th a reply with no waypoint
        if count % 13 and count % 17:
            return None
        k = int(body.get("n", 1))
        texts = [replier.reply(body, i) if count % 17 else "I cannot see the target." for i in range(k)]
        sent["no_usage" if count % 13 == 0 else "garbled"] += k
        out = {"choices": [{"index": i, "message": {"role": "assistant", "content": t}} for i, t in enumerate(texts)]}
        if count % 13:
            out["usage"] = {"prompt_tokens": 100, "completion_tokens": 10 * k}
        return out

    run = tmp_path / "run"
    with ScriptedServer(reply=replier.reply, response=response) as server:
        rc = cli.main(["run", "--split", splits, "--episodes", str(n), "--par", "3", "--ser", "2",
                       "--engine", "rigid", "--resolution", "16", "--max-decisions", str(decisions),
                       "--batch-size", "8", "--quiet", "--image-source", "depth", "--image-size", "64",
                       "--vlm", "openai", "--base-url", server.url, "--model", "hidden-surrogate",
                       "--max-concurrency", "4", "--timeout", "60", "--out", str(run)])
    assert rc == 0
    rc = cli.main(["calibrate", "--from-record", str(run), "--bootstrap", str(bootstrap), "--quiet"])
    assert rc == 0
    report = json.loads((run / "record_fit" / "record_fit.json").read_text())
    return report, sent


def _check(report, sent, names, loosen=1.0):
    ex = report["excluded"]
    assert ex["usage_missing"] == sent["no_usage"] > 0 and ex["no_waypoint"] == sent["garbled"] > 0
    for name in names:
        hidden = HIDDEN[name]
        e = report["estimates"][name]
        assert e["ci"] is not None, (name, e)
        lo, hi = e["ci"]
        se = (hi - lo) / (2 * 1.96)
        assert (hi - lo) / 2 < INFORMATIVE[name] * loosen, (name, e)
        assert abs(e["value"] - hidden) <= max(3 * se, 1e-3), (name, hidden, e)


@pytest.mark.slow
def test_recipe_recovers_hidden_knobs(tmp_path):
    """16 episodes (ci_ts + ci_uo), up to 30 decisions, Par 3, Ser 2: ~450 first-pass replies in the fit."""
    report, sent = _recipe(tmp_path, "ci_ts,ci_uo", 8, 30, 100)
    _check(report, sent, INFORMATIVE)
    knobs = json.loads((tmp_path / "run" / "record_fit" / "fitted_knobs.json").read_text())["surrogate"]
    assert math.isclose(knobs["down_bias"] * knobs["notice_factor"], report["estimates"]["drop"]["value"],
                        rel_tol=1e-6)
    assert set(INFORMATIVE) <= set(knobs)
    # the recognition curve's px50 is in pixels of the record's 64-px images: written with vlm_px 64, or neither
    assert ("recog_px50" in knobs) == (knobs.get("vlm_px") == 64.0)
    # not identified here: a wide interval, and kept out of the knob file when its case is rare
    assert report["estimates"]["p_confuse"]["cases"] < 30 and "p_confuse" not in knobs


def test_recipe_small(tmp_path):
    """The same recipe at a small size (the 8 ci_ts episodes, 10 decisions, 30 bootstrap draws): the knobs of
    the commonest cases (blind and hinted replies, refinements), intervals twice as loose allowed. (Fewer
    episodes make the bootstrap over episodes itself unreliable: 4 clusters understate the sampling error.)"""
    report, sent = _recipe(tmp_path, "ci_ts", 8, 10, 30)
    _check(report, sent, ["blind_bearing_noise", "p_follow_hint", "p_avoid"], loosen=2.0)
    # the detector the recorded run flew with goes into the knob file: the stand-in meets the same detector
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    detector = json.loads((tmp_path / "run" / "record_fit" / "fitted_knobs.json").read_text())["detector"]
    assert detector["detect_prob"] == pytest.approx(config["detect_prob"]) and len(detector) >= 3
    assert detector["px50"] == pytest.approx(config["detector_params"]["px50"])
