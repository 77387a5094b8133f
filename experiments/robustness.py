"""Issue 14, part 4: how robust is each headline conclusion, over an ensemble of surrogate knob settings that are
all consistent with the single-pass evidence (docs/robustness.md; the library is `ttsjax.calibrate.robust`).

1. The ensemble. With --calibration DIR: the members of that calibration's generations (`gen-*.json`) whose stored
   metrics meet the targets (no flight). Otherwise rejection sampling: --candidates draws from a box prior around
   the default (each of --prior-knobs uniform within +-`--prior-width` of its default in the unit coordinates of its
   search bounds, `ttsjax.calibrate.space`), each flown as the calibration's single pass (Par 1, Ser 1, baseline
   protocol) on the first --fit-episodes of each target split, kept when every target of --targets (restricted to
   --fit-splits) is met within --tolerance-scale x sqrt(tolerance^2 + (1.96 x the simulated value's standard
   error)^2).
   Screening stops once --settings settings are kept.
2. Every setting (and the reference knobs: the hand-set set, `robust.STUDY_BASE`, or --calibration's start) flies
   every conclusion's arms on the first --episodes of --split with common random numbers, a chunk of settings at a
   time: per static group of arms one `run_many`.
3. Writes --out (default results/robustness/<name>/): config.json (the exact command and plan), screen/ and
   effects/ (one JSON per chunk, written whole: a killed run continues where it stopped when rerun), ensemble.json,
   per_setting.json (each setting's knobs and every conclusion's effect with its paired bootstrap interval),
   summary.json / summary.md ("How robust is each conclusion") and robustness.png.

    python experiments/robustness.py --name small --settings 64 --episodes 32
    python experiments/robustness.py --split ci_ts --episodes 4 --settings 2 --candidates 4 --fit-episodes 4 \\
        --fit-splits ci_ts --out /tmp/rob          # a smoke run (targets on ts mapped to ci_ts: --targets FILE)
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def parser():
    from ttsjax.cli import common

    ap = common.Parser(prog="ttsjax robustness", description=__doc__.splitlines()[0])
    ap.add_argument("--name", default="ensemble")
    ap.add_argument("--out", default=None, help="default results/robustness/<name>")
    ap.add_argument("--settings", type=common.positive_int, default=64, help="ensemble size wanted")
    ap.add_argument("--episodes", type=common.positive_int, default=32, help="first N episodes of --split")
    ap.add_argument("--split", default="ts")
    ap.add_argument("--calibration", default=None, help="take the ensemble from this calibration's generations")
    ap.add_argument("--candidates", type=common.positive_int, default=256, help="prior draws screened at most")
    ap.add_argument("--prior-knobs", default=",".join(_prior_knobs()))
    ap.add_argument("--prior-width", type=float, default=0.25)
    ap.add_argument("--targets", default=None, help="targets TOML (default: the paper's single pass)")
    ap.add_argument("--fit-splits", default="ts,uo", help="the targets' splits a setting must meet")
    ap.add_argument("--fit-episodes", type=common.positive_int, default=32, help="per target split, screening")
    ap.add_argument("--tolerance-scale", type=float, default=1.0)
    ap.add_argument("--chunk", type=common.positive_int, default=8, help="settings per batched program call")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--engine", default="rigid")
    ap.add_argument("--resolution", type=common.positive_int, default=16)
    ap.add_argument("--batch-size", type=common.positive_int, default=256)
    ap.add_argument("--bootstrap", type=common.positive_int, default=1000)
    ap.add_argument("--overwrite", action="store_true")
    ap.add_argument("--quiet", action="store_true")
    return ap


def _prior_knobs():
    from ttsjax.calibrate.robust import DEFAULT_PRIOR_KNOBS

    return DEFAULT_PRIOR_KNOBS


def restricted_targets(targets, splits_text: str, where: str = "--fit-splits"):
    """The targets of the named splits only; RobustnessError for a split the file has no target on."""
    from ttsjax.calibrate.robust import RobustnessError

    keep = [s.strip() for s in splits_text.split(",") if s.strip()]
    unknown = [s for s in keep if s not in targets.splits]
    if not keep or unknown:
        raise RobustnessError(f"{where}: {', '.join(unknown) or 'empty'}; the targets file has splits "
                              f"{', '.join(targets.splits)}")
    return dataclasses.replace(targets, targets=tuple(t for t in targets.targets if t.split in keep))


def check_numbers(a) -> None:
    from ttsjax.calibrate.robust import RobustnessError

    if not (math.isfinite(a.tolerance_scale) and a.tolerance_scale > 0):
        raise RobustnessError(f"--tolerance-scale must be a finite number > 0, got {a.tolerance_scale}")
    if not (math.isfinite(a.prior_width) and 0 < a.prior_width <= 1):
        raise RobustnessError(f"--prior-width must be in (0, 1], got {a.prior_width}")


def screen_prior(a, out, targets, dims, log):
    """Rejection sampling (module docstring): the kept settings [{"source", "knobs", "metrics", "consistency"}],
    and what was screened."""
    from ttsjax.calibrate import fit
    from ttsjax.calibrate import robust as R

    setup = fit.Setup(targets=targets, dims=dims, population=a.chunk, episodes=a.fit_episodes, seed=a.seed,
                      engine=a.engine, resolution=a.resolution, batch_size=a.batch_size, base=R.STUDY_BASE)
    sim = fit.Simulator(setup, max_settings=a.chunk)
    n = {s: sum(e.split == s for e in sim.episodes) for s in sim.splits}
    start = sim.start_knobs(dims)
    draws = R.prior_draws(dims, start, a.candidates, a.prior_width, a.seed)

    def compute(knob_sets):
        metrics = sim.evaluate(knob_sets, a.seed)
        return {"metrics": [{s: {k: v.get(k) for k in targets.metrics} for s, v in m.items()} for m in metrics]}

    def judged(docs):
        rows = []
        for d in docs:
            for knobs, m in zip(d["settings"], d["metrics"]):
                rows.append((knobs, m, R.consistency(targets.targets, m, n, a.tolerance_scale)))
        return rows

    docs = R.run_chunks(out / "screen", "screen", draws, a.chunk, compute, log,
                        until=lambda docs: sum(w <= 1.0 for *_x, w in judged(docs)) >= a.settings)
    rows = judged(docs)
    kept = [{"source": f"prior draw {i}", "knobs": k, "metrics": m, "consistency": w}
            for i, (k, m, w) in enumerate(rows) if w <= 1.0]
    screened = [{"draw": i, "consistency": w} for i, (_k, _m, w) in enumerate(rows)]
    wall = sum(d["wall_s"] for d in docs)
    return kept, {"screened": len(screened), "kept": len(kept), "episodes_per_split": n, "wall_s": wall,
                  "start": start, "draws": screened}


def main(argv=None) -> int:
    from ttsjax.cli import common

    a = parser().parse_args(argv)
    return common.run_command(lambda args: run(args, argv), a)


def run(a, argv=None) -> int:
    from ttsjax.cli import common

    common.setup_jax()
    import numpy as np

    from ttsjax.calibrate import fit
    from ttsjax.calibrate import robust as R
    from ttsjax.calibrate import space as SP
    from ttsjax.calibrate import targets as T
    from ttsjax.evaluation import runspec
    from ttsjax.evaluation.options import SettingsError

    log = (lambda line: None) if a.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    check_numbers(a)
    targets = restricted_targets(T.load_targets(a.targets), a.fit_splits)
    try:
        dims = SP.parse_knobs(a.prior_knobs)
    except SettingsError as e:
        raise R.RobustnessError(str(e).replace("--knobs", "--prior-knobs", 1)) from None
    runspec.resolve_splits(a.split)
    out = Path(a.out or ROOT / "results" / "robustness" / a.name)
    plan = {k: v for k, v in vars(a).items() if k not in ("out", "overwrite", "quiet", "name")}
    plan["arms"] = R.plan_arms()
    R.check_folder(out, plan, a.overwrite, "robustness")
    command = "python experiments/robustness.py " + " ".join(sys.argv[1:] if argv is None else argv)

    def start_folder():
        out.mkdir(parents=True, exist_ok=True)
        R.write_json(out / "config.json", {"kind": "robustness", "command": command, "plan": plan,
                                           "targets_text": targets.text})

    t_all = time.perf_counter()
    if a.calibration:      # the ensemble is known before anything is written
        cal = Path(a.calibration)
        gens = fit.load_generations(cal)
        cfg = R.read_json(cal / "config.json") or {}
        per = cfg.get("episodes_per_split")
        if not gens or not per:
            raise R.RobustnessError(f"--calibration {cal}: no finished generation (or no episodes_per_split in its "
                                    "config.json)")
        n = {s: per for s in targets.splits}
        kept = R.from_generations(gens, targets.targets, n, a.tolerance_scale)
        screen = {"screened": sum(len(g["population"]) for g in gens), "kept": len(kept), "episodes_per_split": n,
                  "wall_s": 0.0, "start": cfg.get("start"),
                  "draws": [{"consistency": R.consistency(targets.targets, m.get("metrics") or {}, n,
                                                          a.tolerance_scale)} for g in gens for m in g["population"]]}
        start = cfg.get("start") or {}      # the calibration's start: the reference row
    else:
        start_folder()
        kept, screen = screen_prior(a, out, targets, dims, log)
        start = screen["start"]
    if not kept:
        best = min((d["consistency"] for d in screen.get("draws", [])), default=math.inf)
        raise R.RobustnessError(f"empty ensemble: none of the {screen['screened']} settings screened meets the "
                                f"targets within --tolerance-scale {a.tolerance_scale:g} (closest: {best:.2f} times "
                                "its tolerance); raise --tolerance-scale or --candidates, or widen the prior")
    if a.calibration:
        start_folder()
    ensemble = kept[: a.settings]
    if len(ensemble) < a.settings:
        log(f"warning: only {len(ensemble)} of the {screen['screened']} settings screened are consistent "
            f"(wanted {a.settings})")
    R.write_json(out / "ensemble.json", {"screen": screen, "members": ensemble})

    args = fit.Setup(targets=targets, dims=dims, engine=a.engine, resolution=a.resolution,
                     batch_size=a.batch_size, seed=a.seed).run_args(split=a.split, episodes=a.episodes,
                                                                     surrogate_params=R.STUDY_BASE)
    _splits, episodes = runspec.load_episodes(args)
    bench = R.ConclusionBench(args, episodes, max_settings=a.chunk)
    ids = bench.ids

    def compute(knob_sets):
        success = bench.evaluate(knob_sets, a.seed)
        return {"episode_ids": ids, "success": {k: v.astype(int) for k, v in success.items()}}

    reference = dict(start)
    ref_doc = R.run_chunks(out / "effects", "reference", [reference], 1, compute, log)[0]
    docs = R.run_chunks(out / "effects", "chunk", [m["knobs"] for m in ensemble], a.chunk, compute, log)
    success = {k: np.concatenate([np.asarray(d["success"][k], bool) for d in docs]) for k in docs[0]["success"]}
    eff = R.effects(success, bootstrap=a.bootstrap, seed=a.seed)
    ref_eff = R.effects({k: np.asarray(v, bool) for k, v in ref_doc["success"].items()}, bootstrap=a.bootstrap,
                        seed=a.seed)
    rows = R.summarise(eff)
    per_setting = [{"index": i, "source": m["source"], "knobs": m["knobs"], "consistency": m["consistency"],
                    "effects": {c: {f: eff[c][f][i] for f in ("effect", "ci", "a", "b")} for c in eff}}
                   for i, m in enumerate(ensemble)]
    R.write_json(out / "per_setting.json", {"episodes": len(ids), "episode_ids": ids, "settings": per_setting})
    reference_row = {c: (float(ref_eff[c]["effect"][0]), *map(float, ref_eff[c]["ci"][0])) for c in ref_eff}
    timing = {"screen_s": screen["wall_s"], "effects_s": sum(d["wall_s"] for d in docs) + ref_doc["wall_s"],
              "this_session_s": time.perf_counter() - t_all}
    R.write_json(out / "summary.json", {"protocol": args.protocol, "rows": rows, "reference": reference_row,
                                        "reference_knobs": reference,
                                        "settings": len(ensemble), "episodes": len(ids), "split": a.split,
                                        "timing": timing, "screen": {k: v for k, v in screen.items() if k != "draws"}})
    text = (f"# How robust is each conclusion ({len(ensemble)} settings x {len(ids)} {a.split} episodes, "
            f"{args.protocol} protocol)\n\n"
            + R.summary_markdown(rows, reference_row)
            + f"\nEnsemble: {screen['kept']} of {screen['screened']} screened settings consistent with "
              f"{targets.name} on {', '.join(targets.splits)} at tolerance scale {a.tolerance_scale:g}; "
              f"the first {len(ensemble)} used. Command: `{command}`\n")
    from ttsjax.world.files import atomic_write_text

    atomic_write_text(out / "summary.md", text)
    figure(out / "robustness.png", eff, rows, reference_row)
    print(text)
    return 0


def figure(path: Path, eff: dict, rows: list[dict], reference: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(9, 0.55 * len(rows) + 1.2))
    rng = np.random.default_rng(0)
    for y, r in enumerate(rows[::-1]):
        e = np.asarray(eff[r["name"]]["effect"])
        ax.scatter(e, y + rng.uniform(-0.18, 0.18, e.size), s=9, alpha=0.5, color="tab:blue")
        ax.plot([r["p05"], r["p95"]], [y, y], color="k", lw=2)
        ax.plot([r["median"]], [y], "k|", ms=14, mew=2)
        ax.plot([reference[r["name"]][0]], [y], "D", color="tab:red", ms=6)
    ax.axvline(0, color="grey", lw=1)
    ax.set_yticks(range(len(rows)))
    ax.set_yticklabels([f"{r['label']}  ({100 * r['holds']:.0f} %)" for r in rows[::-1]], fontsize=8)
    ax.set_xlabel("B - A, SR points. dots: settings; bar: 5-95 %; |: median; red: reference knobs", fontsize=9)
    ax.set_title("How robust is each conclusion (claimed sign holds in the % given)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
