"""The results folder: round trip, atomic writes, resume, config checks, columns."""

import json
import os

import numpy as np
import pyarrow.parquet as pq
import pytest
from test_metrics import random_records

from ttsjax.evaluation import metrics as M
from ttsjax.evaluation import results as R

CONFIG = {"proposer": "surrogate", "par": 3, "ser": 2, "weights": [0.5, 0.3, 0.2], "seed": 0, "notes": "x"}
RECORDS = random_records(30, seed=11)


def decisions_for(records, rounds=2, n=3, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for r in records:
        for step, w in enumerate(r.waypoints):
            out.append(R.DecisionRecord(
                episode_id=r.episode_id, step=step, position=r.path[min(step, len(r.path) - 1)],
                candidates=rng.normal(size=(rounds, n, 3)), scores={t: rng.random(n) for t in R.SCORE_TERMS},
                chosen=int(rng.integers(n)), waypoint=w, tokens=int(rng.integers(100)),
                stop=step == r.stop_index))
    return out


def write_run(out, records=RECORDS, batch=10, **kw):
    w = R.RunWriter(out, CONFIG, False, bootstrap=200, **kw)
    for i in range(0, len(records), batch):
        w.append(records[i : i + batch], decisions_for(records[i : i + batch]))
    return w


def test_round_trip_and_columns(tmp_path):
    write_run(tmp_path).finalize()
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "config.json", "decisions", "decisions.parquet", "episodes", "episodes.parquet", "metrics.json"]
    assert not list((tmp_path / "episodes").iterdir()) and not list((tmp_path / "decisions").iterdir())
    eps, dec, metrics = R.read_run(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text()) == {**CONFIG, "format": R.RUN_FORMAT}
    for col in ("episode_id", "split", "difficulty", "success", "oracle_success", "collision", "termination",
                "ne", "spl", "tokens", "decisions", "target", "path", "waypoints", "reference_path",
                "stop_index", "stop_position", "reference_length"):
        assert col in eps.column_names, col
    for col in ("episode_id", "step", "position", "candidates", "score_total", "score_safety",
                "score_alignment", "score_progress", "chosen", "waypoint", "tokens"):
        assert col in dec.column_names, col
    assert eps.num_rows == len(RECORDS) and dec.num_rows == sum(len(r.waypoints) for r in RECORDS)
    back = R.records_from_table(eps)
    for a, b in zip(RECORDS, back, strict=True):
        for f in ("path", "waypoints", "reference_path", "target"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
        assert (a.episode_id, a.stop_index, a.termination, a.collision) == (
            b.episode_id, b.stop_index, b.termination, b.collision)
    expect = M.compute_metrics(RECORDS, bootstrap=200)
    assert M.compute_metrics(back, bootstrap=200) == expect
    assert metrics == json.loads(json.dumps(expect))
    # the stored metrics against a plain NumPy recomputation from the stored columns (not compute_metrics)
    col = {c: np.asarray(eps.column(c).to_pylist()) for c in ("split", "success", "oracle_success", "ne", "spl")}
    for split in ["all", *sorted(set(col["split"]))]:
        sel = np.ones(len(col["split"]), bool) if split == "all" else col["split"] == split
        m = metrics[split]
        assert m["SR"] == pytest.approx(100 * col["success"][sel].mean())
        assert m["OSR"] == pytest.approx(100 * np.logical_or(col["oracle_success"], col["success"])[sel].mean())
        assert m["NE"] == pytest.approx(col["ne"][sel].mean())
        assert m["SPL"] == pytest.approx(100 * col["spl"][sel].mean())
        assert m["SR_n"] == sel.sum()
    row = dec.slice(0, 1).to_pylist()[0]
    first = decisions_for(RECORDS[:10])[0]
    np.testing.assert_allclose(row["candidates"], first.candidates)
    np.testing.assert_allclose(row["score_total"], first.scores["total"])


def test_decisions_from_arrays_matches_records():
    rng = np.random.default_rng(0)
    b, s, r, n = 2, 4, 2, 3
    active = np.array([[1, 1, 1, 0], [1, 1, 0, 0]], bool)
    pos, wp = rng.normal(size=(b, s, 3)), rng.normal(size=(b, s, 3))
    cand = rng.normal(size=(b, s, r, n, 3))
    scores = {t: rng.normal(size=(b, s, n)) for t in R.SCORE_TERMS}
    chosen, tokens = rng.integers(0, n, (b, s)), rng.integers(0, 100, (b, s))
    table = R.decisions_from_arrays(["a", "b"], active, pos, cand, scores, chosen, wp, tokens)
    recs = [R.DecisionRecord(["a", "b"][i], j, pos[i, j], cand[i, j], {t: scores[t][i, j] for t in scores},
                             int(chosen[i, j]), wp[i, j], int(tokens[i, j]))
            for i in range(b) for j in range(s) if active[i, j]]
    assert table.to_pylist() == R.decisions_table(recs).to_pylist()


def test_readable_mid_run(tmp_path):
    w = write_run(tmp_path, RECORDS[:20], consolidate_every=0)
    assert not (tmp_path / "episodes.parquet").exists()
    eps, dec, metrics = R.read_run(tmp_path)
    assert eps.num_rows == 20 and metrics is None
    assert w.done_episode_ids() == {r.episode_id for r in RECORDS[:20]}


def test_crash_mid_write_keeps_previous_file(tmp_path, monkeypatch):
    write_run(tmp_path, RECORDS[:10]).finalize()
    before = (tmp_path / "episodes.parquet").read_bytes()
    metrics_before = (tmp_path / "metrics.json").read_text()

    def broken_write(table, where, **kw):
        with open(where, "wb") as fh:
            fh.write(b"PAR1 half a file")
        raise OSError("disk full")

    monkeypatch.setattr(R.pq, "write_table", broken_write)
    w = R.RunWriter(tmp_path, CONFIG, True, bootstrap=200)
    with pytest.raises(OSError, match="disk full"):
        w.consolidate()
    monkeypatch.undo()
    assert (tmp_path / "episodes.parquet").read_bytes() == before
    assert (tmp_path / "metrics.json").read_text() == metrics_before
    assert not list(tmp_path.rglob(".*.tmp-*"))
    assert pq.read_table(tmp_path / "episodes.parquet").num_rows == 10

    def half_json(tmp):
        tmp.write_text('{"all": {"SR"')
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        R.atomic_write(tmp_path / "metrics.json", half_json)
    assert (tmp_path / "metrics.json").read_text() == metrics_before


def test_resume_skips_finished_and_drops_uncommitted_decisions(tmp_path):
    w = write_run(tmp_path, RECORDS[:20], consolidate_every=0)  # "killed": never finalized
    del w
    # a batch killed between its decisions part and its episodes part
    orphan = R.decisions_table(decisions_for(RECORDS[20:]))
    R.write_parquet(tmp_path / "decisions" / "part-00002.parquet", orphan)
    w = R.RunWriter(tmp_path, {**CONFIG, "notes": "resumed"}, True, bootstrap=200, consolidate_every=0)
    done = w.done_episode_ids()
    assert done == {r.episode_id for r in RECORDS[:20]}
    assert not (tmp_path / "decisions" / "part-00002.parquet").exists()
    todo = [r for r in RECORDS if r.episode_id not in done]
    w.append(todo, decisions_for(todo))
    with pytest.raises(ValueError, match="already written"):
        w.append(RECORDS[:1])
    w.finalize()
    eps, dec, metrics = R.read_run(tmp_path)
    assert sorted(eps.column("episode_id").to_pylist()) == sorted(r.episode_id for r in RECORDS)
    assert dec.num_rows == sum(len(r.waypoints) for r in RECORDS)
    assert metrics["all"]["n"] == len(RECORDS)
    # resuming a finished run, and a crash after consolidation but before the parts were removed
    w = R.RunWriter(tmp_path, CONFIG, True, bootstrap=200)
    assert w.done_episode_ids() == {r.episode_id for r in RECORDS}
    R.write_parquet(tmp_path / "episodes" / "part-00009.parquet", R.episodes_table(RECORDS[:5]))
    assert R.read_run(tmp_path)[0].num_rows == len(RECORDS)


def test_resume_with_different_config_is_refused(tmp_path):
    write_run(tmp_path, RECORDS[:10]).finalize()
    with pytest.raises(R.ConfigMismatchError, match="par") as err:
        R.RunWriter(tmp_path, {**CONFIG, "par": 1}, True)
    assert "ser" not in str(err.value)
    with pytest.raises(R.ConfigMismatchError, match="weights"):
        R.RunWriter(tmp_path, {**CONFIG, "weights": [0.5, 0.5, 0.0]}, True)
    with pytest.raises(R.ConfigMismatchError, match="extra_key"):
        R.RunWriter(tmp_path, {**CONFIG, "extra_key": 1}, True)
    with pytest.raises(FileExistsError):
        R.RunWriter(tmp_path, CONFIG, False)
    R.RunWriter(tmp_path, {**CONFIG, "weights": (0.5, 0.3, 0.2)}, True)  # tuple == list in JSON
    fresh = R.RunWriter(tmp_path, CONFIG, False, overwrite=True)
    assert fresh.done_episode_ids() == set() and not (tmp_path / "episodes.parquet").exists()


def test_differences_are_dotted_and_ignore_keys():
    a = {"scoring": {"w_obs": 0.5, "alpha": 10}, "out_dir": "a", "seed": 0}
    b = {"scoring": {"w_obs": 0.4, "alpha": 10}, "out_dir": "b", "seed": 0}
    assert R.config_differences(a, b) == ["scoring.w_obs"]
    assert R.config_differences(a, b, ignore=("out_dir", "scoring")) == []


def test_extra_columns_and_context_manager(tmp_path):
    with R.RunWriter(tmp_path, CONFIG, False, bootstrap=50, consolidate_every=0) as w:
        w.append(RECORDS[:3], (), extra={"scene": ["tiny"] * 3})
    eps, dec, metrics = R.read_run(tmp_path)
    assert eps.column("scene").to_pylist() == ["tiny"] * 3 and dec.num_rows == 0
    assert metrics["all"]["n"] == 3


# ---- the commit protocol, the folder check, the lock (issue 12) -------------------------------------------

def test_a_kill_between_the_consolidated_files_duplicates_nothing(tmp_path, monkeypatch):
    """Consolidation killed after decisions.parquet and before episodes.parquet (issue 12, item 1): the
    decisions of the staged batches are in decisions.parquet and in their parts; each counts once."""
    w = write_run(tmp_path, RECORDS[:10], batch=5)                  # consolidated
    write = R.write_parquet

    def killed_before_episodes(path, table):
        if path.name == "episodes.parquet":
            raise KeyboardInterrupt
        write(path, table)

    monkeypatch.setattr(R, "write_parquet", killed_before_episodes)
    with pytest.raises(KeyboardInterrupt):
        w.append(RECORDS[10:20], decisions_for(RECORDS[10:20]))
    monkeypatch.undo()
    w.close()
    n_dec = sum(len(r.waypoints) for r in RECORDS[:20])
    assert pq.read_table(tmp_path / "decisions.parquet").num_rows == n_dec   # the state the issue describes
    eps, dec, _ = R.read_run(tmp_path)
    assert eps.num_rows == 20 and dec.num_rows == n_dec
    w = R.RunWriter(tmp_path, CONFIG, True, bootstrap=200)
    todo = [r for r in RECORDS if r.episode_id not in w.done_episode_ids()]
    w.append(todo, decisions_for(todo))
    w.finalize()
    eps, dec, metrics = R.read_run(tmp_path)
    keys = list(zip(dec.column("episode_id").to_pylist(), dec.column("step").to_pylist()))
    assert eps.num_rows == len(RECORDS) and len(keys) == len(set(keys)) == sum(len(r.waypoints) for r in RECORDS)
    assert metrics["all"]["n"] == len(RECORDS)


def test_a_folder_that_holds_no_run_is_refused_before_anything_is_written(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "metrics.json").write_text('{"my": "numbers"}')
    with pytest.raises(R.RunFolderError, match=r"mine is not empty and holds no ttsjax run \(metrics.json"):
        R.RunWriter(mine, CONFIG, False)
    assert [p.name for p in mine.iterdir()] == ["metrics.json"]
    assert (mine / "metrics.json").read_text() == '{"my": "numbers"}'
    stray = tmp_path / "stray"
    stray.mkdir()
    (stray / "decisions.parquet").write_text("not parquet")
    for resume, overwrite in ((False, False), (True, False), (False, True)):
        with pytest.raises(R.RunFolderError, match="decisions.parquet is not a run's file"):
            R.RunWriter(stray, CONFIG, resume, overwrite=overwrite)
    assert [p.name for p in stray.iterdir()] == ["decisions.parquet"]
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.json").write_text('{"someone": "else"}')
    with pytest.raises(R.RunFolderError, match="config.json is not a run's"):
        R.RunWriter(other, CONFIG, True)
    assert R.check_run_folder(tmp_path / "absent") is False and not (tmp_path / "absent").exists()


def test_out_that_cannot_hold_a_run_is_a_clear_error_and_leaves_nothing(tmp_path):
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(R.RunFolderError, match="a_file is a file, not a folder"):
        R.RunWriter(tmp_path / "a_file", CONFIG, False)
    with pytest.raises(R.RunFolderError, match="a_file is a file, not a folder"):
        R.RunWriter(tmp_path / "a_file" / "run", CONFIG, False)
    with pytest.raises(R.RunFolderError, match="cannot write in /proc"):     # a place nobody can write
        R.RunWriter("/proc/ttsjax-test/run", CONFIG, False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into any folder")
def test_an_unwritable_folder_is_a_clear_error(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    try:
        with pytest.raises(R.RunFolderError, match="cannot write in"):
            R.RunWriter(locked / "run", CONFIG, False)
    finally:
        locked.chmod(0o700)


def test_a_failed_start_leaves_a_folder_the_corrected_rerun_takes(tmp_path):
    """A start that committed no episode (it failed, or was killed) does not block the rerun, whatever its
    flags; a folder with committed episodes still needs resume or overwrite."""
    R.RunWriter(tmp_path, {**CONFIG, "par": 9}, False).close()
    w = R.RunWriter(tmp_path, CONFIG, False, bootstrap=200)
    assert json.loads((tmp_path / "config.json").read_text())["par"] == CONFIG["par"]
    w.append(RECORDS[:2], decisions_for(RECORDS[:2]))
    w.close()
    with pytest.raises(FileExistsError, match="holds a run"):
        R.RunWriter(tmp_path, CONFIG, False)


def test_a_second_writer_on_a_folder_is_refused(tmp_path):
    first = R.RunWriter(tmp_path, CONFIG, False, bootstrap=200, consolidate_every=0)
    first.append(RECORDS[:5], decisions_for(RECORDS[:5]))
    with pytest.raises(R.RunFolderError, match="being written by another process"):
        R.RunWriter(tmp_path, CONFIG, True)
    assert len(R.part_files(tmp_path / "episodes")) == 1          # the refused writer deleted nothing
    first.finalize()
    assert not (tmp_path / R.LOCK_NAME).exists()
    second = R.RunWriter(tmp_path, CONFIG, True, bootstrap=200)
    assert second.done_episode_ids() == {r.episode_id for r in RECORDS[:5]}
    second.close()


def test_a_run_written_before_the_format_marker_resumes(tmp_path):
    write_run(tmp_path, RECORDS[:10]).finalize()
    cfg = tmp_path / "config.json"
    cfg.write_text(json.dumps(CONFIG))                               # an old run: no "format"
    w = R.RunWriter(tmp_path, CONFIG, True, bootstrap=200)
    assert len(w.done_episode_ids()) == 10 and json.loads(cfg.read_text())["format"] == R.RUN_FORMAT
    w.close()


def test_cli_out_errors_exit_2_without_traceback_or_files(tmp_path, capsys):
    from ttsjax import cli

    (tmp_path / "a_file").write_text("x")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "metrics.json").write_text("{}")
    for out, message in ((tmp_path / "a_file", "a_file is a file, not a folder"),
                         ("/proc/ttsjax-test", "cannot write in /proc"),
                         (tmp_path / "mine", "metrics.json is not a run's file")):
        assert cli.main(["run", "--split", "ci_ts", "--episodes", "2", "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("ttsjax: error: ") and message in err and "Traceback" not in err
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*")) == [
        "a_file", "mine", "mine/metrics.json"]


def test_ttsjax_run_on_a_folder_another_process_is_writing_is_refused(tmp_path, capsys):
    """Through the CLI, with --overwrite (the worst case): one `ttsjax: error:` line, exit 2, and the writer's
    committed part, config and lock untouched."""
    from ttsjax import cli

    out = tmp_path / "run"
    first = R.RunWriter(out, CONFIG, False, bootstrap=200, consolidate_every=0)
    first.append(RECORDS[:5], decisions_for(RECORDS[:5]))
    files = lambda: {p.relative_to(out).as_posix(): p.read_bytes() for p in out.rglob("*") if p.is_file()}  # noqa: E731
    before = files()
    rc = cli.main(["run", "--split", "ci_ts", "--episodes", "2", "--engine", "rigid", "--resolution", "8",
                   "--out", str(out), "--overwrite", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].startswith("ttsjax: error: ") and "being written by another process" in err
    assert files() == before
    first.finalize()
    assert R.committed_ids(out) == {r.episode_id for r in RECORDS[:5]}
