"""`ttsjax run --vlm openai` end to end against a scripted loopback server, the replay of its record, and a
server that goes away: the run stops cleanly, keeps what finished, and resumes."""

import json

import pyarrow.parquet as pq
from vlm_server import ScriptedServer

from ttsjax import cli

ARGS = ["run", "--split", "ci_ts", "--episodes", "2", "--par", "2", "--ser", "2", "--engine", "rigid",
        "--resolution", "8", "--max-decisions", "3", "--batch-size", "2", "--quiet", "--image-source", "depth",
        "--image-size", "32", "--timeout", "2", "--max-retries", "1"]


def test_cli_with_a_server_then_replay(tmp_path, capsys):
    with ScriptedServer() as server:
        rc = cli.main(ARGS + ["--vlm", "openai", "--base-url", server.url, "--model", "scripted",
                              "--out", str(tmp_path / "live")])
        assert rc == 0, capsys.readouterr().err
        assert len(server.requests) > 0
    printed = capsys.readouterr().out
    assert "(Par 2, Ser 2)" in printed
    live = pq.read_table(tmp_path / "live" / "episodes.parquet").to_pylist()
    assert all(r["tokens"] > 0 for r in live)
    record = tmp_path / "live" / "vlm_calls.jsonl.gz"
    assert record.exists()
    rc = cli.main(ARGS + ["--vlm", "replay", "--replay", str(record), "--out", str(tmp_path / "replay")])
    assert rc == 0, capsys.readouterr().err
    replay = pq.read_table(tmp_path / "replay" / "episodes.parquet").to_pylist()
    key = lambda rows: sorted((r["episode_id"], json.dumps(r["waypoints"])) for r in rows)  # noqa: E731
    assert key(live) == key(replay)


def test_server_gone_stops_cleanly(tmp_path, capsys):
    server = ScriptedServer()
    url = server.url
    server.stop()
    rc = cli.main(ARGS + ["--vlm", "openai", "--base-url", url, "--model", "scripted", "--out", str(tmp_path / "r")])
    assert rc == 3
    assert "--resume" in capsys.readouterr().err


def test_server_going_away_mid_run_keeps_finished_episodes_and_resumes(tmp_path):
    import pytest

    from ttsjax.evaluation import loop as EV
    from ttsjax.policy.proposers import ProposerUnavailable
    from ttsjax.policy.vlm.proposer import OpenAIProposer
    from ttsjax.world import episodes

    eps = episodes.load_split("ci_ts")[:2]
    config = EV.EvalConfig(p_max=2, s_max=1, engine="rigid", resolution=8, max_decisions=3, batch_size=1)
    fast = dict(image_source="depth", image_size=16, timeout=1.0, max_retries=1)
    # The server goes away right after the first episode's last request: with one slot, every request of the
    # first episode comes before any of the second's, so counting them in a healthy run of the first episode
    # alone makes the cut deterministic (stopping it from the progress callback raced the background part
    # writer, whose commit may be reported only after the second episode has finished).
    with ScriptedServer() as healthy:
        EV.evaluate(eps[:1], config, host_proposer=OpenAIProposer(healthy.url, "m", **fast))
        first_episode_requests = len(healthy.requests)
    assert first_episode_requests >= 1
    server = ScriptedServer()

    def go_away_after_first_episode(k):
        if k > first_episode_requests:
            server.stop()   # this request's connection too: the client sees the server vanish mid-request
        return 0.0

    server.delay = go_away_after_first_episode
    with pytest.raises(ProposerUnavailable):
        EV.evaluate(eps, config, out_dir=tmp_path, host_proposer=OpenAIProposer(server.url, "m", **fast))
    assert pq.read_table(tmp_path / "episodes.parquet").num_rows == 1
    with ScriptedServer() as again:
        recs, _, timing = EV.evaluate(eps, config, out_dir=tmp_path, resume=True,
                                      host_proposer=OpenAIProposer(again.url, "m", **fast))
    assert timing["episodes"] == 1
    ids = pq.read_table(tmp_path / "episodes.parquet").column("episode_id").to_pylist()
    assert sorted(ids) == sorted(e.episode_id for e in eps)


def test_kill_9_mid_run_then_resume_replay_and_counts(tmp_path, capsys):
    """Issue 12, items 2 and 4: `--vlm openai` killed -9 in its second batch (the server holds request 21,
    after the first batch's at most 18), resumed, then: the record reads with any gzip reader, `--vlm
    replay` of it reproduces the episodes, metrics.json's "vlm" counts equal those recomputed from the record
    and cover every decision of every episode, and a refused rerun changes none of it."""
    import gzip
    import os
    import signal
    import subprocess
    import sys
    import threading
    import time

    from ttsjax.evaluation import results
    from ttsjax.policy.vlm import store, tally

    released = threading.Event()

    def hold(k):
        if k > 20:
            released.wait(120)  # bounded; set once the run is killed
        return 0.0

    out, record = tmp_path / "run", tmp_path / "run" / "vlm_calls.jsonl.gz"
    eps_args = ARGS[:ARGS.index("--episodes")] + ["--episodes", "4"] + ARGS[ARGS.index("--episodes") + 2:]
    with ScriptedServer(delay=hold) as server:
        live = eps_args + ["--vlm", "openai", "--base-url", server.url, "--model", "scripted", "--out", str(out),
                           "--timeout", "60"]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")])}
        proc = subprocess.Popen([sys.executable, "-m", "ttsjax.cli", *live], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            for _ in range(3000):  # 300 s at most
                if len(server.requests) > 20 or proc.poll() is not None:
                    break
                time.sleep(0.1)
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert len(server.requests) > 20
            # the run now waits on request 21, so the first two episodes (requests 1-18 at most) are done, but
            # their commits (episodes parts, written in the background) may still be on their way: kill once
            # they have landed
            for _ in range(600):  # 60 s at most
                if len(results.committed_ids(out)) >= 2 or proc.poll() is not None:
                    break
                time.sleep(0.1)
            proc.send_signal(signal.SIGKILL)
            proc.wait(60)
        finally:
            if proc.poll() is None:
                proc.kill()
            released.set()
        killed = store.read_record(record)
        assert not killed.clean and killed.call_lines  # a member without its end marker
        committed = results.committed_ids(out)
        assert 2 <= len(committed) < 4, committed  # the first two committed, not every episode

        rc = cli.main(live + ["--resume"])
        assert rc == 0, capsys.readouterr().err
    lines = gzip.open(record, "rt").read().splitlines()  # any gzip reader reads the whole record
    assert all(json.loads(x) for x in lines)
    rec = store.read_record(record)
    assert rec.clean and not rec.dropped

    eps = pq.read_table(out / "episodes.parquet").to_pylist()
    metrics = json.loads((out / "metrics.json").read_text())
    counts = metrics["vlm"]
    assert counts == tally.summarize_file(record, {e["episode_id"] for e in eps})
    decisions = sum(e["decisions"] for e in eps)
    assert counts["episodes"] == 4 and counts["calls"] == decisions * (1 + 2 * (2 - 1))   # Par 2, Ser 2
    assert counts["replies"] == decisions * 2 * 2 and counts["reasons"]["ok"] == counts["replies"]
    assert counts["tokens"]["total"] == sum(e["tokens"] for e in eps) > 0
    stats = json.loads((out / "vlm_stats.json").read_text())
    assert stats["run"] == counts

    snapshot = {p: p.read_bytes() for p in (out / "metrics.json", out / "vlm_stats.json", record)}
    capsys.readouterr()
    assert cli.main(live) == 2  # refused: the folder holds a run
    assert "ttsjax: error:" in capsys.readouterr().err
    assert all(p.read_bytes() == b for p, b in snapshot.items())

    rc = cli.main(eps_args + ["--vlm", "replay", "--replay", str(record), "--out", str(tmp_path / "replay")])
    assert rc == 0, capsys.readouterr().err
    replay = pq.read_table(tmp_path / "replay" / "episodes.parquet").to_pylist()
    key = lambda rows: sorted((r["episode_id"], json.dumps(r["waypoints"])) for r in rows)  # noqa: E731
    assert key(eps) == key(replay)


def test_replay_of_a_damaged_record_is_an_error_not_a_traceback(tmp_path, capsys):
    record = tmp_path / "vlm_calls.jsonl.gz"
    record.write_bytes(b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x00\x03garbage")
    rc = cli.main(ARGS + ["--vlm", "replay", "--replay", str(record), "--out", str(tmp_path / "r")])
    assert rc == 2 and capsys.readouterr().err.startswith("ttsjax: error:")


def test_cost_line_of_a_short_run(tmp_path, capsys):
    with ScriptedServer() as server:
        rc = cli.main(ARGS + ["--vlm", "openai", "--base-url", server.url, "--model", "scripted",
                              "--out", str(tmp_path / "r"), "--episodes", "1"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "x ~3 decisions" in err and "at most 3" in err


def test_replay_of_a_cut_record_stops_with_an_error(tmp_path, capsys):
    record = tmp_path / "calls.jsonl"
    with ScriptedServer() as server:
        assert cli.main(ARGS + ["--vlm", "openai", "--base-url", server.url, "--model", "scripted",
                                "--out", str(tmp_path / "live"), "--record", str(record)]) == 0
    text = record.read_text()
    record.write_text(text[: len(text) // 2])  # a kill halfway: the rest of the calls and a partial line lost
    capsys.readouterr()
    rc = cli.main(ARGS + ["--vlm", "replay", "--replay", str(record), "--out", str(tmp_path / "replay")])
    err = capsys.readouterr().err
    assert rc == 2 and "ttsjax: error:" in err and "no recorded reply" in err and "Traceback" not in err
