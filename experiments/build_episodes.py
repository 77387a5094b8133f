"""Build every benchmark split into scenes/episodes/<split>.jsonl.gz, plus manifest.json (seeds, settings,
stats).

    python experiments/build_episodes.py [--splits ts uo um train] [--processes 2]

CI splits (ci_ts, ci_uo, ci_um) are drawn from their parents afterwards. Same seeds -> byte-identical files.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import time

import numpy as np

from ttsjax.world import episodes as E
from ttsjax.world import maps
from ttsjax.world import splits as S


def stats(eps: list[E.Episode]) -> dict:
    lengths = np.array([e.reference_length for e in eps])
    return {
        "n": len(eps),
        "easy": sum(e.difficulty == "easy" for e in eps),
        "hard": sum(e.difficulty == "hard" for e in eps),
        "length_mean": round(float(lengths.mean()), 1),
        "length_min": round(float(lengths.min()), 1),
        "length_max": round(float(lengths.max()), 1),
        "maps": {m: sum(e.scene == m for e in eps) for m in sorted({e.scene for e in eps})},
        "targets": len({e.target.type for e in eps}),
    }


def map_hashes() -> dict:
    """sha256 of every map file: the episodes are valid only for exactly these maps (tests compare)."""
    return {
        m: hashlib.sha256((maps.MAPS_DIR / maps.map_info(m)["file"]).read_bytes()).hexdigest()
        for m in maps.list_maps()
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--splits", nargs="+", default=["ts", "uo", "um", "train"])
    ap.add_argument("--processes", type=int, default=2)
    args = ap.parse_args()
    manifest_path = E.EPISODES_DIR / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {"splits": {}}
    manifest["generator"] = {
        "gen_config": dataclasses.asdict(S.GenConfig()),
        "maps": {m: maps.map_info(m)["role"] for m in maps.list_maps()},
        "map_sha256": map_hashes(),
    }
    built = {}
    before = map_hashes()
    for name in args.splits:
        t0 = time.perf_counter()
        eps = S.generate_split(name, processes=args.processes)
        dt = time.perf_counter() - t0
        E.save_episodes(E.split_path(name), eps)
        built[name] = eps
        manifest["splits"][name] = {"seed": E.SPLITS[name].seed, "seconds": round(dt, 1), **stats(eps)}
        print(name, f"{dt:.1f}s", json.dumps(manifest["splits"][name]), flush=True)
    for name, spec in E.SPLITS.items():
        if spec.parent is None:
            continue
        if spec.parent not in built and (
            E.split_path(name).exists() or not E.split_path(spec.parent).exists()
        ):
            continue
        parent = built.get(spec.parent) or E.load_episodes(E.split_path(spec.parent))
        eps = S.generate_split(name, parent=parent)
        E.save_episodes(E.split_path(name), eps)
        manifest["splits"][name] = {"parent": spec.parent, **stats(eps)}
        print(name, json.dumps(manifest["splits"][name]), flush=True)
    if map_hashes() != before:
        raise SystemExit("the maps changed while the episodes were being built: run again")
    manifest_path.write_text(json.dumps(manifest, indent=1) + "\n")


if __name__ == "__main__":
    main()
