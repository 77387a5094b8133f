"""A scripted OpenAI-compatible chat-completions server on loopback (real sockets) for the VLM tests."""

from __future__ import annotations

import http.server
import json
import socket
import threading
import time


def default_reply(body: dict, index: int) -> str:
    """A deterministic waypoint from the request's seed and choice index (refinements shorten the plan)."""
    seed = int(body.get("seed", 0)) + index
    last = body["messages"][-1]["content"]
    refine = isinstance(last, str) and "reconsider" in last
    x = 4.0 + seed % 5 - (1.5 if refine else 0.0)
    return json.dumps({"x": x, "y": float(seed % 3 - 1), "z": 0.25})


class _Trickle:
    """A handler's output stream that sends what it is given one byte every `server.trickle` seconds; a
    client hanging up ends it (later writes are dropped), counted in `server.cut_off`."""

    def __init__(self, raw, server):
        self.raw, self.server, self.gone = raw, server, False

    def write(self, data):
        data = bytes(data)
        for i in range(len(data)):  # bounded: one reply's bytes
            if self.gone:
                break
            try:
                self.raw.write(data[i:i + 1])
                self.raw.flush()
            except OSError:
                self.gone = True
                with self.server.lock:
                    self.server.cut_off += 1
                break
            time.sleep(self.server.trickle)
        return len(data)

    def flush(self):
        pass


class ScriptedServer:
    """`reply(body, choice_index) -> str` content; `supports_n`: True, False (400 on n > 1) or "ignore"
    (answers one choice); `supports_schema`: False gives 400 to `response_format`; `statuses`: HTTP statuses
    returned by the first requests, in order (e.g. [429]); `delay(request_number) -> seconds` before answering;
    `usage` = (prompt_tokens, completion_tokens per choice); `close_every` k > 0: the server closes the
    connection after every k-th request, silently (as a keep-alive timeout does) or, with `announce_close`, with a
    "Connection: close" header; `response(body, request_number)` -> a dict (sent as JSON) or bytes (sent as
    they are) replaces a 200 reply's body (None: the usual one); `healthy` False makes the health check
    (GET /v1/models, counted in `health_checks`) answer 503; `trickle` > 0: the whole HTTP response
    (status line, headers, body) is sent one byte every `trickle` seconds (a server that keeps a connection
    alive without ever finishing). `requests` holds the bodies received, `connections` counts accepted TCP
    connections, `cut_off` the replies whose client hung up before the last byte."""

    def __init__(self, reply=default_reply, supports_n=True, supports_schema=True, statuses=(), delay=None,
                 usage=(100, 10), close_every=0, announce_close=False, response=None, trickle=0.0):
        self.reply, self.supports_n, self.supports_schema = reply, supports_n, supports_schema
        self.statuses, self.delay, self.usage = list(statuses), delay, usage
        self.close_every, self.announce_close = close_every, announce_close
        self.response, self.trickle = response, trickle
        self.cut_off = 0
        self.healthy = True       # False: GET /v1/models answers 503
        self.health_checks = 0
        self.requests: list[dict] = []
        self.connections = 0
        self.open_sockets: list[socket.socket] = []
        self.lock = threading.Lock()
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):
                pass

            def setup(self):  # one handler per accepted connection; it serves every request sent on it
                super().setup()
                with server.lock:
                    server.connections += 1
                    server.open_sockets.append(self.connection)

            def _send(self, status, obj):
                data = obj if isinstance(obj, bytes) else json.dumps(obj).encode()
                if server.trickle > 0:
                    self.wfile = _Trickle(self.wfile, server)
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                if status == 429:
                    self.send_header("Retry-After", "0")
                if self._closing and server.announce_close:
                    self.send_header("Connection", "close")
                self.end_headers()
                self.wfile.write(data)

            def do_GET(self):   # the client's health check: GET /v1/models
                with server.lock:
                    server.health_checks += 1
                if not self.path.endswith("/v1/models"):
                    return self._send(404, {"error": {"message": "not found"}})
                self._closing = False
                if not server.healthy:
                    return self._send(503, {"error": {"message": "scripted unhealthy"}})
                self._send(200, {"object": "list", "data": [{"id": "scripted", "object": "model"}]})

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with server.lock:
                    server.requests.append(body)
                    count = len(server.requests)
                    status = server.statuses.pop(0) if server.statuses else 200
                self._closing = server.close_every > 0 and count % server.close_every == 0
                if self._closing:
                    self.close_connection = True
                if server.delay is not None:
                    time.sleep(server.delay(count))
                if status != 200:
                    return self._send(status, {"error": {"message": f"scripted {status}"}})
                if not self.path.endswith("/v1/chat/completions"):
                    return self._send(404, {"error": {"message": "not found"}})
                n = int(body.get("n", 1))
                if n > 1 and server.supports_n is False:
                    return self._send(400, {"error": {"message": "n > 1 is not supported"}})
                if "response_format" in body and not server.supports_schema:
                    return self._send(400, {"error": {"message": "response_format is not supported"}})
                if server.supports_n == "ignore":
                    n = 1
                choices = [{"index": i, "message": {"role": "assistant", "content": server.reply(body, i)},
                            "finish_reason": "stop"} for i in range(n)]
                custom = server.response(body, count) if server.response is not None else None
                if custom is not None:
                    return self._send(200, custom)
                p, c = server.usage
                self._send(200, {"id": f"cmpl-{count}", "object": "chat.completion", "model": body.get("model"),
                                 "choices": choices,
                                 "usage": {"prompt_tokens": p, "completion_tokens": c * n,
                                           "total_tokens": p + c * n}})

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        """Stops listening and ends every open connection, as a server process that goes away does (its
        keep-alive handler threads would otherwise go on answering)."""
        self.httpd.shutdown()
        self.httpd.server_close()
        with self.lock:
            sockets, self.open_sockets = self.open_sockets, []
        for sock in sockets:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:  # already closed by its handler
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
