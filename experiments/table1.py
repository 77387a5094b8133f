"""Table 1 of the paper, replicated: Random, Fixed Action, Straight-to-goal, CMA (a learned policy trained here,
docs/learned.md), the single pass (Par 1, Ser 1) and Explore-Refine-Select (Par 3, Ser 2) on ts, uo, um;
NE, SR, OSR, SPL with bootstrap 95 % intervals, next to the paper's figures. Rows past the paper: Par 3, Ser 2
with the candidate-conditioned `corridor` safety term. Writes results/table1/: config.json, metrics.json,
table.md, table.csv. Each method's run
folder (results/table1/runs/<method>/, not committed) resumes after an interruption.

    python experiments/table1.py                      # full splits (3,005 episodes per method)
    python experiments/table1.py --episodes 32        # a quick look
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax.numpy as jnp  # noqa: E402

from ttsjax.evaluation import knobs as K  # noqa: E402
from ttsjax.evaluation import loop as EV  # noqa: E402
from ttsjax.evaluation import protocol  # noqa: E402
from ttsjax.world import episodes as E  # noqa: E402

SPLITS = ("ts", "uo", "um")
PAPER = {  # NE, SR, OSR, SPL per split (REFERENCE.md)
    "Random": {"ts": (222.20, 0.14, 0.21, 0.07), "uo": (260.14, 0.16, 0.16, 0.16), "um": (202.98, 0.0, 0.0, 0.0)},
    "Fixed Action": {"ts": (188.61, 2.27, 8.16, 1.40), "uo": (212.84, 3.66, 9.54, 2.16),
                     "um": (180.47, 0.52, 2.61, 0.39)},
    "CMA": {"ts": (135.73, 8.37, 18.72, 7.90), "uo": (155.79, 9.06, 16.06, 8.68), "um": (141.68, 2.30, 10.02, 2.16)},
    "TravelUAV (Par 1, Ser 1)": {"ts": (110.99, 22.94, 44.92, 19.50), "uo": (124.79, 24.48, 41.49, 21.53),
                                 "um": (143.08, 5.32, 15.45, 4.61)},
    "Ours (Par 3, Ser 2)": {"ts": (106.32, 24.96, 47.39, 20.93), "uo": (121.11, 25.76, 43.08, 22.66),
                            "um": (135.58, 6.26, 16.81, 5.26)},
}
# (row label, paper row, proposer, par, ser, safety, assistant, goal mode[, "fitted"]). The paper uses the L1
# assistant throughout; rows with assistant "none" are the same method without hints. Goal mode matters only
# where the score chooses (Par or Ser > 1). The paper's hint-free Fixed Action row is "keywords only".
METHODS = [
    ("Random", "Random", "random", 1, 1, "paper", "none", "oracle"),
    ("Fixed Action, instruction keywords only (no hints)", "Fixed Action", "fixed", 1, 1, "paper", "none", "oracle"),
    ("Fixed Action following the L1 hints (not the paper's row)", None, "fixed", 1, 1, "paper", "L1", "oracle"),
    ("Straight-to-goal (privileged)", None, "straight", 1, 1, "paper", "none", "oracle"),
    ("Surrogate, single pass (Par 1, Ser 1)", "TravelUAV (Par 1, Ser 1)", "surrogate", 1, 1, "paper", "L1",
     "oracle"),
    ("Surrogate, single pass (Par 1, Ser 1), no hints", None, "surrogate", 1, 1, "paper", "none", "oracle"),
    ("Surrogate, ERS (Par 3, Ser 2)", "Ours (Par 3, Ser 2)", "surrogate", 3, 2, "paper", "L1", "oracle"),
    ("Surrogate, ERS (Par 3, Ser 2), no hints", None, "surrogate", 3, 2, "paper", "none", "oracle"),
    ("Surrogate, ERS (Par 3, Ser 2), bearing goal", None, "surrogate", 3, 2, "paper", "L1", "bearing"),
    ("Surrogate, ERS (Par 3, Ser 2), bearing goal, no hints", None, "surrogate", 3, 2, "paper", "none", "bearing"),
    ("Surrogate, ERS (Par 3, Ser 2), paper_view safety", None, "surrogate", 3, 2, "paper_view", "L1", "oracle"),
    ("Surrogate, ERS (Par 3, Ser 2), paper_view safety, bearing goal", None, "surrogate", 3, 2, "paper_view", "L1",
     "bearing"),
    ("Surrogate, ERS (Par 3, Ser 2), corridor safety", None, "surrogate", 3, 2, "corridor", "L1", "oracle"),
    ("Surrogate, ERS (Par 3, Ser 2), corridor safety, bearing goal", None, "surrogate", 3, 2, "corridor", "L1",
     "bearing"),
    ("CMA (learned here), greedy (Par 1, Ser 1)", "CMA", "cma_greedy", 1, 1, "paper", "L1", "oracle"),
    ("CMA (learned here), greedy (Par 1, Ser 1), no hints", None, "cma_greedy", 1, 1, "paper", "none", "oracle"),
    ("CMA, ERS (Par 3, Ser 2), sampled", None, "cma", 3, 2, "paper", "L1", "oracle"),
    ("CMA, ERS (Par 3, Ser 2), sampled, corridor safety", None, "cma", 3, 2, "corridor", "L1", "oracle"),
    # the hint-free twins of the rows above that had none (appended, so the row numbers above stay)
    ("Surrogate, ERS (Par 3, Ser 2), paper_view safety, no hints", None, "surrogate", 3, 2, "paper_view", "none",
     "oracle"),
    ("Surrogate, ERS (Par 3, Ser 2), paper_view safety, bearing goal, no hints", None, "surrogate", 3, 2,
     "paper_view", "none", "bearing"),
    ("Surrogate, ERS (Par 3, Ser 2), corridor safety, no hints", None, "surrogate", 3, 2, "corridor", "none",
     "oracle"),
    ("Surrogate, ERS (Par 3, Ser 2), corridor safety, bearing goal, no hints", None, "surrogate", 3, 2, "corridor",
     "none", "bearing"),
    ("CMA, ERS (Par 3, Ser 2), sampled, no hints", None, "cma", 3, 2, "paper", "none", "oracle"),
    ("CMA, ERS (Par 3, Ser 2), sampled, corridor safety, no hints", None, "cma", 3, 2, "corridor", "none", "oracle"),
]
LEGACY_LEVELS = {"L1": "L1_lookahead", "L2": "L2_lookahead"}   # the hint levels under --protocol legacy
SCORE_FIT = Path("results/cma/score_fit.json")  # written by `python experiments/train_cma.py --fit-score-only`


def score_params(ev, method, safety):
    """The run's score parameters: the paper's, or weights and alpha fitted on train poses (docs/learned.md)."""
    params = ev.default_params(method[3], method[4])
    if len(method) < 9:
        return params
    fit = json.loads(SCORE_FIT.read_text())[safety]
    return params.replace(score=params.score.replace(weights=jnp.asarray(fit["weights_normalised"], jnp.float32),
                                                     alpha=jnp.float32(fit["alpha"])))


def slug(label: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in label.lower()).strip("_")


def fmt(m, key):
    v, ci = m.get(key), m.get(f"{key}_ci")
    if v is None:
        return "n/a"
    return f"{v:.1f} [{ci[0]:.1f}, {ci[1]:.1f}]" if ci and None not in ci else f"{v:.1f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=None, help="first N of each split (default: all)")
    ap.add_argument("--engine", default="rigid", help="rigid (default here: agrees with mjx to 5e-7 m) or mjx")
    ap.add_argument("--resolution", type=int, default=16)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--protocol", default="baseline", choices=sorted(protocol.PROTOCOLS),
                    help="evaluation rules (docs/protocol.md); legacy regenerates the tables before 2026-12-15")
    ap.add_argument("--only", default=None, help="comma-separated row numbers (1-based) to run, default all")
    ap.add_argument("--surrogate-params", default=None, metavar="FILE",
                    help="a knob file (`ttsjax calibrate`'s fitted_knobs.json) or built-in knob set (handset, "
                         "paper_single_pass) in place of the protocol's: its surrogate knobs on every surrogate "
                         "row, its detector knobs on every row; labels name it")
    ap.add_argument("--out", default="results/table1")
    args = ap.parse_args()
    knob_set = args.surrogate_params or protocol.knob_set(args.protocol)
    protocol.default_knobs(args.protocol, spec=args.surrogate_params)   # a bad file fails before anything runs
    preset = protocol.protocol(args.protocol)
    methods = METHODS if args.only is None else [METHODS[int(i) - 1] for i in args.only.split(",")]
    out = Path(args.out)
    eps = []
    for s in SPLITS:
        eps += E.load_split(s)[: args.episodes] if args.episodes else E.load_split(s)
    rows, timings = [], {}
    for method in methods:
        label, paper_row, proposer, par, ser, safety, level, goal = method[:8]
        rules = dict(preset["config"])
        rules["assistant"] = LEGACY_LEVELS.get(level, level) if args.protocol == "legacy" else level
        config = EV.EvalConfig(proposer=proposer, p_max=par, s_max=ser, safety=safety, goal_mode=goal,
                               engine=args.engine, resolution=args.resolution, batch_size=args.batch_size, **rules)
        ev = EV.Evaluator(config)
        params = score_params(ev, method, safety).replace(
            **{k: jnp.float32(v) for k, v in preset["params"].items()})
        applied = protocol.default_knobs(args.protocol, proposer == "surrogate", args.surrogate_params)
        params = K.apply_knobs(params, applied)
        if args.surrogate_params:   # not the protocol's knobs: the row's label names them
            label = f"{label} [knobs: {args.surrogate_params}]"
        run_config = {"method": label, "protocol": args.protocol, "eval": dataclasses.asdict(config), "par": par,
                      "ser": ser, "episodes_per_split": args.episodes, "seed": args.seed,
                      "detect_prob": float(params.detect_prob), "false_stop_prob": float(params.false_stop_prob),
                      "knobs": {"set": knob_set, "applied": applied}}
        if len(method) > 8:
            run_config["score"] = {"weights": params.score.weights.tolist(), "alpha": float(params.score.alpha)}
        t0 = time.perf_counter()
        run_dir = out / "runs" / args.protocol / slug(label)
        _, metrics, timing = EV.evaluate(eps, config, params, out_dir=run_dir, evaluator=ev,
                                         run_config=run_config, resume=True, seed=args.seed)
        timing_file = run_dir / "timing.json"    # a resumed method keeps the wall time of the run that made it
        if timing["episodes"] == len(eps) or not timing_file.exists():
            timing_file.write_text(json.dumps({"wall_s": time.perf_counter() - t0, "episodes": timing["episodes"]}))
        timings[label] = json.loads(timing_file.read_text())["wall_s"]
        rows.append((label, paper_row, metrics))
        print(f"{label}: " + "  ".join(f"{s} SR {metrics[s]['SR']:.1f}" for s in SPLITS if s in metrics)
              + f"  ({timings[label]:.0f} s)", flush=True)
    header = ["method"] + [f"{s.upper()} {k}" for s in SPLITS for k in ("NE", "SR", "OSR", "SPL")]
    md = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    table_csv = []
    for label, paper_row, metrics in rows:
        md.append("| " + " | ".join([label] + [fmt(metrics.get(s, {}), k) for s in SPLITS
                                               for k in ("NE", "SR", "OSR", "SPL")]) + " |")
        if paper_row:
            md.append("| " + " | ".join([f"*paper: {paper_row}*"] + [f"*{v:.2f}*" for s in SPLITS
                                                                      for v in PAPER[paper_row][s]]) + " |")
        for s in SPLITS:
            m = metrics.get(s, {})
            table_csv.append({"method": label, "protocol": args.protocol, "knobs": knob_set, "split": s,
                              **{k: m.get(k) for k in (
                "n", "NE", "SR", "OSR", "SPL", "collision", "tokens", "decisions")},
                **{k: v for k, v in m.items() if k.startswith("cause_") and not k.endswith(("_ci", "_n"))},
                **{f"{k}_lo": (m.get(f"{k}_ci") or [None, None])[0] for k in ("SR", "OSR", "SPL", "NE")},
                **{f"{k}_hi": (m.get(f"{k}_ci") or [None, None])[1] for k in ("SR", "OSR", "SPL", "NE")}})
    md.append("")
    causes = sorted({k for _, _, m in rows for s in SPLITS for k in m.get(s, {})
                     if k.startswith("cause_") and not k.endswith(("_ci", "_n"))})
    if causes:  # how each row's episodes ended (docs/results.md: the primary cause of each episode)
        md += ["How episodes ended (% of each split's episodes, ts / uo / um):", "",
               "| method | " + " | ".join(c[len("cause_"):].replace("_", " ") for c in causes) + " |",
               "|" + "---|" * (len(causes) + 1)]
        for label, _, metrics in rows:
            md.append(f"| {label} | " + " | ".join(" / ".join(
                f"{metrics.get(s, {}).get(c, float('nan')):.1f}" for s in SPLITS) for c in causes) + " |")
        md.append("")
    counts = ", ".join(f"{s} {sum(e.split == s for e in eps)}" for s in SPLITS)
    source = "--surrogate-params" if args.surrogate_params else "the protocol's default"
    md.insert(0, f"Protocol: **{args.protocol}** (docs/protocol.md), knobs **{knob_set}** ({source}; "
              "`ttsjax.evaluation.knobs`); every row below ran under them.\n")
    md.append(f"Episodes per method: {len(eps)} ({counts}); physics `{args.engine}`, {args.resolution}² depth "
              "views; intervals are bootstrap 95 % (1,000 resamples).")
    md.append("Wall time per method (2 CPU cores): " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()))
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text("\n".join(md) + "\n")
    with open(out / "table.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table_csv[0]))
        w.writeheader()
        w.writerows(table_csv)
    (out / "metrics.json").write_text(json.dumps({label: m for label, _, m in rows}, indent=1))
    (out / "config.json").write_text(json.dumps({"command": "python experiments/table1.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None),
        "protocol": args.protocol, "protocol_settings": preset, "knobs": knob_set,
        "methods": [dict(zip(("label", "paper_row", "proposer", "par", "ser", "safety", "assistant", "goal_mode",
                              "score"), m)) for m in methods],
        "timings_s": timings}, indent=1))
    print("\n".join(md))


if __name__ == "__main__":
    main()
