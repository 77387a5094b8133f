"""The VLM client as the loopback server sees it: the headers it receives, and the failure policies that the
client's attributes alone cannot show (a 4xx after retries, a 200 that is not JSON, max_consecutive_failures)."""

import http.server
import threading

import pytest
from vlm_server import ScriptedServer

from ttsjax.policy.proposers import ProposerUnavailable
from ttsjax.policy.vlm.client import Call, ChatClient

MSG = [{"role": "user", "content": "go"}]


def _client(url, **kw):
    kw = {"timeout": 2.0, "max_retries": 2, "backoff": 0.01, "backoff_max": 0.05, **kw}
    return ChatClient(url, "test-model", **kw)


def recording(server: ScriptedServer) -> list:
    """Makes `server` keep the headers of every request it receives; returns that list."""
    seen: list = []
    base = server.httpd.RequestHandlerClass

    class Recording(base):
        def do_POST(self):
            seen.append(dict(self.headers))
            super().do_POST()

    server.httpd.RequestHandlerClass = Recording
    return seen


def test_the_server_receives_the_bearer_token(monkeypatch):
    monkeypatch.setenv("TTSJAX_TEST_KEY", "sk-test-123")
    with ScriptedServer() as s:
        headers = recording(s)
        out = _client(s.url, api_key_env="TTSJAX_TEST_KEY").complete(Call(MSG))
        assert out.error is None
        assert [h.get("Authorization") for h in headers] == ["Bearer sk-test-123"]
        assert headers[0]["Content-Type"] == "application/json"


def test_no_key_sends_no_authorization_header(monkeypatch):
    monkeypatch.delenv("TTSJAX_TEST_KEY", raising=False)
    with ScriptedServer() as s:
        headers = recording(s)
        _client(s.url, api_key_env="TTSJAX_TEST_KEY").complete(Call(MSG))
        assert len(headers) == 1 and "Authorization" not in headers[0]


def test_a_4xx_is_not_retried_and_becomes_a_failed_completion():
    with ScriptedServer(statuses=[409]) as s:
        c = _client(s.url)
        out = c.complete(Call(MSG, n=1))
        assert len(s.requests) == 1 and c.stats["retries"] == 0
        assert out.error.startswith("http_409") and out.texts == [""]


def test_a_429_after_every_retry_becomes_a_failed_completion():
    with ScriptedServer(statuses=[429] * 3) as s:
        c = _client(s.url, max_retries=2)
        out = c.complete(Call(MSG))
        assert len(s.requests) == 3 and c.stats["retries"] == 2 and out.error.startswith("http_429")


def test_a_401_stops_the_run():
    with ScriptedServer(statuses=[401]) as s:
        with pytest.raises(ProposerUnavailable, match="401"):
            _client(s.url).complete(Call(MSG))
        assert len(s.requests) == 1


class _TextServer:
    """Answers every POST with 200 and a body that is not JSON."""

    def __init__(self):
        self.count = 0
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                self.rfile.read(int(self.headers["Content-Length"]))
                outer.count += 1
                data = b"<html>gateway says hello</html>"
                self.send_response(200)
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def test_a_200_that_is_not_json_is_a_failed_completion_not_retried():
    with _TextServer() as s:
        c = _client(s.url, structured=False)
        out = c.complete(Call(MSG))
        assert s.count == 1 and out.error.startswith("http_200") and "not JSON" in out.error


def test_max_consecutive_failures_stops_the_client_and_a_success_resets_the_count():
    with ScriptedServer(statuses=[409, 409, 200, 409, 409, 409]) as s:
        c = _client(s.url, max_consecutive_failures=3)
        assert c.complete(Call(MSG)).error and c.complete(Call(MSG)).error
        assert c.complete(Call(MSG)).error is None                     # resets the count
        assert c.complete(Call(MSG)).error and c.complete(Call(MSG)).error
        with pytest.raises(ProposerUnavailable, match="3 consecutive"):
            c.complete(Call(MSG))
        assert len(s.requests) == 6
