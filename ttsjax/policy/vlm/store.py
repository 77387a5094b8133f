"""Record and replay of VLM calls: an append-only JSONL file (gzip when the name ends in ".gz").

Line 1 (per writer session) is a header, `{"type": "header", "format": "ttsjax.vlm-record/1", ...}` with the
proposer's settings (model, sampling params, image source and size, safety notice, history, seed), so a
replay rebuilds the same requests. Every logical call is one line:

    {"type": "call", "key": <sha256 hex>, "meta": {"episode_id", "step", "phase", "round", "slot", "index"},
     "request": {"model", "messages" (images as "sha256:<hex>"), "params", "n", "seed"},
     "reply": {"texts", "tokens", "prompt_tokens", "completion_tokens", "error", "usage_missing",
               "responses" (the server's raw JSON responses)}}

`key = sha256(canonical JSON of request)` (sorted keys, no spaces): the model, the messages with every image
replaced by the hash of its PNG bytes, the sampling params, n and the seed. Image bytes are not stored (a
run's images would take gigabytes); their hashes make any change in rendering a different key.
Lines are flushed as they are written; a truncated last line (an interrupted run) is skipped on reading.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import threading
from pathlib import Path

FORMAT = "ttsjax.vlm-record/1"


def canonical_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=True)


def request_key(request: dict) -> str:
    """sha256 hex of the canonical request (see the module docstring)."""
    return hashlib.sha256(canonical_json(request).encode()).hexdigest()


class ReplayMissing(KeyError):
    """A replayed run asked for a call that the record does not hold."""

    def __str__(self):
        return str(self.args[0])


def _open_text(path: Path, mode: str):
    if path.suffix == ".gz":
        return gzip.open(path, mode + "t", encoding="utf-8")
    return open(path, mode, encoding="utf-8")


def read_records(path) -> tuple[dict | None, dict]:
    """(the last header, {key: call record}) of a record file; later duplicates of a key replace earlier ones."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"VLM record {path} does not exist")
    header, calls = None, {}
    raw = path.read_bytes()
    if path.suffix == ".gz":
        buf = io.BytesIO()
        try:
            with gzip.GzipFile(fileobj=io.BytesIO(raw)) as f:
                while chunk := f.read(1 << 20):
                    buf.write(chunk)
        except EOFError:  # an interrupted writer left a partial member: keep what was decoded
            pass
        raw = buf.getvalue()
    for n, line in enumerate(raw.decode("utf-8", "replace").splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a truncated last line
        if not isinstance(rec, dict):
            raise ValueError(f"{path}:{n}: expected a JSON object")
        if rec.get("type") == "header":
            if rec.get("format") != FORMAT:
                raise ValueError(f"{path}:{n}: format {rec.get('format')!r}, expected {FORMAT!r}")
            header = rec
        elif rec.get("type") == "call":
            calls[rec["key"]] = rec
    return header, calls


class RecordWriter:
    """Appends call records (thread-safe). `header` is written once when the writer opens."""

    def __init__(self, path, header: dict):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._f = _open_text(self.path, "a")
        self._write({"type": "header", "format": FORMAT, **header})

    def _write(self, rec: dict) -> None:
        with self._lock:
            self._f.write(canonical_json(rec) + "\n")
            self._f.flush()

    def add(self, key: str, meta: dict, request: dict, reply: dict) -> None:
        self._write({"type": "call", "key": key, "meta": meta, "request": request, "reply": reply})

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.close()
