"""Does a record fit reproduce the VLM it was fitted to on episodes it never saw? (docs/record_fit.md)

1. A loopback server answers as the surrogate with hidden, non-default knobs (`SurrogateReplier`, the real client
   and record path); `ttsjax run --vlm openai` on the FIT episodes records its calls.
2. `ttsjax calibrate --from-record` fits the knobs.
3. On HELD-OUT episodes: the server again (the "VLM" to reproduce), the in-process surrogate with the fitted knob
   file, and with the hidden knobs themselves (the reference: the server and the surrogate differ only in their
   random streams); SR and OSR with their bootstrap intervals, and whether each fitted run's SR / OSR lies in
   the server's interval.

    PYTHONPATH=$PWD python experiments/record_fit_check.py --fit 32 --held-out 64 --out results/record_fit
Writes OUT/summary.json, OUT/summary.md and the runs' folders (OUT/runs/...).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

HIDDEN = {"bearing_noise": 0.1, "blind_bearing_noise": 0.35, "p_follow_hint": 0.5, "step_median": 6.0,
          "step_sigma": 0.25, "down_bias": 1.6, "p_avoid": 0.3, "recog_px50": 5.0}
COMMON = ["--par", "3", "--ser", "2", "--engine", "rigid", "--resolution", "16", "--batch-size", "16", "--quiet"]
VLM = ["--image-source", "depth", "--image-size", "64", "--model", "hidden-surrogate", "--max-concurrency", "4",
       "--timeout", "60"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--fit", type=int, default=32, help="ts episodes to fit on (the first N)")
    ap.add_argument("--held-out", type=int, default=64, help="ts episodes to check on (after the fit episodes)")
    ap.add_argument("--max-decisions", type=int, default=40)
    ap.add_argument("--bootstrap", type=int, default=100)
    ap.add_argument("--out", default="results/record_fit")
    args = ap.parse_args()

    from vlm_server import ScriptedServer

    from ttsjax import cli
    from ttsjax.calibrate.surrogate_server import SurrogateReplier
    from ttsjax.evaluation import knobs as knob_lib
    from ttsjax.policy.proposers import SurrogateParams
    from ttsjax.world.episodes import load_split, save_episodes

    out = Path(args.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    ts = load_split("ts")
    fit_eps, held = ts[:args.fit], ts[args.fit:args.fit + args.held_out]
    save_episodes(out / "fit_episodes.jsonl.gz", fit_eps)
    save_episodes(out / "held_out_episodes.jsonl.gz", held)
    hidden_file = out / "hidden_knobs.json"
    knob_lib.write_knob_file(hidden_file, {f"surrogate.{k}": v for k, v in HIDDEN.items()},
                             notes="the server's hidden knobs (every other knob at its default)")
    timing = {}

    def server_run(eps, file, name):
        replier = SurrogateReplier(eps, SurrogateParams(**HIDDEN), resolution=16)
        t = time.time()
        with ScriptedServer(reply=replier.reply) as server:
            rc = cli.main(["run", "--episodes", str(file), "--max-decisions", str(args.max_decisions), *COMMON,
                           *VLM, "--vlm", "openai", "--base-url", server.url, "--out", str(out / "runs" / name),
                           "--overwrite"])
        timing[name] = time.time() - t
        assert rc == 0, name

    server_run(fit_eps, out / "fit_episodes.jsonl.gz", "fit_server")
    t = time.time()
    rc = cli.main(["calibrate", "--from-record", str(out / "runs" / "fit_server"), "--out", str(out / "fit"),
                   "--bootstrap", str(args.bootstrap), "--quiet"])
    timing["fit"] = time.time() - t
    assert rc == 0
    server_run(held, out / "held_out_episodes.jsonl.gz", "held_out_server")
    for name, knobs in (("held_out_fitted", out / "fit" / "fitted_knobs.json"), ("held_out_hidden", hidden_file)):
        t = time.time()
        rc = cli.main(["run", "--episodes", str(out / "held_out_episodes.jsonl.gz"), "--max-decisions",
                       str(args.max_decisions), *COMMON, "--surrogate-params", str(knobs),
                       "--out", str(out / "runs" / name), "--overwrite"])
        timing[name] = time.time() - t
        assert rc == 0, name

    def metrics(name):
        m = json.loads((out / "runs" / name / "metrics.json").read_text())
        split = next(k for k in m if isinstance(m[k], dict) and "SR" in m[k])
        return {k: m[split][k] for k in ("SR", "SR_ci", "OSR", "OSR_ci", "NE", "n") if k in m[split]}

    res = {n: metrics(n) for n in ("held_out_server", "held_out_fitted", "held_out_hidden")}
    ref = res["held_out_server"]
    for n in ("held_out_fitted", "held_out_hidden"):
        res[n]["SR_in_server_ci"] = bool(ref["SR_ci"][0] <= res[n]["SR"] <= ref["SR_ci"][1])
        res[n]["OSR_in_server_ci"] = bool(ref["OSR_ci"][0] <= res[n]["OSR"] <= ref["OSR_ci"][1])
    fit = json.loads((out / "fit" / "record_fit.json").read_text())
    # recog_px50 is estimated in pixels of the record's images (64 px): the hidden value (at vlm_px 256) rescaled
    scale = {"recog_px50": 64 / 256}
    recovered = {k: {"hidden": HIDDEN[k] * scale.get(k, 1.0), "estimate": fit["estimates"][k]["value"],
                     "ci": fit["estimates"][k]["ci"]} for k in HIDDEN if k in fit["estimates"]}
    summary = {"fit_episodes": len(fit_eps), "held_out_episodes": len(held), "max_decisions": args.max_decisions,
               "hidden": HIDDEN, "recovered": recovered, "held_out": res, "seconds": timing,
               "note": "timings on a shared 2-core machine under load from other jobs"}
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    lines = ["# Record fit check", "", f"Fit on the first {len(fit_eps)} ts episodes, checked on the next {len(held)} "
             f"(Par 3, Ser 2, rigid, 16², at most {args.max_decisions} decisions).", "",
             "| knob | hidden | estimate | 95 % interval |", "|---|---|---|---|"]
    for k, v in recovered.items():
        est = "n/a" if v["estimate"] is None else f"{v['estimate']:.3f}"
        ci = "n/a" if v["ci"] is None else f"[{v['ci'][0]:.3f}, {v['ci'][1]:.3f}]"
        lines.append(f"| {k} | {v['hidden']} | {est} | {ci} |")
    lines += ["", "| held-out run | SR | SR 95 % | OSR | OSR 95 % | SR in server's interval | OSR in it |",
              "|---|---|---|---|---|---|---|"]
    for n, m in res.items():
        lines.append(f"| {n} | {m['SR']:.1f} | [{m['SR_ci'][0]:.1f}, {m['SR_ci'][1]:.1f}] | {m['OSR']:.1f} | "
                     f"[{m['OSR_ci'][0]:.1f}, {m['OSR_ci'][1]:.1f}] | {m.get('SR_in_server_ci', '-')} | "
                     f"{m.get('OSR_in_server_ci', '-')} |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
