"""Items 7 and 9 of the experiments issue on `ts`: Explore-Refine-Select (Par 3, Ser 2) against plain
best-of-6 sampling (Par 6, Ser 1) at the same number of calls per decision, and with the surrogate's reflection
helping (default) or neutral (a refinement is an anchored re-draw). Paper and corridor safety. Writes
results/equal_budget/ (config.json, table.md, metrics.json); run folders (not committed) resume.

    python experiments/equal_budget.py [--episodes N]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from ttsjax.evaluation import loop as EV  # noqa: E402
from ttsjax.policy import proposers as P  # noqa: E402
from ttsjax.world import episodes as E  # noqa: E402

PLAN = [  # (label, par, ser, reflection)
    ("ERS (Par 3, Ser 2), reflection helps", 3, 2, "helps"),
    ("ERS (Par 3, Ser 2), reflection neutral", 3, 2, "neutral"),
    ("best-of-6 (Par 6, Ser 1)", 6, 1, "helps"),
]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--engine", default="rigid")
    ap.add_argument("--out", default="results/equal_budget")
    args = ap.parse_args()
    out = Path(args.out)
    eps = E.load_split("ts")[: args.episodes] if args.episodes else E.load_split("ts")
    rows = []
    for safety in ("paper", "corridor"):
        ev = EV.Evaluator(EV.EvalConfig(p_max=6, s_max=2, safety=safety, engine=args.engine, batch_size=256))
        for label, par, ser, reflection in PLAN:
            params = ev.default_params(par, ser)
            if reflection == "neutral":
                params = params.replace(proposer=params.proposer.replace(**P.REFLECTION_NEUTRAL))
            run = out / "runs" / f"{safety}_p{par}_s{ser}_{reflection}"
            _, metrics, _ = EV.evaluate(eps, ev.config, params, evaluator=ev, out_dir=run, resume=True,
                                        run_config={"eval": ev.config.__dict__, "par": par, "ser": ser,
                                                    "reflection": reflection, "episodes": len(eps)})
            m = metrics["ts"]
            rows.append({"safety": safety, "method": label, "calls_per_decision": par * ser, **{
                k: m[k] for k in ("n", "SR", "SR_ci", "OSR", "NE", "SPL", "collision", "tokens")}})
            print(f"{safety:8s} {label}: SR {m['SR']:.1f} [{m['SR_ci'][0]:.1f}, {m['SR_ci'][1]:.1f}]  "
                  f"tokens/episode {m['tokens']:.0f}", flush=True)
    md = ["| safety | method | calls / decision | SR % [95 % CI] | OSR % | collision % | tokens / episode |",
          "|---|---|---|---|---|---|---|"]
    md += [f"| {r['safety']} | {r['method']} | {r['calls_per_decision']} | {r['SR']:.1f} [{r['SR_ci'][0]:.1f}, "
           f"{r['SR_ci'][1]:.1f}] | {r['OSR']:.1f} | {r['collision']:.1f} | {r['tokens']:.0f} |" for r in rows]
    md.append(f"\n`ts`, {len(eps)} episodes per row, physics `{args.engine}`, 16² views, surrogate VLM, L1.")
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text("\n".join(md) + "\n")
    (out / "metrics.json").write_text(json.dumps(rows, indent=1))
    (out / "config.json").write_text(json.dumps({"command": "python experiments/equal_budget.py " + " ".join(
        f"--{k} {v}" for k, v in vars(args).items() if v is not None), "plan": PLAN}, indent=1))
    print("\n".join(md))


if __name__ == "__main__":
    main()
