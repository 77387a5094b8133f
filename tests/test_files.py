"""The one atomic-write helper, and that the project's writers use it (fsync of the file and its folder)."""

import os
from pathlib import Path

import pytest

from ttsjax.world import files


@pytest.fixture
def calls(monkeypatch):
    """Records fsync'd paths and renames, in order."""
    log = []
    fsync, replace = os.fsync, os.replace

    def spy_fsync(fd):
        log.append(("fsync", Path(os.readlink(f"/proc/self/fd/{fd}")) if os.path.exists("/proc/self/fd") else fd))
        fsync(fd)

    def spy_replace(src, dst):
        log.append(("replace", Path(src), Path(dst)))
        replace(src, dst)

    monkeypatch.setattr(os, "fsync", spy_fsync)
    monkeypatch.setattr(os, "replace", spy_replace)
    return log


def test_atomic_write_order_and_place(tmp_path, calls):
    path = tmp_path / "out.json"
    files.atomic_write_text(path, "hello\n")
    assert path.read_text() == "hello\n"
    kinds = [c[0] for c in calls]
    assert kinds == ["fsync", "replace", "fsync"]  # the data, then the rename, then the folder's entry
    _, src, dst = calls[1]
    assert dst == path and src.parent == tmp_path and src.name.startswith(".out.json.tmp-")
    if os.path.exists("/proc/self/fd"):
        assert calls[0][1] == src and calls[2][1] == tmp_path
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]
    assert src.match(files.TMP_PATTERN)


def test_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "x.bin"
    files.atomic_write_bytes(path, b"old")

    def half(tmp):
        tmp.write_bytes(b"ne")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        files.atomic_write(path, half)
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.bin"]


def test_episodes_and_scenes_are_written_durably(tmp_path, calls):
    """save_episodes and save_scene used to rename without fsync."""
    from ttsjax.world import episodes, maps
    from ttsjax.world import scene as sc

    ep = episodes.load_split("ci_ts")[:2]
    episodes.save_episodes(tmp_path / "e.jsonl.gz", ep)
    assert [c[0] for c in calls] == ["fsync", "replace", "fsync"]
    assert [e.episode_id for e in episodes.load_episodes(tmp_path / "e.jsonl.gz")] == [e.episode_id for e in ep]
    calls.clear()
    scene = maps.load_map(ep[0].scene)
    sc.save_scene(scene, tmp_path / "s.json")
    assert [c[0] for c in calls] == ["fsync", "replace", "fsync"]
    assert sc.load_scene(tmp_path / "s.json").to_dict() == scene.to_dict()


def test_results_writer_uses_the_helper():
    from ttsjax.evaluation import results

    assert results.atomic_write is files.atomic_write
