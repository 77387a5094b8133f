"""Paired comparisons of runs on the same episodes (`ttsjax compare RUN_A RUN_B [RUN_C ...]`).

Each run folder's episodes (`results.read_run`: episodes.parquet and any staged parts) are matched by episode
id; every run after the first is compared with the first, A. For each metric of `METRICS` (SR, OSR, SPL in %,
NE in metres; the per-episode kernels of `ttsjax.evaluation.metrics`, so the values are those of metrics.json's
"all" group):
  a, b   the means over the matched episodes;
  diff   b - a (of the two reported means);
  ci     a paired percentile bootstrap 95 % interval of the mean difference: `bootstrap` resamples of the
         episode indices, the same indices for both runs (and for every metric and every comparison), drawn
         from `numpy.random.default_rng(seed)`;
  p      for SR and OSR (`PAIRED_TESTS`), McNemar's exact test: the two-sided binomial test at 1/2 on the
         discordant episodes (a success in one run only), `min(1, 2 P(X <= min(n01, n10)))`; None (JSON null)
         for SPL and NE, which are not binary.
Pairing removes the between-episode variance a difference of two independent intervals would carry; with
common random numbers (`EvalConfig.streams = "crn"`, the same seed) the two runs also share their random draws,
so the interval reflects the configurations' difference, not two independent draws of luck.

Errors a user can make (a missing or unreadable folder, a folder without episodes, different episode sets,
fewer than two runs, a bad resample count or seed) are `CompareError`, one line each.
"""

from __future__ import annotations

import json
from math import comb
from pathlib import Path
from typing import Sequence

import numpy as np

from ttsjax.evaluation import metrics as M
from ttsjax.evaluation import results as R

METRICS = ("SR", "OSR", "SPL", "NE")      # in the printed order; units from `metrics.METRICS`
PAIRED_TESTS = ("SR", "OSR")               # binary per episode: McNemar's exact p
DEFAULT_BOOTSTRAP = 2000
SHOWN_IDS = 5                              # missing episode ids named in an error


class CompareError(ValueError):
    """Runs that cannot be compared (the CLI prints it as `ttsjax: error: ...` and exits 2)."""


def load_run(folder) -> dict[str, M.EpisodeRecord]:
    """{episode id: record} of a run folder (finished or still running)."""
    path = Path(folder)
    if not path.exists():
        raise CompareError(f"run folder {folder} does not exist")
    if not path.is_dir():
        raise CompareError(f"{folder} is not a run folder (not a directory)")
    try:
        table = R.read_run(path)[0]
        records = R.records_from_table(table) if table is not None else []
    except Exception as e:  # a damaged parquet file, a table without the columns: one line, no traceback
        raise CompareError(f"cannot read the episodes of {folder}: {type(e).__name__}: {e}") from None
    if not records:
        raise CompareError(f"{folder} holds no episodes (no episodes.parquet or episodes/ parts)")
    out: dict[str, M.EpisodeRecord] = {}
    for r in records:
        if r.episode_id in out:
            raise CompareError(f"{folder} holds episode {r.episode_id} twice")
        out[r.episode_id] = r
    return out


def _ids(ids: Sequence[str]) -> str:
    shown = ", ".join(sorted(ids)[:SHOWN_IDS])
    return shown + (", ..." if len(ids) > SHOWN_IDS else "")


def check_same_episodes(a_name, a_ids, b_name, b_ids) -> None:
    """CompareError naming (the first few of) the ids one run has and the other lacks, with their counts."""
    missing, extra = set(a_ids) - set(b_ids), set(b_ids) - set(a_ids)
    if not (missing or extra):
        return
    parts = []
    if missing:
        parts.append(f"{len(missing)} episode(s) of {a_name} missing from {b_name} ({_ids(missing)})")
    if extra:
        parts.append(f"{len(extra)} episode(s) of {b_name} missing from {a_name} ({_ids(extra)})")
    raise CompareError("the runs hold different episodes: " + "; ".join(parts))


def mcnemar_p(a, b) -> float:
    """McNemar's exact two-sided p of paired binary outcomes a, b (n,): the binomial test at 1/2 on the
    discordant pairs, `min(1, 2 P(X <= min(n01, n10)))` with X ~ Binomial(n01 + n10, 1/2); 1 without any."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    n01, n10 = int(np.sum(~a & b)), int(np.sum(a & ~b))
    n = n01 + n10
    if n == 0:
        return 1.0
    tail = sum(comb(n, k) for k in range(min(n01, n10) + 1))      # exact integers: no underflow at large n
    return min(1.0, 2 * tail / 2**n)


def paired_bootstrap(diff: np.ndarray, index: np.ndarray) -> tuple[float, float]:
    """Percentile 95 % interval of the mean of per-episode differences `diff` (n,) over the resamples `index`
    (resamples, n) of episode indices."""
    means = diff[index].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def resample_index(n: int, bootstrap: int, seed: int) -> np.ndarray:
    """(bootstrap, n) episode indices drawn with replacement: one set shared by every metric and run."""
    return np.random.default_rng(seed).integers(0, n, size=(bootstrap, n))


def check_settings(bootstrap: int, seed: int) -> None:
    if isinstance(bootstrap, bool) or not isinstance(bootstrap, (int, np.integer)) or bootstrap < 1:
        raise CompareError(f"--bootstrap must be a positive integer, got {bootstrap!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed <= 2**32 - 1:
        raise CompareError(f"--seed must be in [0, 4294967295], got {seed!r}")


def compare_runs(folders: Sequence, bootstrap: int = DEFAULT_BOOTSTRAP, seed: int = 0) -> dict:
    """Every run after the first compared with the first (module docstring):
    {"runs": [folder, ...], "protocols": [each run's protocol from its config.json, None if unrecorded],
    "n": episodes, "comparisons": [{"run": folder, "metrics": {name: {"a": mean, "b": mean, "diff": b - a,
    "ci": [lo, hi], "p": McNemar p or None}}}]}. Means of SR, OSR, SPL in %, NE in m."""
    folders = [str(f) for f in folders]
    if len(folders) < 2:
        raise CompareError(f"compare needs at least two runs, got {len(folders)}")
    check_settings(bootstrap, seed)
    runs = [load_run(f) for f in folders]
    ids = sorted(runs[0])
    for name, run in zip(folders[1:], runs[1:]):
        check_same_episodes(folders[0], runs[0], name, run)
    values = [M.per_episode([run[i] for i in ids], METRICS) for run in runs]
    index = resample_index(len(ids), bootstrap, seed)
    base = values[0]
    comparisons = []
    for name, other in zip(folders[1:], values[1:]):
        out = {}
        for metric in METRICS:
            scale = M.get_metric(metric).scale
            va = np.asarray(base[metric][0], np.float64) * scale
            vb = np.asarray(other[metric][0], np.float64) * scale
            a, b = float(va.mean()), float(vb.mean())
            lo, hi = paired_bootstrap(vb - va, index)
            p = mcnemar_p(va > 0, vb > 0) if metric in PAIRED_TESTS else None
            out[metric] = {"a": a, "b": b, "diff": b - a, "ci": [lo, hi], "p": p}
        comparisons.append({"run": name, "metrics": out})
    return {"runs": folders, "protocols": [run_config(f).get("protocol") for f in folders], "n": len(ids),
            "comparisons": comparisons}


def run_config(folder) -> dict:
    """A run folder's config.json, {} when it has none or it is unreadable."""
    try:
        cfg = json.loads((Path(folder) / "config.json").read_text())
    except (OSError, ValueError):
        return {}
    return cfg if isinstance(cfg, dict) else {}


def run_settings(folder) -> str:
    """"protocol P, seed S, streams X" of a run folder's config.json ("" when it has none)."""
    cfg = run_config(folder)
    if not cfg:
        return ""
    out = f"protocol {cfg.get('protocol', 'legacy (written before the option)')}, seed {cfg.get('seed')}"
    if isinstance(cfg.get("eval"), dict):       # a run written before the option drew legacy streams
        out += f", streams {cfg['eval'].get('streams', 'legacy (written before the option)')}"
    return out


def format_comparison(result: dict, bootstrap: int) -> str:
    """The printed table: per comparison, one row per metric."""
    a = result["runs"][0]
    lines = []
    for c in result["comparisons"]:
        lines += [f"{c['run']} (B) against {a} (A): {result['n']} paired episodes, paired bootstrap 95 % "
                  f"interval ({bootstrap} resamples), McNemar's exact p",
                  f"| {'metric':<7} | {'A':>7} | {'B':>7} | {'B - A':>7} | {'95 % interval':>17} | {'p':>7} |",
                  "|---------|---------|---------|---------|-------------------|---------|"]
        for name, m in c["metrics"].items():
            unit = M.get_metric(name).unit
            label = f"{name} {unit}"
            p = f"{m['p']:7.3g}" if m["p"] is not None else f"{'-':>7}"
            ci = f"[{m['ci'][0]:+.1f}, {m['ci'][1]:+.1f}]"
            lines.append(f"| {label:<7} | {m['a']:7.1f} | {m['b']:7.1f} | {m['diff']:+7.1f} | {ci:>17} | {p} |")
        lines.append("")
    for f in result["runs"]:
        if settings := run_settings(f):
            lines.append(f"{f}: {settings}")
    return "\n".join(lines).rstrip()
