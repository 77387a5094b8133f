"""Tables 2-3 and the compute-vs-accuracy figure: Par in {1, 2, 3} at Ser 1, Ser in {1, 2} at Par 1, and (3, 2),
on `ts`, with the published `paper` safety and with the candidate-conditioned `corridor` safety; extended to
larger Par and Ser (corridor) to see where SR stops rising. One compiled program per (safety, P_max, S_max):
Par and Ser are traced, so the configurations below one maximum share it. Writes results/par_ser/:
config.json, metrics.json, table.md, table.csv, compute_vs_sr.png. Run folders (not committed) resume.

    python experiments/par_ser.py                  # full ts (1,418 episodes per configuration)
    python experiments/par_ser.py --episodes 64    # a quick look
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ttsjax.evaluation import loop as EV  # noqa: E402
from ttsjax.world import episodes as E  # noqa: E402

PAPER_CONFIGS = [(1, 1), (2, 1), (3, 1), (1, 2), (3, 2)]
EXTENDED = [(5, 2), (8, 2), (3, 4)]
PAPER_TS = {(1, 1): 22.94, (2, 1): 23.06, (3, 1): 23.27, (1, 2): 24.54, (3, 2): 24.96}
PAPER_TOKENS = {(1, 1): 6705, (3, 2): 38315}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--engine", default="rigid")
    ap.add_argument("--resolution", type=int, default=16)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--out", default="results/par_ser")
    args = ap.parse_args()
    out = Path(args.out)
    eps = E.load_split("ts")[: args.episodes] if args.episodes else E.load_split("ts")
    plan = [("paper", c) for c in PAPER_CONFIGS] + [("corridor", c) for c in PAPER_CONFIGS + EXTENDED]
    evaluators: dict = {}
    rows = []
    for safety, (par, ser) in plan:
        p_max, s_max = max(3, par), max(2, ser)
        key = (safety, p_max, s_max)
        if key not in evaluators:  # one compiled program serves every Par <= p_max, Ser <= s_max
            evaluators[key] = EV.Evaluator(EV.EvalConfig(p_max=p_max, s_max=s_max, safety=safety,
                                                         engine=args.engine, resolution=args.resolution,
                                                         batch_size=args.batch_size))
        ev = evaluators[key]
        t0 = time.perf_counter()
        run_config = {"eval": ev.config.__dict__, "par": par, "ser": ser, "episodes": len(eps)}
        _, metrics, _ = EV.evaluate(eps, ev.config, ev.default_params(par, ser), evaluator=ev,
                                    out_dir=out / "runs" / f"{safety}_p{par}_s{ser}", run_config=run_config,
                                    resume=True)
        m = metrics["ts"]
        rows.append({"safety": safety, "par": par, "ser": ser, "calls_per_decision": par * ser, "n": m["n"],
                     "SR": m["SR"], "SR_lo": m["SR_ci"][0], "SR_hi": m["SR_ci"][1], "OSR": m["OSR"], "NE": m["NE"],
                     "SPL": m["SPL"], "collision": m["collision"], "tokens": m["tokens"],
                     "decisions": m["decisions"], "paper_SR": PAPER_TS.get((par, ser)) if safety == "paper" else None,
                     "seconds": time.perf_counter() - t0})
        print(f"{safety:8s} Par {par} Ser {ser}: SR {m['SR']:.1f} [{m['SR_ci'][0]:.1f}, {m['SR_ci'][1]:.1f}]  "
              f"collision {m['collision']:.1f}  tokens/episode {m['tokens']:.0f}", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "table.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    md = ["| safety | Par | Ser | SR % [95 % CI] | paper SR % | OSR % | NE m | SPL % | collision % | tokens/episode |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['safety']} | {r['par']} | {r['ser']} | {r['SR']:.1f} [{r['SR_lo']:.1f}, {r['SR_hi']:.1f}] | "
                  f"{r['paper_SR'] if r['paper_SR'] is not None else ''} | {r['OSR']:.1f} | {r['NE']:.1f} | "
                  f"{r['SPL']:.1f} | {r['collision']:.1f} | {r['tokens']:.0f} |")
    md.append(f"\n`ts`, {len(eps)} episodes per row, physics `{args.engine}`, {args.resolution}² views, surrogate VLM "
              "(reflection helps), assistant L1. Paper tokens per episode: (1, 1) 6,705; (3, 2) 38,315.")
    (out / "table.md").write_text("\n".join(md) + "\n")
    (out / "metrics.json").write_text(json.dumps(rows, indent=1))
    (out / "config.json").write_text(json.dumps({"command": "python experiments/par_ser.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None),
        "plan": [[s, p, q] for s, (p, q) in plan]}, indent=1))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for ax, safety in zip(axes, ("paper", "corridor")):
        sub = [r for r in rows if r["safety"] == safety]
        labels = [f"({r['par']},{r['ser']})" for r in sub]
        ax.bar(labels, [r["tokens"] for r in sub], color="#9ab")
        ax.set_ylabel("tokens per episode (bars)")
        ax.set_title(f"safety = {safety}")
        ax2 = ax.twinx()
        ax2.errorbar(labels, [r["SR"] for r in sub], yerr=[[r["SR"] - r["SR_lo"] for r in sub],
                     [r["SR_hi"] - r["SR"] for r in sub]], color="#c33", marker="o", capsize=3, label="SR")
        if safety == "paper":
            ax2.plot([f"({p},{s})" for p, s in PAPER_CONFIGS], [PAPER_TS[c] for c in PAPER_CONFIGS], "k--",
                     marker="x", label="paper SR (TS)")
        ax2.set_ylabel("SR % (line)")
        ax2.legend(loc="upper left")
        ax.set_xlabel("(Par, Ser)")
    fig.tight_layout()
    fig.savefig(out / "compute_vs_sr.png", dpi=120)
    print("\n".join(md))


if __name__ == "__main__":
    main()
