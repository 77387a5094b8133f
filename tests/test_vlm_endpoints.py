"""Several VLM servers behind one client (`ttsjax.policy.vlm.endpoints`): least-outstanding routing, a server
that dies or keeps answering 5xx is taken out and its requests go to the other, every server down stops the run
(and `--resume` goes on), counts per server add up; end to end through `ttsjax run --base-url A --base-url B`."""

import json
import threading
import time

import pytest
from vlm_server import ScriptedServer

from ttsjax import cli
from ttsjax.policy.proposers import ProposerUnavailable
from ttsjax.policy.vlm import endpoints as EP
from ttsjax.policy.vlm import store, tally
from ttsjax.policy.vlm.client import Call, ChatClient

MSG = [{"role": "user", "content": "go"}]


def calls(k):
    return [Call(MSG, n=1, seed=i) for i in range(k)]


def client(urls, **kw):
    kw = {"timeout": 2.0, "max_retries": 2, "backoff": 0.01, "backoff_max": 0.02, "probe_interval": 60.0, **kw}
    return ChatClient(urls, "m", **kw)


def test_endpoint_keys_and_duplicates():
    assert EP.endpoint_key("http://H:8000") == EP.endpoint_key("http://h:8000/v1/") == "http://h:8000/v1"
    assert EP.endpoint_key("https://h/v1") == "https://h:443/v1"
    assert EP.duplicate_url(["http://a:1/v1", "http://b:1/v1"]) is None
    assert EP.duplicate_url(["http://a:1/v1", "http://b:1", "http://A:1"]) == "http://A:1"
    with pytest.raises(ValueError, match="given twice"):
        EP.EndpointPool(["http://a:1/v1", "http://a:1"])
    with pytest.raises(ValueError, match="base_url must be"):
        EP.EndpointPool(["http://a:1/v1", "ftp://b"])


def test_least_outstanding_spreads_concurrent_requests_and_counts_add_up():
    slow = lambda k: 0.05  # noqa: E731 - every request is in flight long enough for the others to see it
    with ScriptedServer(delay=slow) as a, ScriptedServer(delay=slow) as b:
        c = client([a.url, b.url], max_concurrency=4)
        out = c.complete_many(calls(16))
        stats = c.pool.stats()
        c.close()
    assert all(o.error is None for o in out)
    assert len(a.requests) + len(b.requests) == 16
    # with 4 in flight and 2 servers, least-outstanding keeps both busy: neither gets fewer than a quarter
    assert min(len(a.requests), len(b.requests)) >= 4, (len(a.requests), len(b.requests))
    assert stats[a.url]["http_requests"] == len(a.requests) and stats[b.url]["http_requests"] == len(b.requests)
    # the completions name who answered; tokens per server = its replies' usage (ScriptedServer: 100 + 10)
    who = [o.endpoints[0] for o in out]
    assert who.count(a.url) == len(a.requests) and who.count(b.url) == len(b.requests)
    assert stats[a.url]["prompt_tokens"] + stats[a.url]["completion_tokens"] == 110 * len(a.requests)


def test_sequential_requests_alternate():
    with ScriptedServer() as a, ScriptedServer() as b:
        c = client([a.url, b.url])
        for call in calls(6):
            c.complete(call)
        c.close()
    assert (len(a.requests), len(b.requests)) == (3, 3)   # ties go to the one sent fewer so far


def test_a_dead_server_is_taken_out_and_its_requests_go_to_the_other():
    a, b = ScriptedServer(), ScriptedServer()
    try:
        c = client([a.url, b.url], max_concurrency=2)
        first = c.complete_many(calls(4))
        a.stop()                                       # connection refused from now on; health check fails
        rest = c.complete_many(calls(12))
        stats = c.pool.stats()
        c.close()
    finally:
        b.stop()
    assert all(o.error is None for o in first + rest)
    assert not stats[a.url]["up"] and stats[a.url]["taken_out"] == 1
    assert all(o.endpoints == [b.url] for o in rest)
    assert stats[b.url]["http_requests"] == len(b.requests)
    assert c.stats["retries"] == 0 and c.stats.get("rerouted", 0) >= 1   # sent elsewhere at once, no backoff


def test_a_server_that_keeps_answering_5xx_is_taken_out_after_down_after_failures():
    with ScriptedServer(statuses=[500] * 50) as a, ScriptedServer() as b:
        c = client([a.url, b.url], down_after=3, max_retries=4)
        out = [c.complete(call) for call in calls(10)]
        stats = c.pool.stats()
        c.close()
    assert all(o.error is None and o.endpoints == [b.url] for o in out)
    assert stats[a.url]["failed_requests"] == 3 and len(a.requests) == 3 and not stats[a.url]["up"]
    assert "3 failures in a row, last HTTP 500" in c.pool.describe()


def test_every_server_down_raises_unavailable_naming_each():
    a, b = ScriptedServer(), ScriptedServer()
    urls = [a.url, b.url]
    a.stop()
    b.stop()
    c = client(urls, max_retries=1)
    with pytest.raises(ProposerUnavailable) as e:
        c.complete(calls(1)[0])
    c.close()
    msg = str(e.value)
    assert "every one of 2 is down" in msg and urls[0] in msg and urls[1] in msg


def test_a_taken_out_server_is_put_back_when_its_health_check_passes():
    with ScriptedServer(statuses=[500] * 3) as a, ScriptedServer() as b:
        a.healthy = False
        c = client([a.url, b.url], down_after=3, probe_interval=0.05)
        for call in calls(6):                            # 3 x 500 from a: taken out
            c.complete(call)
        assert not c.pool.stats()[a.url]["up"]
        time.sleep(0.2)
        c.complete(calls(1)[0])                          # a probe runs (and fails: unhealthy)
        time.sleep(0.2)
        assert not c.pool.stats()[a.url]["up"] and a.health_checks >= 1
        a.healthy = True
        deadline = time.monotonic() + 5
        while not c.pool.stats()[a.url]["up"] and time.monotonic() < deadline:
            c.complete(calls(1)[0])
            time.sleep(0.05)
        stats = c.pool.stats()
        before = len(a.requests)
        for call in calls(4):
            c.complete(call)
        c.close()
    assert stats[a.url]["up"] and stats[a.url]["put_back"] == 1
    assert len(a.requests) > before                      # back in the rotation


def test_one_server_keeps_the_old_policy():
    # the last server up is never taken out: its requests go through the retries, then ProposerUnavailable
    with ScriptedServer(statuses=[500] * 20) as a:
        c = client([a.url], max_retries=2)
        with pytest.raises(ProposerUnavailable, match=a.url):
            c.complete(calls(1)[0])
        stats = c.pool.stats()
        c.close()
    assert len(a.requests) == 3 and stats[a.url]["up"] and a.health_checks == 0


def test_tally_counts_per_server_from_the_record(tmp_path):
    from ttsjax.policy.vlm.proposer import OpenAIProposer

    path = tmp_path / "rec.jsonl"
    with ScriptedServer() as a, ScriptedServer() as b:
        prop = OpenAIProposer([a.url, b.url], "m", record=path, image_source="depth", timeout=2.0)
        for i in range(5):
            comp = prop._answer([Call(MSG, n=2, seed=i, meta={"episode_id": "x", "step": i, "phase": "propose",
                                                               "round": 0, "index": 0})])
            assert comp[0].error is None
        prop.close()
    s = tally.summarize(store.read_record(path))
    per = s["endpoints"]
    assert set(per) == {a.url, b.url}
    assert sum(v["responses"] for v in per.values()) == s["responses"] == 5
    assert sum(v["tokens"]["total"] for v in per.values()) == s["tokens"]["prompt"] + s["tokens"]["completion"]
    assert per[a.url]["responses"] == len(a.requests) and per[b.url]["responses"] == len(b.requests)
    header = store.read_record(path).header
    assert header["base_urls"] == [a.url, b.url] and header["base_url"] == a.url


ARGS = ["run", "--split", "ci_ts", "--episodes", "3", "--par", "2", "--ser", "2", "--engine", "rigid",
        "--resolution", "8", "--max-decisions", "3", "--batch-size", "1", "--quiet", "--image-source", "depth",
        "--image-size", "32", "--timeout", "2", "--max-retries", "1", "--vlm", "openai", "--model", "scripted"]


def test_cli_two_servers_one_dies_mid_run_the_run_finishes_and_counts_add_up(tmp_path, capsys):
    a, b = ScriptedServer(), ScriptedServer()
    cut = threading.Event()

    def die_after_four(k):       # from a's 5th request on: a goes away, that request's connection too (as in
        if k > 4:                # test_vlm_cli's server going away), so a answers 4 requests at most
            cut.set()
            a.stop()
        return 0.0

    a.delay = die_after_four
    try:
        rc = cli.main(ARGS + ["--base-url", a.url, "--base-url", b.url, "--out", str(tmp_path / "r")])
        out, err = capsys.readouterr()
    finally:
        a.stop()
        b.stop()
    assert rc == 0, err
    assert cut.is_set()
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())["vlm"]
    per = metrics["endpoints"]
    assert sum(v["responses"] for v in per.values()) == metrics["responses"]
    assert sum(v["tokens"]["total"] for v in per.values()) == (metrics["tokens"]["prompt"]
                                                              + metrics["tokens"]["completion"])
    assert per[b.url]["responses"] > per.get(a.url, {"responses": 0})["responses"]
    assert per.get(a.url, {"responses": 0})["responses"] <= 4
    stats = json.loads((tmp_path / "r" / "vlm_stats.json").read_text())["endpoints"]
    assert stats[a.url]["taken_out"] == 1 and stats[b.url]["http_requests"] == len(b.requests)
    assert f"VLM server {a.url}:" in out and f"VLM server {b.url}:" in out and "taken out 1x" in out


def test_cli_every_server_down_stops_then_resume_goes_on(tmp_path, capsys):
    a, b = ScriptedServer(), ScriptedServer()
    urls = [a.url, b.url]
    a.stop()
    b.stop()
    rc = cli.main(ARGS + ["--base-url", urls[0], "--base-url", urls[1], "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 3 and "every one of 2 is down" in err and "--resume" in err
    with ScriptedServer() as c, ScriptedServer() as d:
        rc = cli.main(ARGS + ["--base-url", c.url, "--base-url", d.url, "--out", str(tmp_path / "r"), "--resume"])
        assert rc == 0, capsys.readouterr().err
        assert len(c.requests) > 0 and len(d.requests) > 0
