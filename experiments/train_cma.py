"""Build the demonstrations (train split only, cached .npz), train the CMA policy, save the checkpoint to
scenes/models/cma/ and the loss curve / config / label check to results/cma/.

The label check (`train.label_check`, results/cma/label_check.json): on the validation poses, how well a lookup
table hint -> mean label predicts the label, against a constant and the trained network (see docs/learned.md).

    python experiments/train_cma.py                 # the committed checkpoint's settings
    python experiments/train_cma.py --steps 200 --n-episodes 100 --out /tmp/cma --results /tmp/cma_res  # smoke
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def write_label_check(train, data, mcfg, params, res: Path, log) -> None:
    """results/cma/label_check.json: `train.label_check` in the body frame and in the last move's frame."""
    check = {f: train.label_check(data, cfg=mcfg, params=params, frame=f) for f in ("body", "move")}
    log(f"label check: {json.dumps(check)}")
    (res / "label_check.json").write_text(json.dumps(check, indent=2) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=2500)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--n-episodes", type=int, default=None, help="train episodes to use (default all 2,000)")
    ap.add_argument("--n-on", type=int, default=10)
    ap.add_argument("--n-off", type=int, default=10)
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--hint-level", default="L1",
                    help="assistant level of the hint input (default L1, the baseline's rule; L1_lookahead: legacy)")
    ap.add_argument("--out", default=str(ROOT / "scenes" / "models" / "cma"), help="checkpoint folder")
    ap.add_argument("--results", default=str(ROOT / "results" / "cma"), help="loss curve / config folder")
    ap.add_argument("--fit-score-only", action="store_true",
                    help="skip training: load the checkpoint and fit the score weights (results/cma/score_fit.json)")
    ap.add_argument("--prev-mode", default="heading", choices=("heading", "path"),
                    help="where the demos' previous decision was (demos.DemoConfig.prev_mode; default heading)")
    ap.add_argument("--label-check-only", action="store_true",
                    help="skip training: load the checkpoint and write results/cma/label_check.json")
    a = ap.parse_args(argv)

    import jax

    from ttsjax.policy.learned import cma, demos, train
    from ttsjax.world import text

    log = lambda m: print(m, flush=True)  # noqa: E731
    dcfg = demos.DemoConfig(seed=a.seed, n_episodes=a.n_episodes, n_on=a.n_on, n_off=a.n_off, hint_level=a.hint_level,
                            prev_mode=a.prev_mode)
    t0 = time.perf_counter()
    data = demos.load_or_build(dcfg, log=log)
    demo_s = time.perf_counter() - t0
    build_s = float(data.get("build_seconds", demo_s))
    mcfg = cma.CMAConfig(vocab_size=len(text.vocabulary()), resolution=dcfg.resolution)
    if a.label_check_only:
        mcfg, params = train.load_checkpoint(a.out)
        Path(a.results).mkdir(parents=True, exist_ok=True)
        write_label_check(train, data, mcfg, params, Path(a.results), log)
        return 0
    if a.fit_score_only:
        mcfg, params = train.load_checkpoint(a.out)
        fits = {s: train.fit_score_weights(data, mcfg, params, safety=s, seed=a.seed, log=log)
                for s in ("paper", "corridor")}
        Path(a.results).mkdir(parents=True, exist_ok=True)
        (Path(a.results) / "score_fit.json").write_text(json.dumps(fits, indent=2) + "\n")
        return 0
    tcfg = train.TrainConfig(seed=a.seed, steps=a.steps, batch_size=a.batch_size, lr=a.lr, eval_every=a.eval_every)
    params, hist = train.train(data, mcfg, tcfg, log=log)
    final = {"train_loss": hist["train_loss"][-1], **hist["val"][-1]}
    summary = {"demo_config": dataclasses.asdict(dcfg), "train_config": dataclasses.asdict(tcfg),
               "n_samples": int(len(data["label"])), "n_train": hist["n_train"], "n_val": hist["n_val"],
               "demo_build_seconds": build_s, "train_seconds": hist["train_seconds"], "final": final,
               "jax_backend": jax.default_backend()}
    train.save_checkpoint(a.out, mcfg, params, {"training": summary})
    res = Path(a.results)
    res.mkdir(parents=True, exist_ok=True)
    write_label_check(train, data, mcfg, params, res, log)
    (res / "loss.json").write_text(json.dumps({k: hist[k] for k in ("step", "train_loss", "val", "wall_s")},
                                              indent=1) + "\n")
    (res / "config.json").write_text(json.dumps({"model": mcfg.to_dict(), "n_params": cma.count_params(params),
                                                 **summary, "command": " ".join(["python"] + sys.argv)},
                                                indent=2, sort_keys=True) + "\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    ax[0].plot(hist["step"], hist["train_loss"], label="train (mixed modes)")
    ax[0].plot(hist["step"], [v["propose_nll"] for v in hist["val"]], label="val propose")
    ax[0].plot(hist["step"], [v["refine_nll"] for v in hist["val"]], label="val refine")
    ax[0].set_xlabel("step"), ax[0].set_ylabel("mixture NLL (nats)"), ax[0].legend(), ax[0].grid(alpha=0.3)
    ax[1].plot(hist["step"], [v["propose_err_m"] for v in hist["val"]], label="propose (greedy)")
    ax[1].plot(hist["step"], [v["refine_err_m"] for v in hist["val"]], label="refine (greedy)")
    ax[1].plot(hist["step"], [v["candidate_err_m"] for v in hist["val"]], "--", label="candidate under review")
    ax[1].set_xlabel("step"), ax[1].set_ylabel("val error to expert waypoint (m)"), ax[1].legend()
    ax[1].grid(alpha=0.3)
    fig.suptitle(f"CMA policy ({cma.count_params(params):,} params), {hist['n_train']:,} train / "
                 f"{hist['n_val']:,} val poses")
    fig.tight_layout()
    fig.savefig(res / "loss.png", dpi=110)
    log(f"done: demos {build_s:.0f} s, training {hist['train_seconds']:.0f} s; final {final}")
    log(f"checkpoint -> {a.out}; curves -> {res}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
