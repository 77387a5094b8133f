"""`ttsjax compare` (`ttsjax.evaluation.compare`): McNemar's exact p against scipy, the paired bootstrap and the
point differences against a plain NumPy transcription on two real small runs, the JSON shape, and the one-line
errors (different episode sets, a missing or unreadable folder, fewer than two runs, a bad --bootstrap)."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.stats import binomtest
from test_metrics import random_records

from ttsjax import cli
from ttsjax.cli.compare import DEFAULT_BOOTSTRAP as CLI_DEFAULT_BOOTSTRAP
from ttsjax.evaluation import compare as C
from ttsjax.evaluation import results as R

# test_evaluate.py's CLI run (ci_uo, Par 2, Ser 1, rigid, 8², 6 decisions, 2 slots): the same compiled step
RUN = ["run", "--split", "ci_uo", "--par", "2", "--ser", "1", "--engine", "rigid", "--resolution", "8",
       "--max-decisions", "6", "--batch-size", "2", "--quiet"]


def refused(capsys, argv, fragment):
    try:
        rc = cli.main(argv)
    except SystemExit as e:          # argparse's usage errors exit from parse_args
        rc = e.code
    captured = capsys.readouterr()
    assert rc == 2 and "Traceback" not in captured.err + captured.out, captured.err
    last = captured.err.strip().splitlines()[-1]
    assert last.startswith("ttsjax: error: ") and fragment in last, (fragment, last)
    return last


def write_run(folder, records):
    w = R.RunWriter(folder, {"seed": 0}, False, bootstrap=10)
    w.append(records)
    w.finalize()
    return folder


@pytest.mark.parametrize("n01, n10", [(0, 0), (0, 1), (3, 3), (1, 7), (12, 4), (0, 25), (140, 161), (900, 990)])
def test_mcnemar_is_scipy_s_two_sided_binomial_test_on_the_discordant_pairs(n01, n10):
    concordant = 5
    a = np.array([False] * n01 + [True] * n10 + [True] * concordant + [False] * concordant)
    b = np.array([True] * n01 + [False] * n10 + [True] * concordant + [False] * concordant)
    want = 1.0 if n01 + n10 == 0 else binomtest(n01, n01 + n10, 0.5).pvalue
    assert C.mcnemar_p(a, b) == pytest.approx(want, rel=1e-9, abs=1e-300)
    assert C.mcnemar_p(b, a) == C.mcnemar_p(a, b)


def plain(table):
    """{episode id: (SR, OSR, SPL, NE)} from the stored rows, written plainly (the baseline's definitions)."""
    out = {}
    for row in table.to_pylist():
        target, path = np.array(row["target"]), np.array(row["path"])
        wps = np.array(row["waypoints"]).reshape(-1, 3)
        success = row["stop_index"] >= 0 and not row["collision"] and \
            np.linalg.norm(np.array(row["stop_position"]) - target) <= 20.0
        oracle = success or bool(len(wps) and np.any(np.linalg.norm(wps - target, axis=1) <= 20.0))
        shortest = row["reference_length"] - 20.0
        flown = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
        spl = max(0.0, shortest / max(shortest, flown)) if success and shortest > 0 else 0.0
        ne = float(np.linalg.norm(path[-1] - np.array(row["reference_path"])[-1]))
        out[row["episode_id"]] = (float(success), float(oracle), spl, ne)
    return out


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    a, b = tmp_path_factory.mktemp("a"), tmp_path_factory.mktemp("b")
    assert cli.main([*RUN, "--out", str(a / "run")]) == 0
    assert cli.main([*RUN, "--seed", "1", "--out", str(b / "run")]) == 0
    return a / "run", b / "run"


def test_compare_agrees_with_a_plain_numpy_paired_bootstrap(two_runs, capsys):
    a, b = two_runs
    capsys.readouterr()
    assert cli.main(["compare", str(a), str(b), "--json", "--bootstrap", "3000", "--seed", "4"]) == 0
    got = json.loads(capsys.readouterr().out)
    va, vb = (plain(pq.read_table(d / "episodes.parquet")) for d in (a, b))
    ids = sorted(va)
    assert got["runs"] == [str(a), str(b)] and got["n"] == len(ids) == 8
    assert got["protocols"] == [json.loads((d / "config.json").read_text())["protocol"] for d in (a, b)]
    (comp,) = got["comparisons"]
    assert comp["run"] == str(b) and list(comp["metrics"]) == ["SR", "OSR", "SPL", "NE"]
    idx = np.random.default_rng(4).integers(0, len(ids), size=(3000, len(ids)))    # the documented resamples
    for k, name in enumerate(("SR", "OSR", "SPL", "NE")):
        scale = 1.0 if name == "NE" else 100.0
        xa = np.array([va[i][k] for i in ids]) * scale
        xb = np.array([vb[i][k] for i in ids]) * scale
        m = comp["metrics"][name]
        assert set(m) == {"a", "b", "diff", "ci", "p"}
        assert m["a"] == pytest.approx(xa.mean(), abs=1e-9) and m["b"] == pytest.approx(xb.mean(), abs=1e-9)
        assert m["diff"] == m["b"] - m["a"]                                   # the point difference, exactly
        if name in ("SR", "OSR"):                                             # k / n * 100: exact
            assert (m["a"], m["b"]) == (xa.mean(), xb.mean())
        lo, hi = np.percentile((xb - xa)[idx].mean(axis=1), [2.5, 97.5])
        assert abs(m["ci"][0] - lo) <= 1.0 and abs(m["ci"][1] - hi) <= 1.0, (name, m["ci"], lo, hi)
        assert m["ci"][0] <= m["diff"] + 1e-9 and m["diff"] - 1e-9 <= m["ci"][1]
        want_p = binomtest(int(np.sum((xa == 0) & (xb > 0))), int(np.sum((xa > 0) != (xb > 0))), 0.5).pvalue \
            if np.any((xa > 0) != (xb > 0)) else 1.0
        assert m["p"] == (pytest.approx(want_p) if name in ("SR", "OSR") else None)
    assert any(va[i] != vb[i] for i in ids)                      # the two seeds did fly differently


def test_the_table_and_three_runs(two_runs, capsys):
    a, b = two_runs
    capsys.readouterr()
    assert cli.main(["compare", str(a), str(b), str(a)]) == 0
    text = capsys.readouterr().out
    assert text.count("paired episodes") == 2 and "SR %" in text and "NE m" in text and "streams crn" in text
    result = C.compare_runs([a, b, a], bootstrap=50)
    assert [c["run"] for c in result["comparisons"]] == [str(b), str(a)]
    same = result["comparisons"][1]["metrics"]
    assert all(m["diff"] == 0 and m["ci"] == [0.0, 0.0] for m in same.values())
    assert same["SR"]["p"] == same["OSR"]["p"] == 1.0
    assert C.DEFAULT_BOOTSTRAP == CLI_DEFAULT_BOOTSTRAP


def test_different_episode_sets_name_the_missing_ids(tmp_path, capsys):
    records = random_records(12, seed=2)
    a = write_run(tmp_path / "a", records)
    b = write_run(tmp_path / "b", records[:4] + random_records(14, seed=3)[12:])   # ep12, ep13 are new
    last = refused(capsys, ["compare", str(a), str(b)], "different episodes")
    assert f"8 episode(s) of {a} missing from {b} (ep10, ep11, ep4, ep5, ep6, ...)" in last
    assert f"2 episode(s) of {b} missing from {a} (ep12, ep13)" in last
    c = write_run(tmp_path / "c", records[:11])
    last = refused(capsys, ["compare", str(a), str(a), str(c)], "different episodes")
    assert last.endswith(f"1 episode(s) of {a} missing from {c} (ep11)") and "missing from " + str(a) not in last


def test_bad_runs_and_options_are_one_line_errors(tmp_path, capsys):
    a = write_run(tmp_path / "a", random_records(5, seed=1))
    refused(capsys, ["compare", str(a)], "at least two runs, got 1")
    refused(capsys, ["compare", str(a), str(tmp_path / "nope")], f"run folder {tmp_path / 'nope'} does not exist")
    (tmp_path / "file").write_text("x")
    refused(capsys, ["compare", str(a), str(tmp_path / "file")], "not a run folder")
    (tmp_path / "empty").mkdir()
    refused(capsys, ["compare", str(a), str(tmp_path / "empty")], "holds no episodes")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "episodes.parquet").write_bytes(b"not parquet")
    refused(capsys, ["compare", str(a), str(broken)], f"cannot read the episodes of {broken}")
    for value in ("0", "-3", "many"):
        refused(capsys, ["compare", str(a), str(a), "--bootstrap", value], "--bootstrap")
    refused(capsys, ["compare", str(a), str(a), "--seed", "-1"], "--seed must be in [0, 4294967295]")
    with pytest.raises(C.CompareError, match="--bootstrap must be a positive integer"):
        C.compare_runs([a, a], bootstrap=0)
