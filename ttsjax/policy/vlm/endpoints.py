"""Several servers of one model behind one client: least-outstanding routing, health, taking out and back.

`EndpointPool(urls)` holds one `Endpoint` per `--base-url` (an OpenAI-compatible server). The client asks it for
an endpoint per HTTP request (`acquire`): the one that is up with the fewest requests in flight (ties: the one
sent fewer so far, then the first given), and reports how the request went (`release`):
  - a reply that is not a 5xx (200, 4xx, 429) ends the endpoint's failure streak;
  - a 5xx or a timeout adds to it, and `down_after` failures in a row take the endpoint out;
  - a connection error (refused, reset: nothing answered) runs a health check at once (`GET <base>/models`,
    which vLLM, SGLang, llama.cpp and Ollama serve): a failed check takes the endpoint out, a passed one counts
    as a failure of the streak.
An endpoint is taken out only while another one is up: the last one up stays, and its requests go through
the client's usual retries, after which the client raises `ProposerUnavailable` naming every endpoint (the run
stops; `--resume` continues). So with one `--base-url` nothing changes. `release` says whether the endpoint
was taken out by this request: the client then sends it again at once to another (no backoff, no retry
counted; the request never got an answer).
A taken-out endpoint is health-checked every `probe_interval` seconds on a background thread, and put back
when a check passes. Per endpoint the pool counts (`stats()`) HTTP requests, failed ones (5xx, timeouts,
connection errors), prompt and completion tokens of its replies, and how often it was taken out and put back.
"""

from __future__ import annotations

import dataclasses
import http.client
import threading
import time
import urllib.parse

OK, SERVER_ERROR, TIMEOUT, UNREACHABLE = "ok", "server_error", "timeout", "unreachable"


def split_url(base_url: str) -> tuple[str, str, int | None, str]:
    """(scheme, host, port, API root path ending in /v1) of a server URL; ValueError if it is not one."""
    url = urllib.parse.urlsplit(str(base_url).strip().rstrip("/"))
    if url.scheme not in ("http", "https") or not url.hostname:
        raise ValueError(f"base_url must be http(s)://host[:port][/v1], got {base_url!r}")
    try:
        port = url.port
    except ValueError:
        raise ValueError(f"base_url {base_url!r} has an invalid port") from None
    path = url.path or ""
    if not path.endswith("/v1"):
        path = path + "/v1"
    return url.scheme, url.hostname.lower(), port, path


def endpoint_key(base_url: str) -> str:
    """The canonical form of a server URL: two URLs with the same key are the same server
    (`http://H:8000` and `http://h:8000/v1/`)."""
    scheme, host, port, path = split_url(base_url)
    port = port or (443 if scheme == "https" else 80)
    return f"{scheme}://{host}:{port}{path}"


def duplicate_url(urls) -> str | None:
    """The first URL of `urls` that names the same server as an earlier one, or None."""
    seen = set()
    for u in urls:
        key = endpoint_key(u)
        if key in seen:
            return u
        seen.add(key)
    return None


@dataclasses.dataclass
class Endpoint:
    """One server: where it is, its state in the pool and its counts (guarded by the pool's lock)."""

    url: str
    scheme: str
    host: str
    port: int | None
    root: str                      # the API root, ".../v1"
    up: bool = True
    outstanding: int = 0
    sent: int = 0
    streak: int = 0                # failures in a row
    down_reason: str | None = None
    next_probe: float = 0.0
    probing: bool = False
    counts: dict = dataclasses.field(default_factory=lambda: {
        "http_requests": 0, "failed_requests": 0, "prompt_tokens": 0, "completion_tokens": 0,
        "taken_out": 0, "put_back": 0})
    local: threading.local = dataclasses.field(default_factory=threading.local)   # .conn per thread


class EndpointPool:
    """The servers of one client (see the module docstring)."""

    def __init__(self, urls, down_after: int = 3, probe_interval: float = 5.0, check_timeout: float = 2.0):
        urls = [urls] if isinstance(urls, str) else list(urls)
        if not urls:
            raise ValueError("no VLM server URL given")
        if (dup := duplicate_url(urls)) is not None:
            raise ValueError(f"--base-url {dup} is given twice (the same server)")
        self.endpoints = [Endpoint(u, *split_url(u)) for u in urls]
        self.down_after, self.probe_interval, self.check_timeout = int(down_after), probe_interval, check_timeout
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.endpoints)

    # ---- routing ------------------------------------------------------------------------------------
    def acquire(self) -> Endpoint:
        """The endpoint for the next request (counted in flight until `release`)."""
        self._probe_due()
        with self._lock:
            up = [e for e in self.endpoints if e.up] or self.endpoints   # the last one up is never taken out
            ep = min(up, key=lambda e: (e.outstanding, e.sent))
            ep.outstanding += 1
            ep.sent += 1
            ep.counts["http_requests"] += 1
            return ep

    def release(self, ep: Endpoint, outcome: str, why: str = "", usage: tuple[int, int] = (0, 0)) -> bool:
        """Report a request's outcome (OK, SERVER_ERROR, TIMEOUT or UNREACHABLE); True if this took the
        endpoint out (the request should go to another one at once)."""
        healthy = None
        if outcome == UNREACHABLE and len(self.endpoints) > 1:
            healthy = self.check(ep)       # outside the lock: a network round trip
        with self._lock:
            ep.outstanding -= 1
            if outcome == OK:
                ep.streak = 0
                ep.counts["prompt_tokens"] += int(usage[0])
                ep.counts["completion_tokens"] += int(usage[1])
                return False
            ep.counts["failed_requests"] += 1
            ep.streak += 1
            if not ep.up:
                return True                # taken out meanwhile by another request
            if healthy is False or ep.streak >= self.down_after:
                reason = (f"failed its health check after {why}" if healthy is False
                          else f"{ep.streak} failures in a row, last {why}")
                return self._take_out(ep, reason)
            return False

    def _take_out(self, ep: Endpoint, reason: str) -> bool:
        if not any(e.up for e in self.endpoints if e is not ep):
            return False                   # the last one up stays: the client's retries decide
        ep.up, ep.down_reason = False, reason
        ep.next_probe = time.monotonic() + self.probe_interval
        ep.counts["taken_out"] += 1
        return True

    # ---- health -------------------------------------------------------------------------------------
    def check(self, ep: Endpoint) -> bool:
        """One health check: `GET <root>/models` answered with a status below 500 within `check_timeout`."""
        cls = http.client.HTTPSConnection if ep.scheme == "https" else http.client.HTTPConnection
        conn = cls(ep.host, ep.port, timeout=self.check_timeout)
        try:
            conn.request("GET", ep.root + "/models")
            resp = conn.getresponse()
            resp.read()
            return resp.status < 500
        except (OSError, http.client.HTTPException):
            return False
        finally:
            conn.close()

    def _probe_due(self) -> None:
        now = time.monotonic()
        with self._lock:
            due = [e for e in self.endpoints if not e.up and not e.probing and e.next_probe <= now]
            for e in due:
                e.probing = True
        for e in due:
            threading.Thread(target=self._probe, args=(e,), daemon=True, name="vlm-probe").start()

    def _probe(self, ep: Endpoint) -> None:
        ok = self.check(ep)
        with self._lock:
            ep.probing = False
            if ok:
                ep.up, ep.streak, ep.down_reason = True, 0, None
                ep.counts["put_back"] += 1
            else:
                ep.next_probe = time.monotonic() + self.probe_interval

    # ---- reports ------------------------------------------------------------------------------------
    def describe(self) -> str:
        """Every endpoint's state, for the error that ends a run: `A (up), B (out: 3 failures in a row, ...)`."""
        with self._lock:
            return ", ".join(f"{e.url} ({'up' if e.up else 'out: ' + str(e.down_reason)})" for e in self.endpoints)

    def stats(self) -> dict:
        """{url: {"http_requests", "failed_requests", "prompt_tokens", "completion_tokens", "taken_out",
        "put_back", "up"}} of this session."""
        with self._lock:
            return {e.url: {**e.counts, "up": e.up} for e in self.endpoints}
