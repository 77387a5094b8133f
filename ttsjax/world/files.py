"""Atomic file writes: a reader, or a crash at any point, sees either the old file or the whole new one.

`atomic_write(path, write)` calls `write(tmp)` on a temporary name in the same folder
(`.<name>.tmp-<pid>`: same file system, so the rename is atomic; hidden, and per process, so two writers
never share one), flushes it to disk (fsync), moves it over `path` with `os.replace`, then fsyncs the folder
so the rename itself survives a power loss. On any error the temporary file is removed and `path` is left as
it was. `ttsjax.evaluation.results` sweeps leftovers of killed writers by the `.*.tmp-*` pattern.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from pathlib import Path

TMP_PATTERN = ".*.tmp-*"  # glob of the temporary names below


def temporary_path(path: Path) -> Path:
    """The temporary name `atomic_write` writes `path` under first: one per process and thread, so two threads
    writing one file (the loop and its tail-compile thread storing one step) never share it."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # a platform that cannot open folders (Windows): the rename is as durable as it gets
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse fsync on a folder
        pass
    finally:
        os.close(fd)


def atomic_write(path, write: Callable[[Path], object]) -> None:
    """Calls write(tmp_path), which must create and close tmp_path, then moves it over `path` durably."""
    path = Path(path)
    tmp = temporary_path(path)
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


def atomic_write_bytes(path, data: bytes) -> None:
    atomic_write(path, lambda tmp: tmp.write_bytes(data))


def atomic_write_text(path, text: str) -> None:
    """`text` as UTF-8 (so a file's bytes do not depend on the locale)."""
    atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
