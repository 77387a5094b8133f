"""Issue 14, part 1: how much common random numbers narrow the paired 95 % interval of a difference.

Runs the single pass (Par 1, Ser 1) and ERS (Par 3, Ser 2) on the first 256 `ts` episodes (baseline protocol,
`streams crn`, rigid physics, 16² views) with each seed of `--seeds`, then `ttsjax compare`s them in two ways:
  crn          ERS with seed s against the single pass with the same seed s (shared random draws);
  independent  ERS with seed s + 1 (cyclically) against the single pass with seed s (independent draws).
Both are paired by episode; only the random streams differ. Writes results/crn/config.json (the settings and
every command), widths.json (each comparison's SR and OSR difference, interval, its width and McNemar's p, and
the mean widths) and widths.md; the run folders go to --runs (git-ignored by default).

    python experiments/crn_width.py                                   # 6 runs of 256 episodes, ~10 min on 2 cores
    python experiments/crn_width.py --split ci_ts --episodes 8 --out /tmp/crn --runs /tmp/crn/runs   # smoke
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {"single": (1, 1), "ers": (3, 2)}     # name: (Par, Ser)
METRICS = ("SR", "OSR", "SPL", "NE")


def run_command(a, par: int, ser: int, seed: int, folder: Path) -> list[str]:
    return [sys.executable, "-m", "ttsjax.cli", "run", "--split", a.split, "--episodes", str(a.episodes),
            "--par", str(par), "--ser", str(ser), "--protocol", "baseline", "--streams", "crn", "--engine",
            a.engine, "--resolution", str(a.resolution), "--batch-size", str(a.batch_size), "--seed", str(seed),
            "--quiet", "--out", str(folder)]


def compare_command(a, first: Path, second: Path) -> list[str]:
    return [sys.executable, "-m", "ttsjax.cli", "compare", str(first), str(second), "--json",
            "--bootstrap", str(a.bootstrap), "--seed", "0"]


def discordant(first: Path, second: Path) -> dict:
    """Episodes that succeed in one run only (n01: only the second, n10: only the first), matched by id."""
    import pyarrow.parquet as pq

    a, b = ({r["episode_id"]: r["success"] for r in pq.read_table(f / "episodes.parquet").select(
        ["episode_id", "success"]).to_pylist()} for f in (first, second))
    return {"n01": sum(not a[i] and b[i] for i in a), "n10": sum(a[i] and not b[i] for i in a)}


def shown(command: list[str]) -> str:
    """A command as a user types it (`ttsjax ...`, paths relative to the repository)."""
    return " ".join(["ttsjax"] + [str(Path(c).relative_to(ROOT)) if c.startswith(str(ROOT)) else c
                                  for c in command[3:]])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="ts")
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--engine", default="rigid")
    ap.add_argument("--resolution", type=int, default=16)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated run seeds (at least two)")
    ap.add_argument("--bootstrap", type=int, default=2000)
    ap.add_argument("--out", default=str(ROOT / "results" / "crn"))
    ap.add_argument("--runs", default=str(ROOT / "results" / "runs" / "crn"))
    a = ap.parse_args(argv)
    seeds = [int(s) for s in a.seeds.split(",")]
    if len(seeds) < 2:
        ap.error("--seeds needs at least two seeds (the independent pairs use another seed)")
    out_dir = Path(a.out)
    previous = out_dir / "config.json"         # a rerun on kept run folders keeps their timings
    seconds = json.loads(previous.read_text()).get("run_seconds", {}) if previous.exists() else {}
    runs, commands = Path(a.runs), {}
    folders = {(name, s): runs / f"{name}_seed{s}" for name in CONFIGS for s in seeds}
    for (name, s), folder in folders.items():
        command = run_command(a, *CONFIGS[name], s, folder)
        commands[f"{name}_seed{s}"] = shown(command)
        if not (folder / "metrics.json").exists():      # finished runs are kept; an interrupted one resumes
            t0 = time.perf_counter()
            subprocess.run(command + (["--resume"] if folder.exists() else []), check=True,
                           stdout=subprocess.DEVNULL)
            seconds[f"{name}_seed{s}"] = round(time.perf_counter() - t0, 1)
    rows: dict[str, list] = {"crn": [], "independent": []}
    for i, s in enumerate(seeds):
        for kind, other in (("crn", s), ("independent", seeds[(i + 1) % len(seeds)])):
            first, second = folders["single", s], folders["ers", other]
            command = compare_command(a, first, second)
            out = json.loads(subprocess.run(command, check=True, capture_output=True, text=True).stdout)
            m = out["comparisons"][0]["metrics"]
            rows[kind].append({
                "single_seed": s, "ers_seed": other, "n": out["n"], "command": shown(command),
                "SR_discordant": discordant(first, second),
                **{k: {**m[k], "width": m[k]["ci"][1] - m[k]["ci"][0]} for k in METRICS}})
    mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
    summary = {kind: {f"{k}_mean_width": mean([r[k]["width"] for r in rows[kind]]) for k in METRICS}
               for kind in rows}
    summary["SR_width_ratio_crn_over_independent"] = (summary["crn"]["SR_mean_width"]
                                                      / summary["independent"]["SR_mean_width"])
    out_dir.mkdir(parents=True, exist_ok=True)
    config = {"script": "experiments/crn_width.py", "argv": sys.argv[1:] if argv is None else list(argv),
              "split": a.split, "episodes": a.episodes, "protocol": "baseline", "streams": "crn",
              "engine": a.engine, "resolution": a.resolution, "batch_size": a.batch_size, "seeds": seeds,
              "configurations": {k: {"par": p, "ser": q} for k, (p, q) in CONFIGS.items()},
              "bootstrap": a.bootstrap, "runs": commands, "run_seconds": seconds}
    (out_dir / "config.json").write_text(json.dumps(config, indent=1) + "\n")
    (out_dir / "widths.json").write_text(json.dumps({"summary": summary, **rows}, indent=1) + "\n")
    md = ["# Paired 95 % intervals of ERS (Par 3, Ser 2) − single pass (Par 1, Ser 1), same episodes",
          "",
          f"First {a.episodes} `{a.split}` episodes, baseline protocol, `streams crn`, `{a.engine}` physics, "
          f"{a.resolution}² views; paired bootstrap over episodes ({a.bootstrap} resamples, `ttsjax compare`). "
          "**crn**: both runs with the same seed (shared random draws); **independent**: the ERS run with "
          "another seed.",
          "",
          "| pairing | single seed | ERS seed | ΔSR (points) | 95 % interval | width | McNemar p | "
          "SR in one run only (single, ERS) | ΔOSR | width |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for kind in rows:
        for r in rows[kind]:
            sr, osr = r["SR"], r["OSR"]
            md.append(f"| {kind} | {r['single_seed']} | {r['ers_seed']} | {sr['diff']:+.1f} | "
                      f"[{sr['ci'][0]:+.1f}, {sr['ci'][1]:+.1f}] | {sr['width']:.1f} | {sr['p']:.3g} | "
                      f"{r['SR_discordant']['n10']}, {r['SR_discordant']['n01']} | "
                      f"{osr['diff']:+.1f} | {osr['width']:.1f} |")
    md += ["",
           f"Mean width of the ΔSR interval: **{summary['crn']['SR_mean_width']:.1f} points with common random "
           f"numbers, {summary['independent']['SR_mean_width']:.1f} with independent streams** (ratio "
           f"{summary['SR_width_ratio_crn_over_independent']:.2f}); ΔOSR: "
           f"{summary['crn']['OSR_mean_width']:.1f} vs {summary['independent']['OSR_mean_width']:.1f}.",
           "", "Commands: config.json (`runs`) and widths.json (`command` of each comparison)."]
    (out_dir / "widths.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
