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
    server = ScriptedServer()

    def stop_after_first_episode(done, decision, active):
        if decision is None and done == 1:
            server.stop()

    with pytest.raises(ProposerUnavailable):
        EV.evaluate(eps, config, out_dir=tmp_path, progress=stop_after_first_episode,
                    host_proposer=OpenAIProposer(server.url, "m", **fast))
    assert pq.read_table(tmp_path / "episodes.parquet").num_rows == 1
    with ScriptedServer() as again:
        recs, _, timing = EV.evaluate(eps, config, out_dir=tmp_path, resume=True,
                                      host_proposer=OpenAIProposer(again.url, "m", **fast))
    assert timing["episodes"] == 1
    ids = pq.read_table(tmp_path / "episodes.parquet").column("episode_id").to_pylist()
    assert sorted(ids) == sorted(e.episode_id for e in eps)
