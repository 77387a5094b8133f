"""The results folder of one run: config.json, episodes/decisions parquet, metrics.json (docs/results.md).

Layout of `out_dir`:
  config.json                     the resolved run config (compared on resume)
  episodes.parquet                one row per finished episode (consolidated)
  decisions.parquet               one row per decision (consolidated)
  metrics.json                    compute_metrics over episodes.parquet
  episodes/part-NNNNN.parquet     staged batches not yet consolidated (empty after a clean finish)
  decisions/part-NNNNN.parquet    the same batches' decisions

Every file is written to a temporary name in the same folder and moved into place with `os.replace`
(`ttsjax.world.files`), so a reader (or a crash) never sees a half-written file. A batch is committed by its
episodes part, written after its decisions part: an episode is done iff its id is in episodes.parquet or in an
episodes part.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ttsjax.evaluation import metrics as M
from ttsjax.world.files import TMP_PATTERN, atomic_write

XYZ = pa.list_(pa.float64(), 3)
DEFAULT_IGNORED_CONFIG_KEYS = frozenset({"resume", "overwrite", "out_dir", "notes"})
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


def config_differences(stored: Mapping, new: Mapping, ignore: Iterable[str] = DEFAULT_IGNORED_CONFIG_KEYS):
    """Dotted keys whose values differ (or exist on one side only), ignoring `ignore` and their children."""
    a, b = _flatten(jsonable(dict(stored))), _flatten(jsonable(dict(new)))
    ignored = lambda key: any(key == i or key.startswith(i + ".") for i in ignore)  # noqa: E731
    return sorted(k for k in set(a) | set(b) if not ignored(k) and a.get(k, object()) != b.get(k, object()))


# ---- the writer ----------------------------------------------------------------------------------------

def part_files(folder: Path) -> list[Path]:
    return sorted(folder.glob("part-*.parquet")) if folder.is_dir() else []


def _read_tables(paths: Sequence[Path]) -> pa.Table | None:
    tables = [pq.read_table(p) for p in paths if p.exists()]
    return pa.concat_tables(tables, promote_options="default") if tables else None


def _filter_ids(table: pa.Table | None, ids: set[str], keep: bool) -> pa.Table | None:
    if table is None or not ids:
        return table
    mask = np.isin(np.asarray(table.column("episode_id").to_pylist(), object), list(ids))
    return table.filter(pa.array(mask if keep else ~mask))


def _load(out_dir: Path) -> tuple[pa.Table | None, pa.Table | None]:
    """Consolidated files plus staged parts; parts already consolidated (crash mid-consolidation) dropped."""
    eps = _read_tables([out_dir / "episodes.parquet"])
    dec = _read_tables([out_dir / "decisions.parquet"])
    done = set(eps.column("episode_id").to_pylist()) if eps is not None else set()
    ep_parts = part_files(out_dir / "episodes")
    committed = [out_dir / "decisions" / p.name for p in ep_parts]
    new_eps = _filter_ids(_read_tables(ep_parts), done, keep=False)
    new_dec = _filter_ids(_read_tables(committed), done, keep=False)
    merge = lambda a, b: b if a is None else a if b is None else pa.concat_tables(  # noqa: E731
        [a, b], promote_options="default")
    return merge(eps, new_eps), merge(dec, new_dec)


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


class RunWriter:
    """Writes one run's results folder; resumable.

    config: JSON-serialisable dict with everything needed to rerun; stored as config.json.
    resume: continue an existing folder (refused with ConfigMismatchError naming the keys if the stored
      config differs outside `ignore_keys`); without it an existing run is refused unless overwrite=True.
    consolidate_every: merge staged parts into episodes.parquet / decisions.parquet and rewrite
      metrics.json after this many appends (0: only in finalize()).
    """

    def __init__(self, out_dir, config: dict, resume: bool = False, *, overwrite: bool = False,
                 ignore_keys: Iterable[str] = DEFAULT_IGNORED_CONFIG_KEYS, consolidate_every: int = 1,
                 metric_names: Sequence[str] = M.DEFAULT_METRICS, by: Sequence[str] = ("split", "difficulty"),
                 bootstrap: int = 1000, seed: int = 0):
        self.out_dir = Path(out_dir)
        self.config = jsonable(dict(config))
        self.consolidate_every = consolidate_every
        self._metric_args = dict(names=tuple(metric_names), by=tuple(by), bootstrap=bootstrap, seed=seed)
        cfg_path = self.out_dir / "config.json"
        existing = cfg_path.exists() or (self.out_dir / "episodes.parquet").exists() or part_files(
            self.out_dir / "episodes")
        if existing and resume and cfg_path.exists():
            diff = config_differences(json.loads(cfg_path.read_text()), self.config, ignore_keys)
            if diff:
                raise ConfigMismatchError(
                    f"refusing to resume {self.out_dir}: the stored config.json differs in {', '.join(diff)}")
        elif existing and not resume:
            if not overwrite:
                raise FileExistsError(f"{self.out_dir} holds a run; pass resume=True or overwrite=True")
            for p in [*part_files(self.out_dir / "episodes"), *part_files(self.out_dir / "decisions")]:
                p.unlink()
            for name in ("episodes.parquet", "decisions.parquet", "metrics.json"):
                (self.out_dir / name).unlink(missing_ok=True)
        for sub in ("episodes", "decisions"):
            (self.out_dir / sub).mkdir(parents=True, exist_ok=True)
        for tmp in self.out_dir.rglob(TMP_PATTERN):  # leftovers of a killed writer
            tmp.unlink(missing_ok=True)
        ep_names = {p.name for p in part_files(self.out_dir / "episodes")}
        for p in part_files(self.out_dir / "decisions"):  # decisions of a batch that never committed
            if p.name not in ep_names:
                p.unlink()
        write_json(cfg_path, self.config)
        self._done = self._read_done_ids()
        parts = part_files(self.out_dir / "episodes")
        self._next_part = int(parts[-1].stem.split("-")[1]) + 1 if parts else 0
        self._appends = 0

    def _read_done_ids(self) -> set[str]:
        ids: set[str] = set()
        for p in [self.out_dir / "episodes.parquet", *part_files(self.out_dir / "episodes")]:
            if p.exists():
                ids.update(pq.read_table(p, columns=["episode_id"]).column("episode_id").to_pylist())
        return ids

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
        write_parquet(self.out_dir / "decisions" / name, dec)
        write_parquet(self.out_dir / "episodes" / name, episodes_table(records, extra))
        self._next_part += 1
        self._done.update(ids)
        self._appends += 1
        if self.consolidate_every and self._appends % self.consolidate_every == 0:
            self.consolidate()

    def consolidate(self) -> dict:
        """Merges staged parts into the top-level files, rewrites metrics.json, returns the metrics."""
        eps, dec = _load(self.out_dir)
        if eps is None:
            return {}
        write_parquet(self.out_dir / "decisions.parquet", dec if dec is not None else decisions_table([]))
        write_parquet(self.out_dir / "episodes.parquet", eps)
        for p in part_files(self.out_dir / "episodes"):  # consolidated first, so a crash here loses nothing
            p.unlink()
            (self.out_dir / "decisions" / p.name).unlink(missing_ok=True)
        result = M.compute_metrics(records_from_table(eps), **self._metric_args)
        write_json(self.out_dir / "metrics.json", {**merged_sections(self.out_dir), **result})
        return result

    def finalize(self) -> dict:
        return self.consolidate()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:  # on Ctrl-C / errors the committed parts stay; --resume picks them up
            self.finalize()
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
