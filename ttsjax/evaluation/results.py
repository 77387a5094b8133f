"""The results folder of one run: config.json, episodes/decisions parquet, metrics.json (docs/results.md).

Layout of `out_dir`:
  config.json                     the resolved run config (compared on resume), with "format": "ttsjax.run/1"
  episodes.parquet                one row per finished episode (consolidated)
  decisions.parquet               one row per decision of those episodes (consolidated)
  metrics.json                    compute_metrics over the committed episodes
  episodes/part-NNNNN.parquet     staged batches not yet consolidated (empty after a clean finish)
  decisions/part-NNNNN.parquet    the same batches' decisions
  .ttsjax.lock                    flock-ed by the folder's one writer while it is open (`run_folder`)

The commit protocol. Every file is written whole under a temporary name and moved into place
(`ttsjax.world.files.atomic_write`), so each file is either its old or its new version. Then:
  1. a batch is committed when its episodes part exists (its decisions part is written before it);
  2. per table, an episode's rows are those of the consolidated file if that file holds the episode's id,
     else those of its committed part: a reader takes a part's rows only for ids its table's consolidated
     file lacks (and decisions only of the episodes it returns);
  3. consolidation writes each consolidated file from what rule 2 reads, and only then deletes parts.
Invariant: between any two file operations, every committed episode has its one row and its decision rows
exactly once, whichever consolidated file was written last. A kill -9 anywhere loses at most the batch being
written; the next writer (resume) removes temporaries and the decisions parts of uncommitted batches.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ttsjax.evaluation import metrics as M
from ttsjax.evaluation.protocol import BATCHING
from ttsjax.evaluation.run_folder import (  # noqa: F401 - part of this module's surface
    LOCK_NAME,
    RUN_FORMAT,
    RunFolderError,
    check_run_folder,
    check_target,
    check_writable,
    file_op,
    has_committed,
    holds_run,
    lock_folder,
    make_folder,
    part_files,
    remove_created,
)
from ttsjax.world.files import TMP_PATTERN, atomic_write

XYZ = pa.list_(pa.float64(), 3)
# "world_paths": where the episode and map files were (their contents, "world", are compared)
# "platform": where a run ran (platform, device count); its outcomes do not depend on it, so a run resumes on others
DEFAULT_IGNORED_CONFIG_KEYS = frozenset({"resume", "overwrite", "out_dir", "notes", "world_paths", "platform"})
SCORE_TERMS = ("total", "safety", "alignment", "progress")


class ConfigMismatchError(ValueError):
    """Raised when resuming a run whose stored config differs in fields that change results."""


# ---- atomic writes (`ttsjax.world.files.atomic_write`, also used by `ttsjax.sweep` as `results.atomic_write`)

def write_json(path: Path, obj) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n"))


def write_parquet(path: Path, table: pa.Table) -> None:
    atomic_write(path, lambda tmp: pq.write_table(table, tmp))


# ---- arrow conversion ----------------------------------------------------------------------------------

def _xyz(points: np.ndarray) -> pa.Array:
    return pa.FixedSizeListArray.from_arrays(pa.array(np.asarray(points, np.float64).reshape(-1)), 3)


def _xyz_lists(arrays: Sequence[np.ndarray]) -> pa.Array:
    """list<xyz> from a sequence of (T_i, 3) arrays."""
    lengths = np.array([len(a) for a in arrays], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    flat = np.concatenate([np.asarray(a, np.float64).reshape(-1, 3) for a in arrays]) if len(arrays) else []
    return pa.ListArray.from_arrays(pa.array(offsets), _xyz(np.asarray(flat).reshape(-1, 3)))


def _float_lists(arrays: Sequence[np.ndarray]) -> pa.Array:
    lengths = np.array([len(a) for a in arrays], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    flat = np.concatenate([np.asarray(a, np.float64).reshape(-1) for a in arrays]) if len(arrays) else []
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(np.asarray(flat, np.float64)))


def _candidate_lists(arrays: Sequence[np.ndarray]) -> pa.Array:
    """list (rounds) of list (N) of xyz from a sequence of (R_i, N_i, 3) arrays."""
    arrays = [np.asarray(a, np.float64).reshape(a.shape[0], -1, 3) if np.size(a) else np.zeros((0, 0, 3))
              for a in arrays]
    rounds = [a.shape[0] for a in arrays]
    outer = np.concatenate([[0], np.cumsum(rounds)]).astype(np.int32)
    per_round = np.concatenate([np.full(a.shape[0], a.shape[1]) for a in arrays] + [np.zeros(0)])
    mid = np.concatenate([[0], np.cumsum(per_round)]).astype(np.int32)
    flat = np.concatenate([a.reshape(-1, 3) for a in arrays] + [np.zeros((0, 3))])
    inner = pa.ListArray.from_arrays(pa.array(mid), _xyz(flat))
    return pa.ListArray.from_arrays(pa.array(outer), inner)


def _column_xyz_lists(column) -> list[np.ndarray]:
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    lengths = arr.value_lengths().to_numpy(zero_copy_only=False)
    flat = np.asarray(arr.flatten().flatten().to_numpy(zero_copy_only=False), np.float64).reshape(-1, 3)
    return np.split(flat, np.cumsum(lengths)[:-1]) if len(lengths) else []


def _column_xyz(column) -> np.ndarray:
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    return np.asarray(arr.flatten().to_numpy(zero_copy_only=False), np.float64).reshape(-1, 3)


def episodes_table(
    records: Sequence[M.EpisodeRecord], extra: Mapping[str, Sequence] | None = None
) -> pa.Table:
    """One row per episode: the record, its per-episode metrics, then any `extra` columns."""
    if len(records) == 0:
        raise ValueError("episodes_table needs at least one record")
    pe = M.per_episode(records, ("SR", "OSR", "NE", "NE_target", "SPL", "SPL_shortest", "path_length",
                                 "stopped_early"))
    cols = {
        "episode_id": pa.array([r.episode_id for r in records], pa.string()),
        "split": pa.array([r.split for r in records], pa.string()),
        "difficulty": pa.array([r.difficulty for r in records], pa.string()),
        "success": pa.array(pe["SR"][0].astype(bool)),
        "oracle_success": pa.array(pe["OSR"][0].astype(bool)),
        "stopped_early": pa.array(pe["stopped_early"][0].astype(bool)),
        "collision": pa.array([r.collision for r in records], pa.bool_()),
        "termination": pa.array([r.termination for r in records], pa.string()),
        "ne": pa.array(pe["NE"][0], pa.float64()),
        "ne_target": pa.array(pe["NE_target"][0], pa.float64()),
        "spl": pa.array(pe["SPL"][0], pa.float64()),
        "spl_shortest": pa.array(pe["SPL_shortest"][0], pa.float64()),
        "path_length": pa.array(pe["path_length"][0], pa.float64()),
        "reference_length": pa.array([r.reference_length for r in records], pa.float64()),
        "tokens": pa.array([r.tokens for r in records], pa.int64()),
        "decisions": pa.array([r.decisions for r in records], pa.int64()),
        "stop_index": pa.array([r.stop_index for r in records], pa.int32()),
        "stop_position": _xyz(np.stack([r.stop_position for r in records])),
        "target": _xyz(np.stack([r.target for r in records])),
        "path": _xyz_lists([r.path for r in records]),
        "waypoints": _xyz_lists([r.waypoints for r in records]),
        "reference_path": _xyz_lists([r.reference_path for r in records]),
    }
    for name, values in (extra or {}).items():
        if name in cols:
            raise ValueError(f"extra column {name!r} clashes with a standard column")
        cols[name] = pa.array(list(values))
    return pa.table(cols)


def records_from_table(table: pa.Table) -> list[M.EpisodeRecord]:
    """Rebuilds the EpisodeRecords from an episodes table, so metrics can be recomputed from disk."""
    col = lambda name: table.column(name).to_pylist()  # noqa: E731
    path, wps, ref = (_column_xyz_lists(table.column(c)) for c in ("path", "waypoints", "reference_path"))
    target, stop = _column_xyz(table.column("target")), _column_xyz(table.column("stop_position"))
    return [
        M.EpisodeRecord(episode_id=e, split=s, difficulty=d, target=target[i], reference_path=ref[i],
                        reference_length=rl, path=path[i], waypoints=wps[i], stop_index=si,
                        stop_position=stop[i], collision=c, termination=t, tokens=tok, decisions=dec)
        for i, (e, s, d, rl, si, c, t, tok, dec) in enumerate(zip(
            col("episode_id"), col("split"), col("difficulty"), col("reference_length"), col("stop_index"),
            col("collision"), col("termination"), col("tokens"), col("decisions"), strict=True))
    ]


@dataclasses.dataclass(frozen=True)
class DecisionRecord:
    """One decision. position (3,) where it was taken; candidates (R, N, 3) per refine round and proposal;
    scores {term: (N,)} for SCORE_TERMS on the final round; chosen index into N; waypoint (3,) flown."""

    episode_id: str
    step: int
    position: np.ndarray
    candidates: np.ndarray
    scores: Mapping[str, np.ndarray]
    chosen: int
    waypoint: np.ndarray
    tokens: int
    stop: bool = False


def decisions_table(decisions: Sequence[DecisionRecord]) -> pa.Table:
    """One row per decision (see docs/results.md for the columns)."""
    cols = {
        "episode_id": pa.array([d.episode_id for d in decisions], pa.string()),
        "step": pa.array([d.step for d in decisions], pa.int32()),
        "position": _xyz(np.array([d.position for d in decisions]).reshape(-1, 3)),
        "candidates": _candidate_lists([np.asarray(d.candidates) for d in decisions]),
        **{f"score_{t}": _float_lists([np.asarray(d.scores[t]) for d in decisions]) for t in SCORE_TERMS},
        "chosen": pa.array([d.chosen for d in decisions], pa.int32()),
        "waypoint": _xyz(np.array([d.waypoint for d in decisions]).reshape(-1, 3)),
        "tokens": pa.array([d.tokens for d in decisions], pa.int64()),
        "stop": pa.array([bool(d.stop) for d in decisions], pa.bool_()),
    }
    return pa.table(cols)


def decisions_from_arrays(episode_ids, active, position, candidates, scores, chosen, waypoint, tokens,
                          stop=None) -> pa.Table:
    """The same table from the evaluator's padded scan outputs without a Python loop over decisions.

    episode_ids (B,), active (B, S) bool, position (B, S, 3), candidates (B, S, R, N, 3),
    scores {term: (B, S, N)}, chosen (B, S), waypoint (B, S, 3), tokens (B, S), stop (B, S) or None."""
    active = np.asarray(active, bool)
    b_idx, s_idx = np.nonzero(active)
    cand = np.asarray(candidates, np.float64)[active]
    k, r, n = cand.shape[:3]
    inner = pa.ListArray.from_arrays(pa.array(np.arange(0, k * r * n + 1, n, dtype=np.int32)), _xyz(cand))
    cols = {
        "episode_id": pa.array(np.asarray(episode_ids, object)[b_idx].tolist(), pa.string()),
        "step": pa.array(s_idx.astype(np.int32)),
        "position": _xyz(np.asarray(position)[active]),
        "candidates": pa.ListArray.from_arrays(pa.array(np.arange(0, k * r + 1, r, dtype=np.int32)), inner),
        **{f"score_{t}": pa.ListArray.from_arrays(pa.array(np.arange(0, k * n + 1, n, dtype=np.int32)),
                                                  pa.array(np.asarray(scores[t], np.float64)[active].ravel()))
           for t in SCORE_TERMS},
        "chosen": pa.array(np.asarray(chosen)[active].astype(np.int32)),
        "waypoint": _xyz(np.asarray(waypoint)[active]),
        "tokens": pa.array(np.asarray(tokens)[active].astype(np.int64)),
        "stop": pa.array(np.zeros(k, bool) if stop is None else np.asarray(stop, bool)[active]),
    }
    return pa.table(cols)


# ---- config comparison ---------------------------------------------------------------------------------

def jsonable(obj):
    """Config → plain JSON types (tuples → lists, NumPy → Python), for storing and comparing."""
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def _flatten(obj, prefix=""):
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out if obj else {prefix[:-1]: {}}
    return {prefix[:-1]: obj}


# EvalConfig fields added after results were written without them, and what those results ran: streams
# "legacy" (the derivation before common random numbers), flight_chunk 0 (one vmap over the batch).
EVAL_BEFORE_FIELDS = {"streams": "legacy", "flight_chunk": 0}


def batching_hint(stored: Mapping, diff: Sequence[str]) -> str:
    """What to pass to resume a run whose flight chunks or tail differ (their defaults changed on 2026-12-23)."""
    ev = stored.get("eval") if isinstance(stored.get("eval"), dict) else {}
    flags = [f"--{k.replace('_', '-')} {ev[k]}" for k in BATCHING if f"eval.{k}" in diff and k in ev]
    return f" (resume with {' '.join(flags)}: what it ran)" if flags else ""


def eval_as_written(stored: Mapping, new: Mapping) -> dict:
    """A stored config's `eval` with each field of EVAL_BEFORE_FIELDS that it lacks and `new` (the `eval` it is
    resumed under) names set to what ran then, so the resume checks compare like with like."""
    return {**{k: v for k, v in EVAL_BEFORE_FIELDS.items() if k in new}, **stored}


def config_differences(stored: Mapping, new: Mapping, ignore: Iterable[str] = DEFAULT_IGNORED_CONFIG_KEYS):
    """Dotted keys whose values differ (or exist on one side only), ignoring `ignore` and their children."""
    a, b = _flatten(jsonable(dict(stored))), _flatten(jsonable(dict(new)))
    ignored = lambda key: any(key == i or key.startswith(i + ".") for i in ignore)  # noqa: E731
    return sorted(k for k in set(a) | set(b) if not ignored(k) and a.get(k, object()) != b.get(k, object()))


# ---- reading: the protocol's rule 2 -----------------------------------------------------------------------

def committed_ids(out_dir) -> set[str]:
    """Ids of the episodes committed in `out_dir`: those in episodes.parquet or in an episodes part."""
    out_dir = Path(out_dir)
    ids: set[str] = set()
    for p in [out_dir / "episodes.parquet", *part_files(out_dir / "episodes")]:
        if p.exists():
            ids.update(pq.read_table(p, columns=["episode_id"]).column("episode_id").to_pylist())
    return ids


def _read_tables(paths: Sequence[Path]) -> pa.Table | None:
    tables = [pq.read_table(p) for p in paths if p.exists()]
    return pa.concat_tables(tables, promote_options="default") if tables else None


def _ids(table: pa.Table | None) -> set[str]:
    return set(table.column("episode_id").to_pylist()) if table is not None else set()


def _rows(table: pa.Table | None, ids: set[str], keep: bool) -> pa.Table | None:
    """The rows of `table` whose episode_id is in `ids` (keep) or is not (not keep)."""
    if table is None:
        return None
    mask = pc.is_in(table.column("episode_id"), value_set=pa.array(sorted(ids), pa.string()))
    return table.filter(mask if keep else pc.invert(mask))


def _merge(a: pa.Table | None, b: pa.Table | None) -> pa.Table | None:
    return b if a is None else a if b is None else pa.concat_tables([a, b], promote_options="default")


def _load(out_dir: Path) -> tuple[pa.Table | None, pa.Table | None]:
    """(episodes, decisions) committed in `out_dir`. Per table: the consolidated file, plus the rows of the
    committed parts whose episodes it does not hold; decisions only of the episodes returned."""
    ep_parts = part_files(out_dir / "episodes")  # listed before the consolidated files are read: a part that
    # a concurrent consolidation merges is then in the file read (its rows dropped) or gone (read_run retries)
    eps = _read_tables([out_dir / "episodes.parquet"])
    dec = _read_tables([out_dir / "decisions.parquet"])
    eps = _merge(eps, _rows(_read_tables(ep_parts), _ids(eps), keep=False))
    dec = _merge(dec, _rows(_read_tables([out_dir / "decisions" / p.name for p in ep_parts]), _ids(dec),
                            keep=False))
    return eps, (_rows(dec, _ids(eps), keep=True) if eps is not None else None)


def read_run(out_dir) -> tuple[pa.Table | None, pa.Table | None, dict | None]:
    """(episodes, decisions, metrics) of a finished or running run; works mid-run (reads staged parts too).
    metrics is the stored metrics.json, None before the first consolidation."""
    out_dir = Path(out_dir)
    for attempt in range(3):  # a concurrent consolidation may delete a part between listing and reading it
        try:
            eps, dec = _load(out_dir)
            break
        except FileNotFoundError:
            if attempt == 2:
                raise
    mpath = out_dir / "metrics.json"
    return eps, dec, (json.loads(mpath.read_text()) if mpath.exists() else None)


# ---- the writer ----------------------------------------------------------------------------------------

class RunWriter:
    """Writes one run's results folder; resumable; one writer per folder.

    config: JSON-serialisable dict with everything needed to rerun; stored as config.json (plus "format").
    resume: continue an existing folder (refused with ConfigMismatchError naming the keys if the stored
      config differs outside `ignore_keys`); without it a folder holding committed episodes is refused
      (FileExistsError) unless overwrite=True. A run folder with no committed episode (a failed start) is
      started afresh either way.
    consolidate_every: merge staged parts into episodes.parquet / decisions.parquet and rewrite
      metrics.json after this many appends (0: only in finalize()).
    The folder is checked (`check_run_folder`) before anything is written, and locked while the writer is
    open: a second writer, in any process, is refused with RunFolderError. finalize() or close() unlock it.
    """

    def __init__(self, out_dir, config: dict, resume: bool = False, *, overwrite: bool = False,
                 ignore_keys: Iterable[str] = DEFAULT_IGNORED_CONFIG_KEYS, consolidate_every: int = 1,
                 metric_names: Sequence[str] = M.DEFAULT_METRICS, by: Sequence[str] = ("split", "difficulty"),
                 bootstrap: int = 1000, seed: int = 0):
        self.out_dir = Path(out_dir)
        self.config = jsonable(dict(config))
        self.consolidate_every = consolidate_every
        self._metric_args = dict(names=tuple(metric_names), by=tuple(by), bootstrap=bootstrap, seed=seed)
        self._lock = None
        check_target(self.out_dir, resume, overwrite)  # before anything is written; again under the lock
        created = make_folder(self.out_dir)
        try:
            self._lock = lock_folder(self.out_dir)
            self._open(resume, overwrite, ignore_keys)
        except BaseException:
            self.close()
            remove_created(created)
            raise

    def _open(self, resume: bool, overwrite: bool, ignore_keys: Iterable[str]) -> None:
        """Under the lock: the resume / overwrite checks, then the leftovers of a killed writer, config.json."""
        has_results = check_target(self.out_dir, resume, overwrite)
        cfg_path = self.out_dir / "config.json"
        if has_results and resume:
            stored = json.loads(cfg_path.read_text())
            stored.pop("format", None)
            if isinstance(stored.get("eval"), dict):   # written before some fields: what ran then
                stored["eval"] = eval_as_written(stored["eval"], self.config.get("eval") or {})
            diff = config_differences(stored, self.config, ignore_keys)
            if diff:
                raise ConfigMismatchError(
                    f"refusing to resume {self.out_dir}: the stored config.json differs in {', '.join(diff)}"
                    + batching_hint(stored, diff))
        elif has_results:  # overwrite
            for p in [*part_files(self.out_dir / "episodes"), *part_files(self.out_dir / "decisions")]:
                p.unlink()
            for name in ("episodes.parquet", "decisions.parquet", "metrics.json"):
                (self.out_dir / name).unlink(missing_ok=True)
        for tmp in self.out_dir.rglob(TMP_PATTERN):  # leftovers of a killed writer (none is running: the lock)
            tmp.unlink(missing_ok=True)
        for sub in ("episodes", "decisions"):
            (self.out_dir / sub).mkdir(exist_ok=True)
        ep_names = {p.name for p in part_files(self.out_dir / "episodes")}
        for p in part_files(self.out_dir / "decisions"):  # decisions of a batch that never committed
            if p.name not in ep_names:
                file_op("unlink-orphan")
                p.unlink()
        file_op("config")
        write_json(cfg_path, {**self.config, "format": RUN_FORMAT})
        self._done = committed_ids(self.out_dir)
        numbers = [int(p.stem.split("-")[1]) for sub in ("episodes", "decisions")
                   for p in part_files(self.out_dir / sub)]
        self._next_part = max(numbers) + 1 if numbers else 0
        self._appends = 0

    def done_episode_ids(self) -> set[str]:
        """Ids of the episodes already written (skip these when resuming)."""
        return set(self._done)

    def append(self, records: Sequence[M.EpisodeRecord], decisions: pa.Table | Sequence[DecisionRecord] = (),
               extra: Mapping[str, Sequence] | None = None) -> None:
        """Writes one finished batch: its decisions part, then its episodes part (the commit)."""
        if len(records) == 0:
            return
        ids = [r.episode_id for r in records]
        dup = sorted(set(ids) & self._done) or sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"episodes already written: {dup[:5]}")
        dec = decisions if isinstance(decisions, pa.Table) else decisions_table(list(decisions))
        name = f"part-{self._next_part:05d}.parquet"
        file_op("decisions-part")
        write_parquet(self.out_dir / "decisions" / name, dec)
        file_op("episodes-part")
        write_parquet(self.out_dir / "episodes" / name, episodes_table(records, extra))
        self._next_part += 1
        self._done.update(ids)
        self._appends += 1
        if self.consolidate_every and self._appends % self.consolidate_every == 0:
            self.consolidate()

    def consolidate(self) -> dict:
        """Merges staged parts into the top-level files, rewrites metrics.json, returns the metrics. Each
        consolidated file is written whole (in either order: rule 2 reads each table on its own), then the
        parts are deleted."""
        eps, dec = _load(self.out_dir)
        if eps is None:
            return {}
        file_op("decisions")
        write_parquet(self.out_dir / "decisions.parquet", dec if dec is not None else decisions_table([]))
        file_op("episodes")
        write_parquet(self.out_dir / "episodes.parquet", eps)
        for p in part_files(self.out_dir / "episodes"):
            file_op("unlink-episodes-part")
            p.unlink()
            file_op("unlink-decisions-part")
            (self.out_dir / "decisions" / p.name).unlink(missing_ok=True)
        result = M.compute_metrics(records_from_table(eps), **self._metric_args)
        file_op("metrics")
        write_json(self.out_dir / "metrics.json", {**merged_sections(self.out_dir), **result})
        return result

    def finalize(self) -> dict:
        """Consolidates, then closes."""
        try:
            return self.consolidate()
        finally:
            self.close()

    def close(self) -> None:
        """Releases the folder (removes the lock) without consolidating: the committed parts stay for a
        resume. Idempotent; finalize() calls it."""
        if self._lock is not None:
            (self.out_dir / LOCK_NAME).unlink(missing_ok=True)  # before unlocking: whoever locks next locks a new file
            self._lock.close()
            self._lock = None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.finalize()
        else:  # on Ctrl-C / errors the committed parts stay; --resume picks them up
            self.close()
        return False


# ---- sections of metrics.json that other layers merge in (the real-VLM counts: evaluation.runspec.close_host)

MERGED_SECTIONS = ("vlm",)


def merged_sections(out_dir) -> dict:
    """The MERGED_SECTIONS present in `out_dir`/metrics.json (kept when consolidate rewrites it)."""
    path = Path(out_dir) / "metrics.json"
    old = json.loads(path.read_text()) if path.exists() else {}
    return {k: old[k] for k in MERGED_SECTIONS if k in old}


def merge_metrics_section(out_dir, name: str, section) -> None:
    """Sets metrics.json[name] = section (name one of MERGED_SECTIONS) atomically; no metrics.json: nothing."""
    if name not in MERGED_SECTIONS:
        raise ValueError(f"{name!r} is not a merged section of metrics.json; valid: {list(MERGED_SECTIONS)}")
    path = Path(out_dir) / "metrics.json"
    if path.exists():
        write_json(path, {**json.loads(path.read_text()), name: section})


def metrics_from_disk(out_dir, **kwargs) -> dict:
    """Recomputes compute_metrics from episodes on disk (kwargs go to compute_metrics)."""
    eps, _, _ = read_run(out_dir)
    return M.compute_metrics(records_from_table(eps), **kwargs) if eps is not None else {}
