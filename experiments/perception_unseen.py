"""What `unseen_px_factor` does: the surrogate with "apparent" perception on the first `uo` episodes (objects never
seen in training), single pass (Par 1, Ser 1), factor 1 (no effect) against 2 (an unseen target must look twice as
large to be recognised as often), with the same random streams (one compiled program, common random numbers);
the default "range" perception on the same episodes for reference. Writes results/perception/.

    python experiments/perception_unseen.py [--episodes 64] [--factors 1,2] [--out results/perception]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ttsjax.evaluation import loop as EV  # noqa: E402
from ttsjax.evaluation import metrics as M  # noqa: E402
from ttsjax.world import episodes as E  # noqa: E402
from ttsjax.world import objects  # noqa: E402

NAMES = ("SR", "OSR", "NE", "collision")


def run(config: EV.EvalConfig, eps, factors, seed: int):
    """[(records, wall seconds)] per factor (one factor, ignored, for "range")."""
    ev = EV.Evaluator(config)
    base = ev.default_params(1, 1)
    params = [base.replace(proposer=base.proposer.replace(unseen_px_factor=jnp.float32(f))) for f in factors]
    t0 = time.perf_counter()
    by_config = {c: [] for c in range(len(params))}
    for c, records, _ in ev.run_many(eps, params, seed=seed):
        by_config[c] += records
    return [by_config[c] for c in range(len(params))], time.perf_counter() - t0


def summary(records) -> dict:
    m = M.compute_metrics(records, names=NAMES, by=("split",), bootstrap=1000)["all"]
    return {k: m[k] for k in ("n",) + NAMES} | {f"{k}_ci": m[f"{k}_ci"] for k in NAMES}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--factors", default="1,2")
    ap.add_argument("--engine", default="rigid")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/perception")
    args = ap.parse_args()
    factors = [float(f) for f in args.factors.split(",")]
    eps = E.load_split("uo")[: args.episodes]
    unseen = sum(objects.CATALOGUE[e.target.type].split == "unseen" for e in eps)
    base = EV.EvalConfig(p_max=1, s_max=1, engine=args.engine, batch_size=min(64, len(eps)))
    apparent = dataclasses.replace(base, perception="apparent")
    (ref,), ref_s = run(base, eps, [1.0], args.seed)
    recs, app_s = run(apparent, eps, factors, args.seed)
    rows = [{"perception": "range", "unseen_px_factor": None, **summary(ref)}]
    rows += [{"perception": "apparent", "unseen_px_factor": f, **summary(r)} for f, r in zip(factors, recs)]
    success = [np.asarray(M.per_episode(sorted(rs, key=lambda r: r.episode_id), ["SR"])["SR"][0], bool)
               for rs in recs]
    paired = {f"{factors[0]:g}->{factors[k]:g}": {"lost": int((success[0] & ~success[k]).sum()),
                                                 "gained": int((~success[0] & success[k]).sum())}
              for k in range(1, len(factors))}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    md = [f"# unseen_px_factor on the first {len(eps)} uo episodes ({unseen} with an unseen-type target), "
          f"Par 1, Ser 1, {args.engine} physics, 16^2 depth views, seed {args.seed}", "",
          "| perception | unseen_px_factor | SR % | OSR % | NE m | collisions % |", "|---|---|---|---|---|---|"]
    for r in rows:
        f = "" if r["unseen_px_factor"] is None else f"{r['unseen_px_factor']:g}"
        md.append(f"| {r['perception']} | {f} | " + " | ".join(
            f"{r[k]:.1f} [{r[k + '_ci'][0]:.1f}, {r[k + '_ci'][1]:.1f}]" for k in NAMES) + " |")
    md += ["", "Paired successes between factors (same episodes, same random streams): "
           + ", ".join(f"{k}: {v['lost']} lost, {v['gained']} gained" for k, v in paired.items()),
           f"Wall time: range {ref_s:.0f} s, apparent (all factors in one program) {app_s:.0f} s, 2 CPU cores, "
           "compile included. Intervals: bootstrap 95 % (1,000 resamples)."]
    (out / "table.md").write_text("\n".join(md) + "\n")
    (out / "results.json").write_text(json.dumps({"rows": rows, "paired_successes": paired}, indent=1))
    (out / "config.json").write_text(json.dumps({
        "command": "python experiments/perception_unseen.py " + " ".join(
            f"--{k} {v}" for k, v in vars(args).items()),
        "split": "uo", "episodes": len(eps), "unseen_targets": int(unseen), "par": 1, "ser": 1, "factors": factors,
        "eval": dataclasses.asdict(apparent), "surrogate": "SurrogateParams() defaults except unseen_px_factor"},
        indent=1))
    print("\n".join(md))


if __name__ == "__main__":
    main()
