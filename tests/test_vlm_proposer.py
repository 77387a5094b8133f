"""OpenAIProposer / ReplayProposer against a scripted loopback server, and an end-to-end evaluation."""

import argparse
import base64
import json

import numpy as np
import pytest
from vlm_server import ScriptedServer, default_reply

from ttsjax.cli import vlm_args as cli_args
from ttsjax.evaluation.loop import EvalConfig, evaluate
from ttsjax.policy.proposers import ProposerUnavailable
from ttsjax.policy.vlm import store
from ttsjax.policy.vlm.factory import host_proposer
from ttsjax.policy.vlm.proposer import OpenAIProposer, ReplayProposer, estimate_cost
from ttsjax.sim import frames, render
from ttsjax.world import episodes

FAST = {"timeout": 1.0, "max_retries": 1, "backoff": 0.01, "backoff_max": 0.02}


def _obs(ids=("ts-00001", ""), res=8):
    b = len(ids)
    rng = np.random.default_rng(0)
    return {"position": np.array([[10.0, 20.0, 5.0]] * b, np.float32), "yaw": np.full(b, np.pi / 2, np.float32),
            "depth": rng.uniform(1, 100, (b, 5, res, res)).astype(np.float32), "step": np.arange(b, dtype=np.int32),
            "hint": np.full(b, 5, np.int32), "instruction": ["find the red fire hydrant"] * b, "episode_id": list(ids)}


def _expected(seed, index, obs, b, refine=False):
    body = json.loads(default_reply({"seed": seed, "messages": [{"content": "x" if not refine else
                                                                 "reconsider"}]}, index))
    return frames.instruction_to_world([body["x"], body["y"], body["z"]], obs["position"][b], obs["yaw"][b])


def test_frames_roundtrip():
    p, yaw = np.array([1.0, 2.0, 3.0]), 0.7
    world = frames.instruction_to_world([[5.0, 0, 0], [0, 2.0, 1.0]], p, yaw)
    assert world[0] == pytest.approx(p + [5 * np.cos(yaw), 5 * np.sin(yaw), 0])
    assert world[1] == pytest.approx(p + [2 * np.sin(yaw), -2 * np.cos(yaw), 1])  # right of the heading
    assert frames.world_to_instruction(world, p, yaw) == pytest.approx(np.array([[5.0, 0, 0], [0, 2, 1]]))


def test_batch_propose_and_refine(tmp_path):
    obs = _obs(("ts-00001", "", "ts-00002"))
    with ScriptedServer(usage=(90, 10)) as s:
        prop = OpenAIProposer(s.url, "m", image_source="depth", image_size=16, record=tmp_path / "r.jsonl", **FAST)
        cands, tok = prop.propose_batch(obs, 3)
        assert cands.shape == (3, 3, 3) and tok.shape == (3, 3)
        assert len(s.requests) == 2 and all(r["n"] == 3 for r in s.requests)   # one request per episode
        user = s.requests[0]["messages"][1]["content"]
        labels = [p["text"] for p in user if p["type"] == "text"][1:]
        assert labels == [f"{v} view:" for v in ("front", "left", "right", "rear", "down")]
        png = base64.b64decode(user[2]["image_url"]["url"].split(",", 1)[1])
        assert png.startswith(b"\x89PNG") and "Safety notice" in user[0]["text"] and "cruise" in user[0]["text"]
        for b in (0, 2):
            seed = prop.request_seed(obs["episode_id"][b], int(obs["step"][b]), 0, 0)
            for i in range(3):
                assert cands[b, i] == pytest.approx(_expected(seed, i, obs, b), abs=1e-4)
            assert tok[b].sum() == 120
        assert np.all(cands[1] == obs["position"][1]) and tok[1].sum() == 0   # empty slot skipped

        n0 = len(s.requests)
        ref, tok2 = prop.refine_batch(obs, cands, 1)
        new = s.requests[n0:]
        assert len(new) == 6 and all(r.get("n", 1) == 1 for r in new)
        plan = frames.world_to_instruction(cands[0, 0], obs["position"][0], obs["yaw"][0])
        quoted = f"An initial plan was to move towards [{plan[0]:.2f}, {plan[1]:.2f}, {plan[2]:.2f}]"
        assert any(quoted in r["messages"][-1]["content"] for r in new)
        assert all(r["messages"][-1]["content"].startswith("Wait, let's reconsider.") for r in new)
        assert np.all(ref[1] == cands[1]) and tok2[0].sum() == 300
        assert prop.stats()["parse"]["ok"] == 12
        prop.close()
    header, recs = store.read_records(tmp_path / "r.jsonl")
    assert header["image_source"] == "depth" and len(recs) == 8


def test_malformed_and_out_of_range_replies_fall_back_and_count():
    obs = _obs(("ts-00001",))
    base = {}

    def reply(body, i):
        last = body["messages"][-1]["content"]
        if isinstance(last, str):  # refinement: the good plan gets a malformed reply, the others a good one
            return '{"x": 1, "y"' if "[2.00, 0.00, 0.00]" in last else '{"x": 3, "y": 0, "z": 0}'
        return ['{"x": 1, "y"', "[999, 0, 0]", '{"x": 2, "y": 0, "z": 0}'][body["seed"] - base["seed"]]

    with ScriptedServer(reply=reply, supports_n=False) as s:
        prop = OpenAIProposer(s.url, "m", image_source="depth", **FAST)
        base["seed"] = prop.request_seed("ts-00001", 0, 0, 0)
        pos, yaw = obs["position"][0], obs["yaw"][0]
        cands, _ = prop.propose_batch(obs, 3)
        assert np.array_equal(cands[0, 0], pos) and np.array_equal(cands[0, 1], pos)   # hover fallback
        assert cands[0, 2] == pytest.approx(frames.instruction_to_world([2, 0, 0], pos, yaw), abs=1e-5)
        ref, _ = prop.refine_batch(obs, cands, 1)
        assert np.array_equal(ref[0, 2], cands[0, 2])                                    # plan under review kept
        for i in (0, 1):
            assert ref[0, i] == pytest.approx(frames.instruction_to_world([3, 0, 0], pos, yaw), abs=1e-5)
        st = prop.stats()["parse"]
        assert st["propose.no_waypoint"] == 1 and st["propose.out_of_range"] == 1 and st["propose.ok"] == 1
        assert st["refine.ok"] == 2 and st["refine.no_waypoint"] == 1 and st["no_waypoint"] == 2


def test_timeout_counts_request_failed():
    with ScriptedServer(delay=lambda k: 0.5) as s:
        prop = OpenAIProposer(s.url, "m", image_source="depth", timeout=0.15, max_retries=1, backoff=0.01)
        cands, tok = prop.propose_batch(_obs(("ts-00001",)), 2)
        assert prop.stats()["parse"]["request_failed"] == 2 and tok.sum() == 0
        assert np.all(cands[0] == _obs()["position"][0])


def test_server_gone_raises_unavailable():
    s = ScriptedServer()
    prop = OpenAIProposer(s.url, "m", image_source="depth", timeout=0.2, max_retries=2, backoff=0.01,
                          backoff_max=0.02)
    obs = _obs(("ts-00001",))
    prop.propose_batch(obs, 2)
    s.stop()
    with pytest.raises(ProposerUnavailable):
        prop.propose_batch(obs, 2)


def test_replay_missing_names_episode(tmp_path):
    obs = _obs(("ts-00001",))
    with ScriptedServer() as s:
        prop = OpenAIProposer(s.url, "m", image_source="depth", record=tmp_path / "r.jsonl.gz", **FAST)
        a, _ = prop.propose_batch(obs, 2)
        prop.close()
    rep = ReplayProposer(tmp_path / "r.jsonl.gz")
    b, _ = rep.propose_batch(obs, 2)
    assert np.array_equal(a, b)
    obs["step"] = obs["step"] + 5
    with pytest.raises(store.ReplayMissing, match="episode ts-00001, step 5, propose round 0"):
        rep.propose_batch(obs, 2)


@pytest.mark.skipif(not render.available()[0], reason=f"no OpenGL backend: {render.available()[1]}")
def test_rgb_images_from_the_episode():
    ep = episodes.load_split("ci_ts")[0]
    obs = _obs((ep.episode_id,))
    with ScriptedServer() as s:
        prop = OpenAIProposer(s.url, "m", image_source="rgb", image_size=32, episodes=[ep], **FAST)
        prop.propose_batch(obs, 1)
        url = s.requests[0]["messages"][1]["content"][2]["image_url"]["url"]
        png = base64.b64decode(url.split(",", 1)[1])
        assert png[12:16] == b"IHDR" and int.from_bytes(png[16:20], "big") == 32 and png[25] == 2  # 32 px RGB
        prop.close()


class _Spy:
    """Wraps a host proposer and keeps every candidate array it returns."""

    def __init__(self, inner):
        self.inner, self.name, self.jax_native, self.log = inner, inner.name, False, []

    def propose_batch(self, obs, n):
        out = self.inner.propose_batch(obs, n)
        self.log.append((list(obs["episode_id"]), np.asarray(out[0]).copy(), np.asarray(out[1]).copy()))
        return out

    def refine_batch(self, obs, cands, r):
        out = self.inner.refine_batch(obs, cands, r)
        self.log.append((list(obs["episode_id"]), np.asarray(out[0]).copy(), np.asarray(out[1]).copy()))
        return out


def test_end_to_end_record_then_replay(tmp_path):
    eps = episodes.load_split("ci_ts")[:2]
    cfg = EvalConfig(p_max=2, s_max=2, engine="rigid", resolution=8, max_decisions=3, batch_size=2)
    rec = tmp_path / "calls.jsonl"
    with ScriptedServer(supports_n=False) as s:
        live = _Spy(OpenAIProposer(s.url, "m", image_size=32, record=rec, **FAST))
        r1, m1, _ = evaluate(eps, cfg, host_proposer=live)
        live.inner.close()
        n_http = len(s.requests)
    assert n_http > 0 and live.inner.stats()["parse"]["ok"] > 0
    replay = _Spy(ReplayProposer(rec))
    r2, m2, _ = evaluate(eps, cfg, host_proposer=replay)
    replay.inner.close()
    assert len(live.log) == len(replay.log) > 0
    for (ida, ca, ta), (idb, cb, tb) in zip(live.log, replay.log):
        assert ida == idb and np.array_equal(ca, cb) and np.array_equal(ta, tb)
    for a, b in zip(r1, r2):
        assert a.episode_id == b.episode_id
        assert np.array_equal(a.waypoints, b.waypoints) and np.array_equal(a.path, b.path)
        assert a.tokens == b.tokens > 0 and len(a.waypoints) > 0
    # the same by call identity, without rebuilding images
    by_call = _Spy(ReplayProposer(rec, match="call"))
    evaluate(eps, cfg, host_proposer=by_call)
    assert all(np.array_equal(x[1], y[1]) for x, y in zip(live.log, by_call.log))


def test_estimate_cost():
    c = estimate_cost(100, par=3, ser=2, mean_decisions=20, tokens_per_call=1000)
    assert c["calls"] == 100 * 20 * 6 and c["requests"] == 100 * 20 * 4 and c["tokens"] == 12e6
    assert estimate_cost(100, 3, 2, 20, n_supported=False)["requests"] == 100 * 20 * 6


def test_cli_args(tmp_path):
    p = argparse.ArgumentParser()
    cli_args.add_vlm_arguments(p)
    assert host_proposer(p.parse_args([])) is None
    with ScriptedServer() as s:
        args = p.parse_args(["--vlm", "openai", "--base-url", s.url, "--model", "m", "--image-source", "depth",
                             "--max-concurrency", "3", "--timeout", "5"])
        prop = host_proposer(args, run_dir=tmp_path)
        assert prop.client.max_concurrency == 3 and prop.writer.path == tmp_path / "vlm_calls.jsonl.gz"
        prop.close()
    args = p.parse_args(["--vlm", "replay", "--replay", str(tmp_path / "vlm_calls.jsonl.gz")])
    assert isinstance(host_proposer(args), ReplayProposer)
    with pytest.raises(ValueError, match="--vlm openai needs --model"):   # a settings error, no longer SystemExit
        host_proposer(p.parse_args(["--vlm", "openai"]))


# ---- issue 12: a record that survives kills; the cost line ---------------------------------------------------

def _calls(writer, keys):
    for k in keys:
        writer.add(k, {"episode_id": "ts-1", "step": 0, "phase": "propose", "round": 0, "index": 0},
                   {"n": 1}, {"texts": ['{"x": 1, "y": 0, "z": 0}'], "tokens": [5], "error": None})


def _killed(path, keys, cut=0):
    """A writer session killed -9 after writing `keys`: no gzip trailer, `cut` bytes of its tail lost."""
    w = store.RecordWriter(path, {"model": "m"})
    _calls(w, keys)
    raw = path.read_bytes()  # flushed (sync flush), never closed: as a killed process leaves it
    w._f = None  # noqa: SLF001 - the process is gone: nothing more is written
    path.write_bytes(raw[:len(raw) - cut])


def test_old_append_after_a_truncated_member_is_recovered(tmp_path):
    """The issue's file: a killed session's member (no end marker, last line cut), then the resumed session's
    member appended by the old writer. gzip fails on it (`invalid block type` / `invalid distance code`)."""
    import gzip

    path = tmp_path / "vlm_calls.jsonl.gz"
    _killed(path, ["a", "b", "c"], cut=9)
    with gzip.open(path, "at", encoding="utf-8") as f:  # the old writer: a new member after the broken one
        f.write(store.canonical_json({"type": "header", "format": store.FORMAT, "model": "m"}) + "\n")
        f.write(store.canonical_json({"type": "call", "key": "d", "meta": {}, "reply": {}}) + "\n")
    with pytest.raises(Exception):  # noqa: B017 - zlib.error or EOFError, as any gzip reader
        gzip.open(path).read()
    rec = store.read_record(path)
    assert sorted(rec.calls) == ["a", "b", "d"] and not rec.clean and rec.header is not None
    assert any("truncated last line" in d for d in rec.dropped)


def test_writer_repairs_a_killed_record_before_appending(tmp_path):
    import gzip

    path = tmp_path / "vlm_calls.jsonl.gz"
    _killed(path, ["a", "b"])
    assert not store.read_record(path).clean
    w = store.RecordWriter(path, {"model": "m"})
    assert store.read_record(path).calls.keys() == {"a", "b"}  # opening alone changes nothing (lazy)
    _calls(w, ["c"])
    w.close()
    assert w.repaired and "truncated" in w.repaired[0]
    lines = gzip.open(path, "rt").read().splitlines()  # a standard reader reads it all
    assert [json.loads(x).get("key") for x in lines] == [None, "a", "b", None, "c"]
    rec = store.read_record(path)
    assert rec.clean and not rec.dropped and sorted(rec.calls) == ["a", "b", "c"]


def test_plain_record_with_a_cut_and_a_garbled_line(tmp_path):
    path = tmp_path / "r.jsonl"
    w = store.RecordWriter(path, {"model": "m"})
    _calls(w, ["a", "b"])
    w.close()
    text = path.read_text().splitlines()
    path.write_text("\n".join([text[0], "{garbled", text[1], "[1, 2]", text[2][:-5]]))
    rec = store.read_record(path)
    assert sorted(rec.calls) == ["a"] and len(rec.dropped) == 3 and not rec.clean
    w = store.RecordWriter(path, {"model": "m"})
    _calls(w, ["c"])
    w.close()
    rec = store.read_record(path)
    assert rec.clean and sorted(rec.calls) == ["a", "c"]


def test_a_writer_that_makes_no_call_leaves_the_record_alone(tmp_path):
    path = tmp_path / "vlm_calls.jsonl.gz"
    w = store.RecordWriter(path, {"model": "m"})
    _calls(w, ["a"])
    w.close()
    before = path.read_bytes()
    store.RecordWriter(path, {"model": "other settings"}).close()  # a refused run
    assert path.read_bytes() == before


def test_replay_of_a_record_without_a_readable_header_is_a_value_error(tmp_path):
    path = tmp_path / "r.jsonl.gz"
    path.write_bytes(b"\x1f\x8b\x08\x00garbage")
    with pytest.raises(ValueError, match="no readable header"):
        ReplayProposer(path)


@pytest.mark.parametrize("max_decisions", [1, 3, 19, 20, 200])
def test_cost_line_at_most_is_never_below_typical(max_decisions):
    import re

    from ttsjax.policy.vlm.proposer import cost_line

    line = cost_line(10, 3, 2, max_decisions)
    nums = [float(x.replace(",", "")) for x in re.findall(r"~?([\d,]+) requests", line)]
    typical, worst = nums
    assert typical <= worst, line
    assert f"~{min(20, max_decisions)} decisions" in line
