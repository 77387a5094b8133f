"""The results folder as a place (docs/results.md): what a run may be written into, its one writer's lock,
and the test-only kill hook of the commit protocol. `ttsjax.evaluation.results` writes what goes in it.

A folder may take a run iff it is (a) absent or empty (or holds only what a writer killed before its
config.json left: the lock, temporaries, empty part folders), or (b) a ttsjax run: its config.json carries
`"format": RUN_FORMAT` (or, written before the marker existed, config.json plus episodes). Anything else,
a file, and a place this process cannot write are refused with `RunFolderError` before anything is written.
"""

from __future__ import annotations

import contextlib
import fcntl
import fnmatch
import json
import os
import signal
import tempfile
from pathlib import Path

from ttsjax.evaluation.options import SettingsError
from ttsjax.world.files import TMP_PATTERN

RUN_FORMAT = "ttsjax.run/1"     # config.json's "format": what marks a folder as a ttsjax run's
LOCK_NAME = ".ttsjax.lock"      # flock-ed by the folder's one writer, removed when it closes
KILL_AT_ENV = "TTSJAX_TEST_KILL_AT"
_op_counts: dict[str, int] = {}


def file_op(op: str) -> None:
    """Test-only hook, called before each file operation of the protocol (tests/test_kill.py):
    TTSJAX_TEST_KILL_AT=<op>:<n> kills this process (SIGKILL) just before its n-th `op`. Unset: nothing."""
    kill_at = os.environ.get(KILL_AT_ENV)
    if kill_at:
        _op_counts[op] = _op_counts.get(op, 0) + 1
        if kill_at == f"{op}:{_op_counts[op]}":
            os.kill(os.getpid(), signal.SIGKILL)


class RunFolderError(SettingsError):
    """The results folder cannot take this run: a file, not writable, held by another writer, or holding
    files that are not a ttsjax run's. A user error (`ttsjax: error: ...`, exit 2)."""


def check_writable(path: Path) -> None:
    """RunFolderError unless this process can create files in `path`, or create `path` (a probe file in the
    nearest existing folder, deleted at once)."""
    base = path
    while not base.exists():  # ends: the chain of parents reaches "/" or "."
        base = base.parent
    if not base.is_dir():
        raise RunFolderError(f"{path} is a file, not a folder" if base == path
                             else f"cannot create {path}: {base} is a file, not a folder")
    try:  # a probe rather than os.access, which says yes to root, on read-only mounts and in /proc
        fd, probe = tempfile.mkstemp(prefix=".probe.tmp-", dir=base)
        os.close(fd)
        Path(probe).unlink(missing_ok=True)
    except OSError as e:
        raise RunFolderError(f"cannot write in {base} ({e.strerror or e}); choose another --out") from None


def has_committed(path: Path) -> bool:
    return (path / "episodes.parquet").is_file() or bool(part_files(path / "episodes"))


# what a run's host proposer writes before the RunWriter opens (policy.vlm.factory, runspec.close_host)
HOST_FILES = frozenset({"vlm_calls.jsonl.gz", "vlm_stats.json"})


def _start_leftover(entry: Path) -> bool:
    """What a start leaves before its config.json: the lock, temporaries, empty part folders, the host
    proposer's record and statistics."""
    return entry.name in HOST_FILES | {LOCK_NAME} or fnmatch.fnmatch(entry.name, TMP_PATTERN) or (
        entry.name in ("episodes", "decisions") and entry.is_dir() and not any(entry.iterdir()))


def holds_run(out_dir) -> bool:
    """True if `out_dir` holds a ttsjax run (config.json with the format marker, or, written before the
    marker, config.json plus episodes), False if it may become one (absent, empty, or what a start killed
    before its config.json left). RunFolderError otherwise (a file, or a folder holding other files: one is
    named). Reads only."""
    path = Path(out_dir)
    if not path.exists():
        return False
    if not path.is_dir():
        raise RunFolderError(f"{path} is a file, not a folder")
    cfg = path / "config.json"
    if cfg.is_file():
        try:
            stored = json.loads(cfg.read_text())
        except (OSError, ValueError):
            stored = None
        if isinstance(stored, dict) and (stored.get("format") == RUN_FORMAT or has_committed(path)):
            return True
        raise RunFolderError(f"{path} holds no ttsjax run: its config.json is not a run's (no \"format\": "
                             f"\"{RUN_FORMAT}\"); choose another --out")
    foreign = sorted(e.name for e in path.iterdir() if not _start_leftover(e))
    if foreign:
        raise RunFolderError(f"{path} is not empty and holds no ttsjax run ({foreign[0]} is not a run's file); "
                             "choose another --out")
    return False


def check_run_folder(out_dir) -> bool:
    """`check_writable`, then `holds_run`. Leaves nothing behind."""
    check_writable(Path(out_dir))
    return holds_run(out_dir)


def check_target(out_dir, resume: bool, overwrite: bool) -> bool:
    """`check_run_folder`, then FileExistsError for a folder holding committed episodes that is neither
    resumed nor overwritten. Returns whether it holds committed episodes. Writes nothing."""
    held = check_run_folder(out_dir) and has_committed(Path(out_dir))
    if held and not resume and not overwrite:
        raise FileExistsError(f"{out_dir} holds a run; pass resume=True or overwrite=True "
                              "(--resume / --overwrite)")
    return held


def make_folder(path: Path) -> list[Path]:
    """mkdir -p `path`; the folders it created, deepest first (removed again if the writer cannot open)."""
    created, p = [], path
    while not p.exists():
        created.append(p)
        p = p.parent
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RunFolderError(f"cannot create {path} ({e.strerror or e}); choose another --out") from None
    return created


def lock_folder(folder: Path):
    """An open file holding an exclusive flock on folder/LOCK_NAME; RunFolderError if another writer has it."""
    path = folder / LOCK_NAME
    for _ in range(3):  # the holder may remove the file between our open and our flock: then lock the new one
        fh = open(path, "a+b")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.close()
            raise RunFolderError(f"{folder} is being written by another process (it holds {path}); wait for "
                                 "it to finish or choose another --out") from None
        try:
            if os.stat(path).st_ino == os.fstat(fh.fileno()).st_ino:
                return fh
        except FileNotFoundError:
            pass
        fh.close()
    raise RunFolderError(f"{folder}: could not lock {path}; is another process writing it?")


def part_files(folder: Path) -> list[Path]:
    """The staged parts in `folder` (episodes/ or decisions/), in part-number order."""
    return sorted(folder.glob("part-*.parquet")) if folder.is_dir() else []


def remove_created(created: list[Path]) -> None:
    """Undo `make_folder` for a writer that failed to open: the folders it created, if they hold nothing
    but the empty part folders."""
    for folder in created:
        for sub in ("episodes", "decisions"):
            with contextlib.suppress(OSError):
                (folder / sub).rmdir()
        with contextlib.suppress(OSError):
            folder.rmdir()
