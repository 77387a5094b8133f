"""The OpenAI-compatible client and the reply parser against a scripted loopback server."""

import json
import time

import pytest
from vlm_server import ScriptedServer

from ttsjax.policy.proposers import ProposerUnavailable
from ttsjax.policy.vlm import parse
from ttsjax.policy.vlm.client import Call, ChatClient, split_tokens

MSG = [{"role": "user", "content": "go"}]


def _client(server, **kw):
    kw = {"timeout": 2.0, "max_retries": 2, "backoff": 0.01, "backoff_max": 0.05, **kw}
    return ChatClient(server.url if server else "http://127.0.0.1:9/v1", "test-model", **kw)


def test_n_native_one_request_and_tokens_split():
    with ScriptedServer(usage=(100, 10)) as s:
        c = _client(s)
        out = c.complete(Call(MSG, n=3, seed=7))
        assert len(s.requests) == 1 and s.requests[0]["n"] == 3 and s.requests[0]["seed"] == 7
        assert s.requests[0]["response_format"]["type"] == "json_schema"
        assert c.use_n is True and c.structured is True
        assert out.prompt_tokens == 100 and out.completion_tokens == 30 and sum(out.tokens) == 130
        assert out.tokens == split_tokens(130, 3) == [44, 43, 43]
        assert [json.loads(t)["x"] for t in out.texts] == [4.0 + (7 + i) % 5 for i in range(3)]


def test_n_rejected_falls_back_to_seeded_requests_and_remembers():
    with ScriptedServer(supports_n=False, usage=(50, 5)) as s:
        c = _client(s)
        out = c.complete(Call(MSG, n=3, seed=10))
        assert c.use_n is False
        singles = [r for r in s.requests if r.get("n", 1) == 1]
        assert sorted(r["seed"] for r in singles) == [10, 11, 12]
        assert out.tokens == [55, 55, 55] and out.prompt_tokens == 150
        before = len(s.requests)
        c.complete(Call(MSG, n=2, seed=0))
        assert len(s.requests) - before == 2  # no second try with n


def test_n_ignored_tops_up_with_seeds():
    with ScriptedServer(supports_n="ignore") as s:
        c = _client(s)
        out = c.complete(Call(MSG, n=3, seed=0))
        assert len(out.texts) == 3 and all(out.texts) and c.use_n is False
        assert sorted(r["seed"] for r in s.requests) == [0, 1, 2]


def test_schema_rejected_falls_back_to_text():
    with ScriptedServer(supports_schema=False) as s:
        c = _client(s)
        out = c.complete(Call(MSG, n=1, seed=0))
        assert out.error is None and c.structured is False
        assert "response_format" in s.requests[0] and "response_format" not in s.requests[-1]


def test_429_then_success_backs_off():
    with ScriptedServer(statuses=[429, 429]) as s:
        c = _client(s)
        out = c.complete(Call(MSG, n=1, seed=0))
        assert out.error is None and len(s.requests) == 3 and c.stats["retries"] == 2


def test_timeout_retries_then_counted_failure():
    with ScriptedServer(delay=lambda k: 0.6) as s:
        c = _client(s, timeout=0.2, max_retries=1)
        t0 = time.perf_counter()
        out = c.complete(Call(MSG, n=2, seed=0))
        assert out.error.startswith("timeout") and out.texts == ["", ""] and out.tokens == [0, 0]
        assert len(s.requests) == 2 and time.perf_counter() - t0 < 2.0


def test_timeout_then_answer():
    with ScriptedServer(delay=lambda k: 0.5 if k == 1 else 0.0) as s:
        out = _client(s, timeout=0.2).complete(Call(MSG, n=1, seed=0))
        assert out.error is None and len(s.requests) == 2


def test_consistent_5xx_raises_unavailable():
    with ScriptedServer(statuses=[503] * 10) as s:
        with pytest.raises(ProposerUnavailable, match="503"):
            _client(s).complete(Call(MSG, n=1, seed=0))
        assert len(s.requests) == 3  # one try + 2 retries


def test_connection_refused_raises_unavailable_quickly():
    s = ScriptedServer()
    url = s.url
    s.stop()
    c = ChatClient(url, "m", timeout=0.2, max_retries=2, backoff=0.01, backoff_max=0.02)
    t0 = time.perf_counter()
    with pytest.raises(ProposerUnavailable, match="unreachable"):
        c.complete_many([Call(MSG, n=1, seed=i) for i in range(3)])
    assert time.perf_counter() - t0 < 3.0


def test_bounded_concurrency():
    active, peak = [0], [0]
    import threading
    lock = threading.Lock()

    def slow(k):
        with lock:
            active[0] += 1
            peak[0] = max(peak[0], active[0])
        time.sleep(0.05)
        with lock:
            active[0] -= 1
        return 0.0

    with ScriptedServer(delay=slow) as s:
        outs = _client(s, max_concurrency=2).complete_many([Call(MSG, n=1, seed=i) for i in range(6)])
        assert len(outs) == 6 and all(o.error is None for o in outs) and peak[0] <= 2


def test_requests_share_one_keep_alive_connection():
    with ScriptedServer(statuses=[429, 200, 400]) as s:
        c = _client(s, structured=False)
        first = c.complete(Call(MSG, n=1, seed=0))  # 429 (retried), then a 200
        second = c.complete(Call(MSG, n=1, seed=1))  # a 400: a counted failure, the connection stays usable
        outs = [c.complete(Call(MSG, n=1, seed=i)) for i in range(2, 10)]
        assert first.error is None and second.error.startswith("http_400") and all(o.error is None for o in outs)
        assert len(s.requests) == 11 and s.connections == 1
        c.close()


def test_one_connection_per_thread_under_concurrency():
    with ScriptedServer(delay=lambda k: 0.02) as s:
        c = _client(s, max_concurrency=2)
        for r in range(3):
            outs = c.complete_many([Call(MSG, n=1, seed=10 * r + i) for i in range(6)])
            assert all(o.error is None for o in outs)
        assert len(s.requests) == 18 and s.connections <= 2
        c.close()


@pytest.mark.parametrize("announce", [False, True])
def test_server_closing_the_connection_reconnects(announce):
    """Every 3rd reply ends the connection, silently (an idle timeout: the client only finds out when it sends
    the next request) or announced with "Connection: close". No request fails or counts as a retry."""
    with ScriptedServer(close_every=3, announce_close=announce) as s:
        c = _client(s)
        outs = [c.complete(Call(MSG, n=1, seed=i)) for i in range(10)]
        assert all(o.error is None for o in outs) and c.stats["retries"] == 0
        assert [r["seed"] for r in s.requests] == list(range(10))  # each sent once: the server saw no resend
        assert s.connections == 4  # requests 1-3, 4-6, 7-9, 10
        c.close()


def test_server_gone_with_a_kept_connection_raises_unavailable():
    """The kept connection dies with the server: the client reconnects, is refused, and classifies it as before."""
    s = ScriptedServer()
    c = _client(s)
    assert c.complete(Call(MSG, n=1, seed=0)).error is None
    s.stop()
    with pytest.raises(ProposerUnavailable, match="unreachable"):
        c.complete(Call(MSG, n=1, seed=1))
    assert s.connections == 1


def test_api_key_header(monkeypatch):
    seen = []
    with ScriptedServer() as s:
        monkeypatch.setenv("MY_KEY", "sekrit")
        c = _client(s, api_key_env="MY_KEY")
        orig = c._post

        def spy(body):
            seen.append(c.api_key)
            return orig(body)

        c._post = spy
        c.complete(Call(MSG))
    assert seen == ["sekrit"]


@pytest.mark.parametrize("text,xyz", [
    ('{"x": 1, "y": -2.5, "z": 0.5}', (1, -2.5, 0.5)),
    ('Sure! ```json\n{"x": 3.0, "y": 0, "z": 1e0}\n``` done', (3, 0, 1)),
    ('{"waypoint": {"X": 2, "Y": 1, "Z": 0}}', (2, 1, 0)),
    ('{"waypoint": [4, 5, 6]}', (4, 5, 6)),
    ("I will move to [5.5, -1, 2] now", (5.5, -1, 2)),
    ("x=3.5, y = -1.25, z: 0.5", (3.5, -1.25, 0.5)),
])
def test_parse_formats(text, xyz):
    r = parse.parse_waypoint(text)
    assert r.reason == "ok" and r.xyz == pytest.approx(xyz)


@pytest.mark.parametrize("text,reason", [
    ("", "empty"), (None, "empty"), ("fly forward a bit", "no_waypoint"), ('{"x": 1, "y": 2}', "no_waypoint"),
    ('{"x": NaN, "y": 0, "z": 0}', "non_finite"), ("[1e9, 0, 0]", "out_of_range"), ("[51, 0, 0]", "out_of_range"),
])
def test_parse_rejects(text, reason):
    r = parse.parse_waypoint(text)
    assert r.xyz is None and r.reason == reason


def test_counters():
    c = parse.Counters()
    for reason, phase in [("ok", "propose"), ("no_waypoint", "propose"), ("out_of_range", "refine")]:
        c.add(reason, phase)
    assert c.failures() == 2 and c.as_dict()["refine.out_of_range"] == 1


# ---- issue 12: a total deadline per attempt; usage values validated ------------------------------------------

def test_trickling_reply_is_cut_at_the_deadline():
    """A server sending one byte every 0.05 s (a reply of ~300 bytes: ~15 s) must not keep an attempt alive
    past `timeout`: a per-read socket timeout never fires on it (the old client waited for the whole reply)."""
    with ScriptedServer(trickle=0.05) as s:
        out = _client(s, timeout=0.5, max_retries=0).complete(Call(MSG, n=1, seed=0))
        assert out.error is not None and out.error.startswith("timeout"), out
        assert "deadline" in out.error
        for _ in range(100):  # the server thread notices the hang-up at its next byte (bounded wait)
            if s.cut_off:
                break
            time.sleep(0.05)
        assert s.cut_off == 1


def test_deadline_leaves_fast_replies_and_the_connection_alone():
    with ScriptedServer() as s:
        c = _client(s, timeout=0.5)
        outs = [c.complete(Call(MSG, n=1, seed=i)) for i in range(3)]
        time.sleep(0.6)  # past the first attempts' deadlines: their watchdogs were cancelled
        outs.append(c.complete(Call(MSG, n=1, seed=3)))
        assert all(o.error is None for o in outs) and s.connections == 1


def _usage_server(usage, choices=None):
    def response(body, count):
        ch = [{"index": 0, "message": {"content": '{"x": 1, "y": 0, "z": 0}'}}] if choices is None else choices
        return {"choices": ch, **({} if usage is ... else {"usage": usage})}
    return ScriptedServer(response=response)


@pytest.mark.parametrize("usage", [
    {"prompt_tokens": "lots", "completion_tokens": 5},      # was: ValueError
    [1, 2],                                                 # was: AttributeError
    {"prompt_tokens": -100, "completion_tokens": 5},        # was: recorded as -100
    {"prompt_tokens": 2 ** 40 + 180, "completion_tokens": 0},  # was: 2**40 + 180, 180 after the int32 sums
    {"prompt_tokens": 1.5, "completion_tokens": 5},
    {"prompt_tokens": True, "completion_tokens": 5},
    {"prompt_tokens": 7},
    "none",
])
def test_malformed_usage_counts_zero_tokens_and_is_flagged(usage):
    with _usage_server(usage) as s:
        out = _client(s).complete(Call(MSG, n=1, seed=0))
    assert out.error is None and out.texts == ['{"x": 1, "y": 0, "z": 0}']
    assert out.tokens == [0] and out.prompt_tokens == 0 and out.completion_tokens == 0
    assert out.usage_malformed and not out.usage_missing


@pytest.mark.parametrize("usage", [..., None, {}, {"total_tokens": 9}])
def test_missing_usage_counts_zero_tokens(usage):
    with _usage_server(usage) as s:
        out = _client(s).complete(Call(MSG, n=1, seed=0))
    assert out.error is None and out.tokens == [0] and out.usage_missing and not out.usage_malformed


def test_empty_choices_still_count_their_tokens():
    """`choices: []` with tokens in `usage`: the tokens were spent (the old client recorded 0); the reply is
    "" and so parsed as "empty" (a counted fallback)."""
    with _usage_server({"prompt_tokens": 90, "completion_tokens": 3}, choices=[]) as s:
        out = _client(s).complete(Call(MSG, n=1, seed=0))
    assert out.error is None and out.texts == [""] and out.tokens == [93]
    assert out.prompt_tokens == 90 and parse.parse_waypoint(out.texts[0]).reason == "empty"


def test_valid_usage_counts_and_integral_floats():
    with _usage_server({"prompt_tokens": 100.0, "completion_tokens": 20}) as s:
        out = _client(s).complete(Call(MSG, n=1, seed=0))
    assert out.tokens == [120] and not (out.usage_missing or out.usage_malformed)


@pytest.mark.parametrize("body", [b"not json", b"\xff\xfe\x00garbage", b"[1, 2]", b'{"choices": {}}',
                                  b"[" * 100_000])
def test_malformed_body_is_a_counted_failure(body):
    with ScriptedServer(response=lambda b, k: body) as s:
        out = _client(s, max_retries=0).complete(Call(MSG, n=2, seed=0))
    assert out.error.startswith("http_200") and out.texts == ["", ""] and out.tokens == [0, 0]


def test_long_digit_runs_parse_in_linear_time():
    """The number pattern was ambiguous (`\\d+\\.?\\d*`): a 4 kB reply of two digit runs took ~480 s on the old
    parser (measured; the test would hang there). Now each pattern matches in one pass."""
    assert parse.parse_waypoint("[" + "1" * 2000 + "," + "2" * 2000).reason == "no_waypoint"
    assert parse.parse_waypoint("x: " + "1" * 3000 + ", y: 1, z: 1").reason == "non_finite"  # inf as a float
