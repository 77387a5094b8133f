"""Record and replay of VLM calls: an append-only JSONL file (gzip when the name ends in ".gz").

Line 1 (per writer session) is a header, `{"type": "header", "format": "ttsjax.vlm-record/1", ...}` with the
proposer's settings (model, sampling params, image source and size, safety notice, history, seed), so a
replay rebuilds the same requests. Every logical call is one line:

    {"type": "call", "key": <sha256 hex>, "meta": {"episode_id", "step", "phase", "round", "slot", "index"},
     "request": {"model", "messages" (images as "sha256:<hex>"), "params", "n", "seed"},
     "reply": {"texts", "tokens", "prompt_tokens", "completion_tokens", "error", "usage_missing",
               "usage_malformed", "responses" (the server's raw JSON responses)}}

`key = sha256(canonical JSON of request)` (sorted keys, no spaces): the model, the messages with every image
replaced by the hash of its PNG bytes, the sampling params, n and the seed. Image bytes are not stored (a
run's images would take gigabytes); their hashes make any change in rendering a different key.

Surviving a kill. Each line is flushed as it is written (for gzip a zlib sync flush, so everything up to the
last line is decodable although the member has no end marker yet). A kill can leave a partial last line, or
a gzip member without its end marker (its trailer), or, for files written by older versions that appended a
new member after such a truncated one, a member that no standard gzip reader gets past (`invalid block
type`). So:
  - the reader (`read_record`) decodes member by member with zlib, keeps everything decoded before a
    truncation or a corrupt block, looks for the next member after a corrupt one (a gzip magic whose first
    decoded line is a JSON record: each writer session and each repair starts a member at a line boundary),
    skips lines that are not complete JSON records, and reports each of these in `Record.dropped`;
    `Record.clean` says the file is exactly complete members of complete lines, safe to append to;
  - the writer opens the file lazily, at its first record (a run that is refused, or has nothing left to do,
    never touches it), and when the file is not clean first rewrites its complete lines atomically (a new
    file under a temporary name, fsynced, moved over the old one: `ttsjax.world.files.atomic_write`) as one
    complete member, then appends its own member after it. The file is therefore always readable by any
    gzip reader up to the last kill, and by `read_record` in full.
"""

from __future__ import annotations

import dataclasses
import gzip
import hashlib
import json
import threading
import zlib
from pathlib import Path

from ttsjax.world.files import atomic_write

FORMAT = "ttsjax.vlm-record/1"
_MAGIC = b"\x1f\x8b\x08"  # gzip member: ID1 ID2 and CM = deflate
_PIECE = 1 << 14  # compressed bytes fed to zlib at a time (a corrupt piece is re-fed byte by byte)


def canonical_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=True)


def request_key(request: dict) -> str:
    """sha256 hex of the canonical request (see the module docstring)."""
    return hashlib.sha256(canonical_json(request).encode()).hexdigest()


class ReplayMissing(KeyError):
    """A replayed run asked for a call that the record does not hold."""

    def __str__(self):
        return str(self.args[0])


@dataclasses.dataclass
class Record:
    """A record file as read: `header` the last header (None if none survived); `calls` {key: call record}
    (a later duplicate of a key replaces the earlier one); `call_lines` every call record in file order;
    `lines` the text of every complete record line (what a repair keeps); `dropped` what was skipped, one
    message each; `clean` whether the file ends exactly after complete members and complete lines."""

    header: dict | None
    calls: dict
    call_lines: list
    lines: list
    dropped: list
    clean: bool


def _inflate(raw: bytes, pos: int) -> tuple[bytes, int, str | None]:
    """Decodes the gzip member at raw[pos:]: (data decoded, end offset, problem or None). On a truncated or
    corrupt member the data is everything decoded before the first bad byte, and end is where it stopped."""
    d = zlib.decompressobj(wbits=31)
    out, i = [], pos
    while i < len(raw) and not d.eof:
        piece = raw[i:i + _PIECE]
        keep = d.copy()
        try:
            out.append(d.decompress(piece))
            i += len(piece)
        except zlib.error as e:
            d = keep  # re-feed the piece a byte at a time to keep all that decodes before the bad byte
            for b in range(len(piece)):
                try:
                    out.append(d.decompress(piece[b:b + 1]))
                except zlib.error:
                    return b"".join(out), i + b, f"corrupt gzip data at byte {i + b} ({e})"
                if d.eof:
                    break
            i += len(piece)
    if not d.eof:
        return b"".join(out), len(raw), "gzip member truncated (no end marker: an interrupted writer)"
    return b"".join(out), len(raw) - len(d.unused_data), None


def _starts_a_record(raw: bytes, pos: int) -> bool:
    data, _, _ = _inflate(raw[:pos + (1 << 20)], pos)  # the first MiB is plenty for one line
    line = data.split(b"\n", 1)[0]
    try:
        return isinstance(json.loads(line), dict)
    except ValueError:
        return False


def _gzip_texts(raw: bytes, dropped: list) -> tuple[list[bytes], bool]:
    """The decoded data of each gzip member that can be found, and whether all were complete."""
    texts, clean, pos = [], True, 0
    while pos < len(raw):
        data, end, problem = _inflate(raw, pos)
        texts.append(data)
        if problem is None:
            pos = end
            continue
        clean = False
        dropped.append(f"{problem}; {len(data)} bytes decoded before it kept")
        nxt = raw.find(_MAGIC, pos + 1)
        while nxt >= 0 and not _starts_a_record(raw, nxt):
            nxt = raw.find(_MAGIC, nxt + 1)
        if nxt < 0:
            break
        dropped.append(f"resynchronised at the gzip member starting at byte {nxt}")
        pos = nxt
    return texts, clean


def read_record(path) -> Record:
    """Everything readable in a record file (see the module docstring); FileNotFoundError if it is missing,
    ValueError for a header of another format."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"VLM record {path} does not exist")
    raw, dropped = path.read_bytes(), []
    if path.suffix == ".gz":
        chunks, clean = _gzip_texts(raw, dropped)
    else:
        chunks, clean = [raw], True
    header, calls, call_lines, lines = None, {}, [], []
    for c, chunk in enumerate(chunks):
        parts = chunk.decode("utf-8", "replace").split("\n")
        if parts[-1].strip():  # no newline after it: cut by a kill
            clean = False
            dropped.append(f"part {c + 1}: truncated last line dropped ({len(parts[-1])} characters)")
        for n, line in enumerate(parts[:-1], 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except ValueError:
                rec = None
            kind = rec.get("type") if isinstance(rec, dict) else None
            if kind == "header":
                if rec.get("format") != FORMAT:
                    raise ValueError(f"{path}: format {rec.get('format')!r}, expected {FORMAT!r}")
                header = rec
            elif kind == "call" and isinstance(rec.get("key"), str) and isinstance(rec.get("meta"), dict) \
                    and isinstance(rec.get("reply"), dict):
                calls[rec["key"]] = rec
                call_lines.append(rec)
            else:
                clean = False
                dropped.append(f"part {c + 1}, line {n}: not a complete record, dropped: {line[:80]!r}")
                continue
            lines.append(line)
    return Record(header, calls, call_lines, lines, dropped, clean)


def read_records(path) -> tuple[dict | None, dict]:
    """(the last header, {key: call record}) of a record file (`read_record`, for callers that need no more)."""
    rec = read_record(path)
    return rec.header, rec.calls


def _open_text(path: Path, mode: str, gz: bool | None = None):
    if path.suffix == ".gz" if gz is None else gz:
        return gzip.open(path, mode + "t", encoding="utf-8")
    return open(path, mode, encoding="utf-8")


def repair(path) -> Record:
    """Makes `path` clean (see the module docstring) by rewriting its complete lines atomically; a clean
    file is left untouched. Returns the record as read before the repair."""
    path = Path(path)
    rec = read_record(path)
    if not rec.clean:
        def write(tmp: Path) -> None:
            with _open_text(tmp, "w", gz=path.suffix == ".gz") as f:
                f.writelines(line + "\n" for line in rec.lines)
        atomic_write(path, write)
    return rec


class RecordWriter:
    """Appends call records (thread-safe). The file is opened at the first record: then an existing file is
    repaired (`repair`; `fresh=True` replaces it instead) and `header` is written. So a session that makes no
    call (a refused run) never changes an existing record: its header, maybe of other settings, would
    otherwise become the record's last one."""

    def __init__(self, path, header: dict, fresh: bool = False):
        self.path = Path(path)
        self.header, self.fresh = dict(header), fresh
        self.repaired: list = []  # what the repair dropped, if one was needed
        self._lock = threading.Lock()
        self._f = None
        self._closed = False

    def _open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.fresh:
            self.path.unlink(missing_ok=True)
        elif self.path.exists():
            self.repaired = repair(self.path).dropped
        self._f = _open_text(self.path, "a")
        self._f.write(canonical_json({"type": "header", "format": FORMAT, **self.header}) + "\n")

    def add(self, key: str, meta: dict, request: dict, reply: dict) -> None:
        rec = {"type": "call", "key": key, "meta": meta, "request": request, "reply": reply}
        with self._lock:
            if self._closed:
                raise ValueError(f"record {self.path} is closed")
            if self._f is None:
                self._open()
            self._f.write(canonical_json(rec) + "\n")
            self._f.flush()

    @property
    def opened(self) -> bool:
        """Whether this writer has written anything (a session that made no call never opens the file)."""
        return self._f is not None

    def close(self) -> None:
        """Closes the file (completing its gzip member). A writer that wrote no call leaves an existing file
        untouched, and creates a header-only one where none exists (a record always names its settings)."""
        with self._lock:
            if self._f is None and not self._closed and not self.path.exists():
                self._open()
            self._closed = True
            if self._f is not None and not self._f.closed:
                self._f.close()
