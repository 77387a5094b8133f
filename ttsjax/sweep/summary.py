"""The sweep's summary table: summary.csv (full precision) and summary.md (the results/README.md style), one
row per configuration, its varied settings then per split the metrics. The driver alone writes it."""

from __future__ import annotations

import csv
import io
from typing import Any

from ttsjax.sweep.spec import Sweep, fmt_value

SUMMARY_METRICS = (("SR", "SR %"), ("OSR", "OSR %"), ("NE", "NE m"), ("SPL", "SPL %"),
                   ("collision", "collision %"), ("tokens", "tokens/episode"))


def _split_metrics(metrics: dict, split: str) -> dict:
    return metrics.get(split) or metrics.get(split.upper()) or {}


def cause_keys(metrics: dict) -> list[str]:
    """The failure-cause metrics (`cause_*`, in their order) that any configuration's metrics report: a run
    with a baseline rule on reports them (`ttsjax.evaluation.settings.metric_names`); summary.csv then has a
    column per split for each."""
    from ttsjax.evaluation.metrics import CAUSES

    found = set()
    for m_all in metrics.values():
        for m in (m_all or {}).values():
            if isinstance(m, dict):
                found |= {k for k in m if k.startswith("cause_") and not k.endswith(("_ci", "_n"))}
    order = [f"cause_{c}" for c in CAUSES]      # one order, whether the metrics were just computed or read back
    return [k for k in order if k in found] + sorted(found - set(order))


def summary_rows(sweep: Sweep, metrics: dict) -> tuple[list[str], list[dict]]:
    """(splits, rows): one row per configuration, its varied settings then per split the metrics (and the
    failure causes, `cause_keys`, where reported)."""
    splits: list[str] = []
    for c in sweep.configs:
        splits += [s for s in c.splits if s not in splits]
    causes = cause_keys(metrics)
    rows = []
    for c in sweep.configs:
        row: dict[str, Any] = {"configuration": c.name, **{k: c.varied[k] for k in sweep.varied_keys}}
        m_all = metrics.get(c.name)
        for s in splits:
            m = _split_metrics(m_all, s) if m_all is not None and s in c.splits else {}
            for key, _ in SUMMARY_METRICS:
                row[f"{s}_{key}"] = m.get(key)
            ci = m.get("SR_ci") or [None, None]
            row[f"{s}_SR_lo"], row[f"{s}_SR_hi"] = ci[0], ci[1]
            row[f"{s}_n"] = m.get("n")
            for key in causes:
                row[f"{s}_{key}"] = m.get(key)
        rows.append(row)
    return splits, rows


def write_summary(sweep: Sweep, metrics: dict) -> list[dict]:
    """summary.csv (full precision) and summary.md (the results/README.md style); rows of unfinished
    configurations are empty."""
    from ttsjax.evaluation import results as R

    splits, rows = summary_rows(sweep, metrics)
    keys = ["configuration", *sweep.varied_keys]
    for s in splits:
        keys += [f"{s}_{k}" for k, _ in SUMMARY_METRICS[:1]] + [f"{s}_SR_lo", f"{s}_SR_hi"]
        keys += [f"{s}_{k}" for k, _ in SUMMARY_METRICS[1:]] + [f"{s}_n"]
        keys += [f"{s}_{k}" for k in cause_keys(metrics)]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(keys)
    for r in rows:
        w.writerow(["" if r[k] is None else fmt_value(r[k]) if k in sweep.varied_keys else r[k] for k in keys])
    R.atomic_write(sweep.out / "summary.csv", lambda tmp: tmp.write_text(buf.getvalue()))
    R.atomic_write(sweep.out / "summary.md", lambda tmp: tmp.write_text(format_summary(sweep, splits, rows) + "\n"))
    return rows


def _md(v, digits: int = 1) -> str:
    return "" if v is None else f"{v:.{digits}f}"


def format_summary(sweep: Sweep, splits, rows) -> str:
    """The Markdown table: varied settings, then per split SR % [95 % CI], OSR, NE, SPL, collision, tokens."""
    multi = len(splits) > 1
    head = ["configuration", *sweep.varied_keys]
    for s in splits:
        p = f"{s.upper()} " if multi else ""
        head += [f"{p}SR % [95 % CI]", f"{p}OSR %", f"{p}NE m", f"{p}SPL %", f"{p}collision %",
                 f"{p}tokens/episode", f"{p}episodes"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["configuration"], *(fmt_value(r[k]) for k in sweep.varied_keys)]
        for s in splits:
            sr = "" if r[f"{s}_SR"] is None else (
                f"{r[f'{s}_SR']:.1f} [{_md(r[f'{s}_SR_lo'])}, {_md(r[f'{s}_SR_hi'])}]")
            cells += [sr, _md(r[f"{s}_OSR"]), _md(r[f"{s}_NE"]), _md(r[f"{s}_SPL"]), _md(r[f"{s}_collision"]),
                      _md(r[f"{s}_tokens"], 0), "" if r[f"{s}_n"] is None else str(r[f"{s}_n"])]
        lines.append("| " + " | ".join(cells) + " |")
    c0 = sweep.configs[0].settings
    lines.append(f"\nSweep `{sweep.name}` ({sweep.grid_file}): {len(sweep.configs)} configurations in "
                 f"{len(sweep.groups)} groups; physics `{c0['engine']}`, {c0['resolution']}² views, seed "
                 f"{c0['seed']} unless varied. Intervals are bootstrap 95 % (1,000 resamples).")
    return "\n".join(lines)

