"""What a calibration writes at its end: the fitted knob file, the residual table (markdown and JSON) and the
convergence figure (docs/calibrate.md, "Outputs")."""

from __future__ import annotations

import json
import math
from pathlib import Path

from ttsjax.evaluation import knobs as K


def _fmt(v, digits: int = 2) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _ci(m: dict, metric: str):
    ci = m.get(f"{metric}_ci")
    return ci if isinstance(ci, list) and len(ci) == 2 and None not in ci else None


def residual_rows(targets, metrics: dict, start: dict | None, row_label: str) -> list[dict]:
    """One row per target: the target and its interval and tolerance, the simulated value and its bootstrap
    interval, the start's value, the normalised residual, met or not."""
    rows = []
    for t in targets:
        m = metrics.get(t.split) or {}
        sim = m.get(t.metric)
        below, above = t.tolerance
        r = t.residual(sim)
        start_value = ((start or {}).get(t.split) or {}).get(t.metric)
        rows.append({
            "row": row_label, "split": t.split, "metric": t.metric, "target": t.value, "interval": [t.lo, t.hi],
            "tolerance": [below, above], "weight": t.weight, "simulated": sim, "simulated_ci": _ci(m, t.metric),
            "n": m.get("n"), "start": start_value, "residual": r if math.isfinite(r) else None, "met": t.met(sim),
            "start_met": t.met(start_value) if start is not None else None,
        })
    return rows


def markdown(rows: list[dict], header: str) -> str:
    lines = [header, "",
             "| row | split | metric | target [interval] | tolerance − / + | simulated [95 % CI] | n | start | "
             "residual | met |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ci = r["simulated_ci"]
        sim = _fmt(r["simulated"]) + (f" [{_fmt(ci[0])}, {_fmt(ci[1])}]" if ci else "")
        lines.append(
            f"| {r['row']} | {r['split']} | {r['metric']} | {r['target']:.2f} [{r['interval'][0]:.2f}, "
            f"{r['interval'][1]:.2f}] | {r['tolerance'][0]:.2f} / {r['tolerance'][1]:.2f} | {sim} | "
            f"{r['n'] if r['n'] is not None else 'n/a'} | {_fmt(r['start'])} | "
            f"{_fmt(r['residual'])} | {'yes' if r['met'] else '**no**'} |")
    return "\n".join(lines)


def write_outputs(setup, sim, gens: list[dict], final: dict, checks: dict | None, out: Path) -> dict:
    """fitted_knobs.json, residuals.md / .json, convergence.png (each written atomically). Returns the residual
    document."""
    from ttsjax.world.files import atomic_write_text

    targets = setup.targets
    fitted_name = final["fitted"]
    fitted = final["candidates"][fitted_name]
    start = final["candidates"]["start"]
    rows = residual_rows(targets.targets, fitted["metrics"], start["metrics"], "fit")
    check_rows = []
    if checks:
        for c in targets.checks:
            got = checks["rows"].get(c.name)
            if got is not None:
                check_rows += residual_rows(c.targets, got["metrics"], None, f"check: {c.name}")
    met = sum(r["met"] for r in rows)
    doc = {
        "targets": {"name": targets.name, "path": targets.path, "label": targets.label, "floor": targets.floor},
        "fitted": fitted_name, "knobs": fitted["knobs"], "objective": fitted["objective"],
        "objective_start": start["objective"],
        "candidates": {n: {"objective": c["objective"]} for n, c in final["candidates"].items()},
        "met": met, "targets_total": len(rows), "generations": len(gens), "seed": final["seed"],
        "episodes_per_split": setup.episodes, "rows": rows, "checks": check_rows,
        "checks_met": sum(r["met"] for r in check_rows), "checks_total": len(check_rows),
    }
    base = K.read_knob_file(setup.base) if setup.base else {}
    knob_values = {**base, **fitted["knobs"]}
    K.write_knob_file(out / "fitted_knobs.json", knob_values, fit={
        "calibration": str(out), "targets": targets.name, "candidate": fitted_name,
        "objective": fitted["objective"], "met": f"{met} of {len(rows)}", "generations": len(gens),
        "population": setup.population, "episodes_per_split": setup.episodes, "seed": setup.seed,
        "fitted_knobs": [d.name for d in setup.dims],
        "run": setup.run_command("fitted_knobs.json", final["seed"]),
        "run_reproduces": "the simulated values of residuals.md (same episodes, the final evaluation's seed)"})
    atomic_write_text(out / "residuals.json", json.dumps(_clean(doc), indent=1, sort_keys=True) + "\n")
    head = (f"# Calibration residuals: {targets.name}\n\n"
            f"Fitted setting: `{fitted_name}` (objective {fitted['objective']:.3g}; the start's "
            f"{start['objective']:.3g}), {len(gens)} generations of {setup.population}, "
            f"{setup.episodes or 'all'} episodes per split, re-flown on fresh draws (seed {final['seed']}). "
            f"Targets met: **{met} of {len(rows)}** (within max(interval half-width, {targets.floor:g}) of the "
            "target, each side on its own; residual = (simulated − target) / that tolerance).\n\n"
            "Knobs: " + ", ".join(f"`{k}` = {v:.4g}" for k, v in fitted["knobs"].items()))
    text = markdown(rows, head)
    if check_rows:
        text += "\n\n" + markdown(check_rows, f"Checks (not fitted; fitted detector knobs): "
                                             f"{doc['checks_met']} of {len(check_rows)} met")
    atomic_write_text(out / "residuals.md", text + "\n")
    convergence_png(gens, setup.dims, out / "convergence.png", fitted["objective"])
    return doc


def _clean(x):
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def convergence_png(gens: list[dict], dims, path: Path, final_objective: float | None = None) -> None:
    """Best, median and best-so-far objective per generation (log scale); the optimiser mean's knobs in unit
    coordinates per generation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ttsjax.world.files import atomic_write

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4))
    g = list(range(1, len(gens) + 1))
    if gens:
        best = [x["objective_best"] for x in gens]
        med = [x["objective_median"] for x in gens]
        so_far = [min(best[: i + 1]) for i in range(len(best))]
        ax.plot(g, best, "o-", label="best of generation")
        ax.plot(g, med, "s--", label="median of generation")
        ax.plot(g, so_far, "k:", label="best so far")
        if final_objective is not None and math.isfinite(final_objective):
            ax.axhline(final_objective, color="tab:red", lw=1, label="fitted, fresh draws")
        ax.axhline(1.0, color="grey", lw=0.8)
        ax.set_yscale("log")
        for i, d in enumerate(dims):
            bx.plot(g, [x["mean_unit"][i] for x in gens], ".-", label=d.name)
    from matplotlib.ticker import MaxNLocator

    for a in (ax, bx):
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("generation")
    ax.set_ylabel("objective (mean squared normalised residual)")
    ax.set_title("convergence")
    ax.legend(fontsize=8)
    bx.set_xlabel("generation")
    bx.set_ylabel("optimiser mean, unit coordinate")
    bx.set_ylim(-0.02, 1.02)
    bx.set_title("knobs")
    if dims:
        bx.legend(fontsize=7, loc="best")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)
