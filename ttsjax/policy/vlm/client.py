"""A small OpenAI-compatible chat-completions client (stdlib only: http.client, json, concurrent.futures).

`ChatClient.complete_many(calls)` answers a list of logical calls `Call(messages, n, seed)`, each wanting n
sampled replies, with at most `max_concurrency` HTTP requests in flight. Per server it learns, once:
  - whether `n > 1` works: a 400/422 to an `n > 1` request, or fewer choices than asked, switches to n
    requests of n = 1 with seeds `seed, seed + 1, ...` (llama.cpp, Ollama);
  - whether structured output works: a 400/422 to a request with `response_format` (JSON schema of the
    waypoint) switches to plain text (the parser's regex fallbacks then do the work).
Retries: 429, 5xx, timeouts and connection errors are retried `max_retries` times with exponential backoff
(`backoff * 2**attempt`, capped at `backoff_max`, honouring Retry-After up to the cap). `timeout` (seconds)
is a total deadline per attempt: connect, sending, the status line, the headers and the whole body must be
done within it. A watchdog shuts the socket down at the deadline, so a server that trickles its reply a byte
at a time (each read well inside any per-read timeout) is cut there and the attempt is a timeout.
Servers: `base_url` is one URL or several (servers of the same model); each HTTP request goes to the one
with the fewest requests in flight, and one that keeps failing is taken out and its requests sent to the others
(`ttsjax.policy.vlm.endpoints`); what follows holds per request, on whichever server it went to.
Connections: each thread keeps one keep-alive HTTP/1.1 connection per server, so a run's thousands of requests
do not each pay a TCP (and TLS) handshake; a connection the server closed while idle is reopened
transparently (see `_exchange`).
Failure policy: a request still failing after its retries with a connection error or a 5xx (on the last
server up), or a 401/403/404 (misconfiguration), raises `ttsjax.policy.proposers.ProposerUnavailable` (every
server is gone: the evaluator stops cleanly and `--resume` continues).
Other failures (timeouts, 429 after retries, other 4xx) are returned as a
`Completion` with `error` set, counted by the caller and replaced by a fallback, unless `max_consecutive_failures`
requests in a row failed, which also raises `ProposerUnavailable`.
Responses and tokens: the body, its texts and its `usage` are read by `parse.read_body`,
`parse.response_texts` and `parse.parse_usage` (validated there, in one place: a malformed body is a counted
`request_failed` call; a missing or malformed usage counts 0 tokens and sets `usage_missing` /
`usage_malformed`). `prompt_tokens + completion_tokens` of a response with k >= 1 choices (vLLM counts the
prompt once, sums completions) is split evenly over its k candidates (integer split, remainder to the first
ones); a response with no choices (`choices: []`) still spent its tokens: they are split over the call's n
candidates, whose texts are then "" (parsed as "empty"). So the per-candidate numbers always sum exactly to
what the server reported.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import http.client
import json
import os
import socket
import threading
import time

from ttsjax.policy.proposers import ProposerUnavailable
from ttsjax.policy.vlm import endpoints as EP
from ttsjax.policy.vlm import parse

WAYPOINT_SCHEMA = {
    "type": "json_schema",
    "json_schema": {
        "name": "waypoint",
        "strict": True,
        "schema": {
            "type": "object",
            "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
            "required": ["x", "y", "z"],
            "additionalProperties": False,
        },
    },
}


@dataclasses.dataclass
class Call:
    """One logical call: `n` sampled replies to `messages`; `seed` the base seed; `meta` is the caller's."""

    messages: list
    n: int = 1
    seed: int = 0
    meta: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class Completion:
    """Replies of one logical call: `texts` (n, "" where missing), `tokens` (n,) per candidate, `prompt_tokens`
    / `completion_tokens` totals as reported, `error` (None, or why the call failed after its retries),
    `responses` the raw JSON responses (kept by the recorder), `endpoints` the server URL that gave each."""

    texts: list
    tokens: list
    prompt_tokens: int = 0
    completion_tokens: int = 0
    error: str | None = None
    usage_missing: bool = False
    usage_malformed: bool = False
    responses: list = dataclasses.field(default_factory=list)
    endpoints: list = dataclasses.field(default_factory=list)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "Completion":
        return Completion(**{f.name: d[f.name] for f in dataclasses.fields(Completion) if f.name in d})


class _HTTPError(Exception):
    def __init__(self, status: int, body: str, retry_after: float | None = None):
        super().__init__(f"HTTP {status}: {body[:300]}")
        self.status, self.body, self.retry_after = status, body, retry_after


ENDPOINT_KEY = "_ttsjax_endpoint"   # set on a parsed response by `_post`, moved into `Completion.endpoints`
REROUTED = "_ttsjax_rerouted"       # set on a request's error when its server was taken out by it


def split_tokens(total: int, n: int) -> list:
    """`total` split into n integers summing to it (remainder to the first ones)."""
    q, r = divmod(int(total), max(n, 1))
    return [q + (1 if i < r else 0) for i in range(n)]


class ChatClient:
    """OpenAI-compatible `/v1/chat/completions` client (see the module docstring for the policies)."""

    def __init__(self, base_url, model: str, api_key_env: str = "OPENAI_API_KEY", timeout: float = 60.0,
                 max_retries: int = 4, backoff: float = 0.5, backoff_max: float = 8.0, max_concurrency: int = 8,
                 temperature: float = 0.7, max_tokens: int = 256, use_n: bool | None = None,
                 structured: bool | None = None, max_consecutive_failures: int = 16, extra_body: dict | None = None,
                 down_after: int = 3, probe_interval: float = 5.0):
        """base_url: one server URL or a list of them (the same model on each; `endpoints.EndpointPool`, with
        `down_after` and `probe_interval`)."""
        self.pool = EP.EndpointPool(base_url, down_after=down_after, probe_interval=probe_interval,
                                    check_timeout=min(2.0, timeout))
        self.base_urls = [e.url for e in self.pool.endpoints]
        self.base_url, self.model = self.base_urls[0], model
        self.api_key = os.environ.get(api_key_env, "") if api_key_env else ""
        self.timeout, self.max_retries, self.backoff, self.backoff_max = timeout, max_retries, backoff, backoff_max
        self.max_concurrency = max(int(max_concurrency), 1)
        self.temperature, self.max_tokens = temperature, max_tokens
        self.extra_body = dict(extra_body or {})
        self.use_n = use_n          # None: not known yet (auto-detect)
        self.structured = structured
        self.max_consecutive_failures = max_consecutive_failures
        self._lock = threading.Lock()
        self._consecutive_failures = 0
        self._http = threading.BoundedSemaphore(self.max_concurrency)
        self._calls_pool = concurrent.futures.ThreadPoolExecutor(self.max_concurrency, "vlm-call")
        self._sub_pool = concurrent.futures.ThreadPoolExecutor(self.max_concurrency, "vlm-req")
        self._conns: set = set()  # every open connection, so close() can close them
        self.stats = {"http_requests": 0, "retries": 0, "failed_requests": 0}

    def params(self) -> dict:
        """The sampling parameters that define a request (part of the record key)."""
        return {"temperature": self.temperature, "max_tokens": self.max_tokens, **self.extra_body}

    # ---- one HTTP request ------------------------------------------------------------------------------
    def _connection(self, ep) -> tuple[http.client.HTTPConnection, bool]:
        """This thread's keep-alive connection to server `ep`, and whether it has served a request before."""
        conn = getattr(ep.local, "conn", None)
        if conn is not None:
            return conn, True
        conn_cls = http.client.HTTPSConnection if ep.scheme == "https" else http.client.HTTPConnection
        conn = conn_cls(ep.host, ep.port, timeout=self.timeout)
        ep.local.conn = conn
        with self._lock:
            self._conns.add(conn)
        return conn, False

    def _drop_connection(self, ep) -> None:
        conn = getattr(ep.local, "conn", None)
        if conn is not None:
            ep.local.conn = None
            with self._lock:
                self._conns.discard(conn)
            conn.close()

    @staticmethod
    def _cut(conn, fired: threading.Event) -> None:
        """The watchdog: end a connection whose attempt ran past its deadline (its blocked read returns)."""
        fired.set()
        sock = conn.sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:  # already closed
                pass

    def _exchange(self, ep, data: bytes, headers: dict) -> tuple[int, bytes, str | None]:
        """(status, body bytes, Retry-After header) of one POST over this thread's connection, all within
        `timeout` seconds (else TimeoutError).

        A reused connection that the server closed while it sat idle (keep-alive timeout, restart) fails before
        any reply arrives; the request is then sent once more on a fresh connection, without counting as a
        retry: it never reached the server (the deadline still runs from the first try). Any other failure
        drops the connection (its state is unknown) and propagates to the retry policy of `_post_retrying`."""
        deadline = time.monotonic() + self.timeout
        while True:
            conn, reused = self._connection(ep)
            left = deadline - time.monotonic()
            fired = threading.Event()
            watchdog = threading.Timer(max(left, 0.0), self._cut, (conn, fired))
            watchdog.daemon = True
            conn.timeout = max(left, 1e-3)  # bounds connect (the socket is made there) and each read
            if conn.sock is not None:
                conn.sock.settimeout(conn.timeout)
            watchdog.start()
            try:
                conn.request("POST", ep.root + "/chat/completions", body=data, headers=headers)
                resp = conn.getresponse()
                body = resp.read()
            except BaseException as e:
                watchdog.cancel()
                self._drop_connection(ep)
                if isinstance(e, Exception) and (fired.is_set() or isinstance(e, (TimeoutError, socket.timeout))):
                    raise TimeoutError(f"no complete reply within the {self.timeout:g} s deadline") from None
                if reused and isinstance(e, (http.client.RemoteDisconnected, ConnectionResetError,
                                             BrokenPipeError, ConnectionAbortedError)):
                    continue
                raise
            watchdog.cancel()
            if resp.will_close or fired.is_set():  # the server ends it after this reply / the watchdog cut it
                self._drop_connection(ep)
            return resp.status, body, resp.getheader("Retry-After")

    def _post(self, body: dict) -> dict:
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        data = json.dumps(body).encode()
        with self._http:
            with self._lock:
                self.stats["http_requests"] += 1
            ep = self.pool.acquire()
            try:
                status, body, ra = self._exchange(ep, data, headers)
            except BaseException as e:
                timeout = isinstance(e, (TimeoutError, socket.timeout))
                outcome = EP.TIMEOUT if timeout else EP.UNREACHABLE if isinstance(e, Exception) else EP.OK
                if self.pool.release(ep, outcome, type(e).__name__) and isinstance(e, Exception):
                    setattr(e, REROUTED, True)
                raise
            if status >= 500:
                rerouted = self.pool.release(ep, EP.SERVER_ERROR, f"HTTP {status}")
            elif status != 200:
                rerouted = self.pool.release(ep, EP.OK)
            if status != 200:
                try:
                    ra = float(ra) if ra is not None else None
                except ValueError:
                    ra = None
                err = _HTTPError(status, body.decode("utf-8", "replace"), ra)
                setattr(err, REROUTED, rerouted)
                raise err
        try:
            out = parse.read_body(body)
        except parse.MalformedResponse as e:
            self.pool.release(ep, EP.OK)
            raise _HTTPError(200, str(e)) from None
        usage = parse.parse_usage(out.get("usage"))
        self.pool.release(ep, EP.OK, usage=(usage.prompt, usage.completion))
        out[ENDPOINT_KEY] = ep.url
        return out

    def _post_retrying(self, body: dict) -> dict:
        """POST with retries; raises _HTTPError (final status) or OSError/TimeoutError (final transport error)."""
        attempt = 0
        while True:
            try:
                return self._post(body)
            except _HTTPError as e:
                retry = e.status == 429 or e.status >= 500
                err, wait_hint = e, e.retry_after
            except (TimeoutError, socket.timeout, ConnectionError, OSError, http.client.HTTPException) as e:
                retry, err, wait_hint = True, e, None
            if retry and getattr(err, REROUTED, False):   # its server was taken out: another one, at once
                with self._lock:
                    self.stats["rerouted"] = self.stats.get("rerouted", 0) + 1
                continue
            if not retry or attempt >= self.max_retries:
                raise err
            wait = min(self.backoff * 2 ** attempt, self.backoff_max)
            if wait_hint is not None:
                wait = min(max(wait, wait_hint), self.backoff_max)
            with self._lock:
                self.stats["retries"] += 1
            time.sleep(wait)
            attempt += 1

    def _body(self, messages, n, seed, structured: bool) -> dict:
        body = {"model": self.model, "messages": messages, "seed": int(seed), **self.params()}
        if n > 1:
            body["n"] = n
        if structured:
            body["response_format"] = WAYPOINT_SCHEMA
        return body

    def _request(self, messages, n: int, seed: int) -> dict:
        """One response with up to n choices, adapting to the server's support of n and response_format."""
        while True:
            structured = self.structured is not False
            try:
                out = self._post_retrying(self._body(messages, n, seed, structured))
            except _HTTPError as e:
                if e.status in (400, 422):
                    with self._lock:
                        if n > 1 and self.use_n is not True:
                            self.use_n = False
                            raise _UseSeeds() from None
                        if structured and self.structured is not True:
                            self.structured = False
                            continue
                raise
            with self._lock:
                if structured:
                    self.structured = True
                if n > 1:
                    self.use_n = len(out["choices"]) >= n
            return out

    # ---- one logical call -------------------------------------------------------------------------------
    def _one(self, call: Call) -> list:
        """Raw responses answering `call` (n choices in total where the server gave them)."""
        n = max(int(call.n), 1)
        if n > 1 and self.use_n is not False:
            try:
                out = self._request(call.messages, n, call.seed)
                got = len(out["choices"])
                if got >= n:
                    return [out]
                # the server ignored n: top up with seeded single requests
                rest = list(self._sub_pool.map(lambda i: self._request(call.messages, 1, call.seed + i),
                                               range(got, n)))
                return [out] + rest
            except _UseSeeds:
                pass
        if n == 1:
            return [self._request(call.messages, 1, call.seed)]
        return list(self._sub_pool.map(lambda i: self._request(call.messages, 1, call.seed + i), range(n)))

    def complete(self, call: Call) -> Completion:
        n = max(int(call.n), 1)
        try:
            responses = self._one(call)
        except _HTTPError as e:
            if e.status >= 500 or e.status in (401, 403, 404):
                raise ProposerUnavailable(f"VLM server {self._servers()} ({self.model}): {e} "
                                          f"(after {self.max_retries} retries)") from e
            return self._failed(n, f"http_{e.status}: {e.body[:200]}")
        except (TimeoutError, socket.timeout) as e:
            return self._failed(n, f"timeout: {e}")
        except (ConnectionError, OSError, http.client.HTTPException) as e:
            raise ProposerUnavailable(f"VLM server {self._servers()} unreachable after {self.max_retries} "
                                      f"retries: {type(e).__name__}: {e}") from e
        with self._lock:
            self._consecutive_failures = 0
        return completion_of(responses, n)

    def _servers(self) -> str:
        """The server(s) an error names: the URL, or with several every one's state (all of them are down)."""
        if len(self.pool) == 1:
            return self.base_url
        return f"every one of {len(self.pool)} is down: {self.pool.describe()}; last"

    def _failed(self, n: int, why: str) -> Completion:
        with self._lock:
            self.stats["failed_requests"] += 1
            self._consecutive_failures += 1
            k = self._consecutive_failures
        if k >= self.max_consecutive_failures:
            raise ProposerUnavailable(f"VLM server {self._servers()}: {k} consecutive requests failed; last: {why}")
        return Completion(texts=[""] * n, tokens=[0] * n, error=why)

    def complete_many(self, calls: list) -> list:
        """Completions of `calls`, in order, at most `max_concurrency` HTTP requests at a time."""
        if len(calls) <= 1:
            return [self.complete(c) for c in calls]
        return list(self._calls_pool.map(self.complete, calls))

    def close(self) -> None:
        self._calls_pool.shutdown(wait=False, cancel_futures=True)
        self._sub_pool.shutdown(wait=False, cancel_futures=True)
        with self._lock:
            conns, self._conns = list(self._conns), set()
        for conn in conns:
            conn.close()


def completion_of(responses: list, n: int) -> Completion:
    """The Completion of a call's raw responses (JSON objects with a `choices` list) for n candidates: texts
    and tokens as in the module docstring, usage validated by `parse.parse_usage`."""
    texts, tokens, spare, p_tot, c_tot, statuses = [], [], 0, 0, 0, set()
    endpoints = [out.pop(ENDPOINT_KEY, None) for out in responses]
    for out in responses:
        usage = parse.parse_usage(out.get("usage"))
        statuses.add(usage.status)
        p_tot, c_tot = p_tot + usage.prompt, c_tot + usage.completion
        got = parse.response_texts(out)
        if got:
            texts += got
            tokens += split_tokens(usage.total, len(got))
        else:  # no choices: the tokens were still spent
            spare += usage.total
    spare += sum(tokens[n:])  # choices beyond the n asked for: their tokens were spent too
    texts, tokens = (texts + [""] * n)[:n], (tokens + [0] * n)[:n]
    tokens = [t + s for t, s in zip(tokens, split_tokens(spare, n), strict=True)]
    return Completion(texts=texts, tokens=tokens, prompt_tokens=p_tot, completion_tokens=c_tot,
                      usage_missing="missing" in statuses, usage_malformed="malformed" in statuses,
                      responses=responses, endpoints=endpoints if any(endpoints) else [])


class _UseSeeds(Exception):
    """Internal: the server rejected n > 1; send n seeded requests instead."""
