"""Issue 14, part 5: sensitivity of each headline conclusion to the knobs that decide outcomes, one knob at a time
(docs/robustness.md; the conclusions and their batched evaluation are `ttsjax.calibrate.robust`).

Every knob of --knobs (NAME=LO:HI, default `DEFAULT_KNOBS` below) is set to its low and its high end with every
other knob at its default; the default setting and each end fly every conclusion's arms on the first --episodes
of --split with common random numbers (per static group of arms one `run_many`, a chunk of settings at a time).
The neutral-reflection operator is a row of its own for the reflection conclusion: its effect with the anchored
draw (`--reflection neutral`, the default) and with the true no-op (`--reflection noop`), both from the default
setting's flights.

Writes --out (default results/sensitivity/<name>/): config.json (the exact command and plan), effects/ (one JSON per
chunk, written whole: a killed run continues when rerun), effects.json (each setting's effect per conclusion with
its paired bootstrap 95 % interval), summary.md (the table) and tornado.png.

    python experiments/sensitivity.py --name small --episodes 96
    python experiments/sensitivity.py --split ci_ts --episodes 4 --knobs surrogate.anchor=0:1 --out /tmp/sens
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# The knobs the issue names, each over a range around its default (default in brackets): how often the model looks
# where it flies [0.85], how far each proposal drops [0.8 m], how often a refinement shortens a blocked plan [0.5;
# with p_correct 0.4 the two stay <= 1], the neutral round's pull toward the plan [0.5], the Explore calls'
# correlation [0: independent], and how often the single pass follows the L1 hint [0.2] (the README's sign of
# "ERS vs single pass" turns on the hints).
DEFAULT_KNOBS = ("surrogate.p_obstacle_aware=0.6:0.98,surrogate.down_bias=0:2,surrogate.p_avoid=0.2:0.6,"
                 "surrogate.anchor=0:1,surrogate.candidate_correlation=0:0.8,surrogate.p_follow_hint=0.05:0.5")


def parser():
    from ttsjax.cli import common

    ap = common.Parser(prog="ttsjax sensitivity", description=__doc__.splitlines()[0])
    ap.add_argument("--name", default="one_at_a_time")
    ap.add_argument("--out", default=None, help="default results/sensitivity/<name>")
    ap.add_argument("--knobs", default=DEFAULT_KNOBS, help="NAME=LO:HI,... (knob names: docs/calibrate.md)")
    ap.add_argument("--episodes", type=common.positive_int, default=96, help="first N episodes of --split")
    ap.add_argument("--split", default="ts")
    ap.add_argument("--chunk", type=common.positive_int, default=4, help="settings per batched program call")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--engine", default="rigid")
    ap.add_argument("--resolution", type=common.positive_int, default=16)
    ap.add_argument("--batch-size", type=common.positive_int, default=256)
    ap.add_argument("--bootstrap", type=common.positive_int, default=1000)
    ap.add_argument("--overwrite", action="store_true")
    ap.add_argument("--quiet", action="store_true")
    return ap


def settings_of(dims) -> list[dict]:
    """[{"knob", "end", "value", "knobs"}]: the default (knob None) first, then each knob's low and high end; an
    end equal to the default value is not flown again (the default row stands for it)."""
    from ttsjax.evaluation import knobs as K
    from ttsjax.policy.proposers import SurrogateParams
    from ttsjax.sim.detector import DetectorParams

    def default(name):
        section, field = name.split(".", 1)
        if section == "surrogate":
            return float(getattr(SurrogateParams(), field))
        if field in K.STOP_FIELDS:
            return None
        return float(getattr(DetectorParams(), field))

    rows = [{"knob": None, "end": "default", "value": None, "knobs": {}}]
    for d in dims:
        for end, value in (("low", d.lo), ("high", d.hi)):
            rows.append({"knob": d.name, "end": end, "value": value, "knobs": {d.name: value},
                         "same_as_default": default(d.name) is not None and abs(value - default(d.name)) < 1e-12})
    return rows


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

    log = (lambda line: None) if a.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    dims = SP.parse_knobs(a.knobs)
    runspec.resolve_splits(a.split)
    out = Path(a.out or ROOT / "results" / "sensitivity" / a.name)
    plan = {k: v for k, v in vars(a).items() if k not in ("out", "overwrite", "quiet", "name")}
    plan["arms"] = R.plan_arms()
    R.check_folder(out, plan, a.overwrite, "sensitivity")
    out.mkdir(parents=True, exist_ok=True)
    command = "python experiments/sensitivity.py " + " ".join(sys.argv[1:] if argv is None else argv)
    R.write_json(out / "config.json", {"kind": "sensitivity", "command": command, "plan": plan,
                                       "knobs": [d.asdict() for d in dims]})
    rows = settings_of(dims)
    flown = [r for r in rows if not r.get("same_as_default")]
    args = fit.Setup(targets=T.load_targets(), dims=dims, engine=a.engine, resolution=a.resolution,
                     batch_size=a.batch_size, seed=a.seed).run_args(split=a.split, episodes=a.episodes,
                                                                     surrogate_params=R.STUDY_BASE)
    _splits, episodes = runspec.load_episodes(args)
    t0 = time.perf_counter()
    bench = R.ConclusionBench(args, episodes, max_settings=a.chunk)

    def compute(knob_sets):
        success = bench.evaluate(knob_sets, a.seed)
        return {"episode_ids": bench.ids, "success": {k: v.astype(int) for k, v in success.items()}}

    docs = R.run_chunks(out / "effects", "chunk", [r["knobs"] for r in flown], a.chunk, compute, log)
    success = {k: np.concatenate([np.asarray(d["success"][k], bool) for d in docs]) for k in docs[0]["success"]}
    eff = R.effects(success, bootstrap=a.bootstrap, seed=a.seed)
    index = {id(r): i for i, r in enumerate(flown)}
    for r in rows:
        i = index.get(id(r), 0)        # an end equal to the default: the default's flights
        r["effects"] = {c: {f: eff[c][f][i] for f in ("effect", "ci", "a", "b")} for c in eff}
    R.write_json(out / "effects.json", {"episodes": len(bench.ids), "split": a.split, "protocol": args.protocol,
                                        "settings": rows,
                                        "wall_s": sum(d["wall_s"] for d in docs),
                                        "this_session_s": time.perf_counter() - t0})
    text = markdown(rows, dims, command, len(bench.ids), a.split, args.protocol)
    from ttsjax.world.files import atomic_write_text

    atomic_write_text(out / "summary.md", text)
    tornado(out / "tornado.png", rows, dims)
    print(text)
    return 0


def _fmt(e) -> str:
    return f"{e['effect']:+.1f} [{e['ci'][0]:+.1f}, {e['ci'][1]:+.1f}]"


def table_rows(rows, dims):
    """[(conclusion, knob label, low label, low effect, high label, high effect)] incl. the operator row."""
    from ttsjax.calibrate import robust as R

    default = rows[0]["effects"]
    out = []
    for c in R.CONCLUSIONS:
        for d in dims:
            lo = next(r for r in rows if r["knob"] == d.name and r["end"] == "low")
            hi = next(r for r in rows if r["knob"] == d.name and r["end"] == "high")
            out.append((c, d.name.split(".", 1)[1], f"{d.lo:g}", lo["effects"][c.name], f"{d.hi:g}",
                        hi["effects"][c.name]))
        if c.name == "reflection_helps_vs_neutral":
            out.append((c, "neutral operator", "anchored draw", default[c.name], "no-op",
                        default["reflection_helps_vs_noop"]))
    return out


def markdown(rows, dims, command, episodes, split, protocol) -> str:
    default = rows[0]["effects"]
    lines = [f"# Sensitivity, one knob at a time ({episodes} {split} episodes, {protocol} protocol; SR points, B - A, "
             "paired bootstrap 95 %)", "",
             "| conclusion | hand-set knobs | knob | low | effect at low | high | effect at high |",
             "|---|---|---|---|---|---|---|"]
    for c, knob, lo_label, lo, hi_label, hi in table_rows(rows, dims):
        lines.append(f"| {c.label} | {_fmt(default[c.name])} | {knob} | {lo_label} | {_fmt(lo)} | {hi_label} | "
                     f"{_fmt(hi)} |")
    return "\n".join(lines) + f"\n\nCommand: `{command}`\n"


def tornado(path: Path, rows, dims) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ttsjax.calibrate import robust as R

    default = rows[0]["effects"]
    table = table_rows(rows, dims)
    n = len(R.CONCLUSIONS)
    cols = 2
    fig, axes = plt.subplots((n + cols - 1) // cols, cols, figsize=(12, 2.1 * ((n + cols - 1) // cols)))
    for ax, c in zip(axes.ravel(), R.CONCLUSIONS):
        mine = [t for t in table if t[0] is c]
        mine.sort(key=lambda t: abs(t[5]["effect"] - t[3]["effect"]))
        base = default[c.name]["effect"]
        for y, (*_x, lo, _hl, hi) in enumerate(mine):
            for e, color in ((lo, "tab:blue"), (hi, "tab:orange")):
                ax.barh(y, e["effect"] - base, left=base, color=color, alpha=0.8, height=0.6)
                ax.plot(e["ci"], [y, y], color=color, lw=0.8, alpha=0.6)
        ax.axvline(base, color="k", lw=1)
        ax.axvline(0, color="grey", lw=0.8, ls=":")
        ax.set_yticks(range(len(mine)))
        ax.set_yticklabels([f"{t[1]} ({t[2]} / {t[4]})" for t in mine], fontsize=7)
        ax.set_title(c.label, fontsize=8)
        ax.tick_params(axis="x", labelsize=7)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    fig.suptitle("One knob at a time: effect (SR points) at the low (blue) and high (orange) end, thin lines: "
                 "paired 95 % intervals; black: hand-set knobs", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
