"""What the test suite compiles: the programs in a kept compile cache and XLA's compile seconds for each, by
program name (JAX writes the compile time beside each cached executable, in whole seconds, rounded down: a
program that compiled in under a second counts 0). Run the suite with a cache it keeps, then read it:

    TTSJAX_TEST_JAX_CACHE=/tmp/suite-cache python -m pytest -q -n 2
    python benchmarks/suite_compiles.py /tmp/suite-cache [--out results/bench/suite_compiles.json]

Counts every program the session compiled once (a program two workers compiled at the same moment is one entry);
a CLI subprocess given its own cache is not in it. Reads JAX's cache format through jax._src (not public).
"""

from __future__ import annotations

import argparse
import collections
import json
import platform
from pathlib import Path


def census(folder: Path) -> list[tuple[str, float]]:
    """(program name, compile seconds) for each readable entry of a JAX persistent cache folder."""
    from jax._src import compilation_cache as cc

    out = []
    for p in sorted(folder.iterdir()):
        if not p.is_file() or not p.name.endswith("-cache"):
            continue
        try:
            _, secs = cc.extract_executable_and_time(cc.decompress_executable(p.read_bytes()))
        except Exception:  # noqa: BLE001 - not a cache entry of this JAX
            continue
        out.append((p.name[: -len("-cache")].rsplit("-", 1)[0], float(secs)))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--top", type=int, default=15)
    args = ap.parse_args()
    rows = census(args.cache)
    by: dict = collections.defaultdict(lambda: [0, 0.0])
    for name, s in rows:
        by[name][0] += 1
        by[name][1] += s
    ranked = sorted(by.items(), key=lambda kv: -kv[1][1])
    print(f"{len(rows)} programs, {sum(s for _, s in rows):.0f} s of compiling")
    for name, (n, s) in ranked[: args.top]:
        print(f"{s:8.1f} s {n:5d}  {name}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({
            "command": f"python benchmarks/suite_compiles.py {args.cache}", "programs": len(rows),
            "compile_s": sum(s for _, s in rows),
            "by_name": {name: {"programs": n, "compile_s": s} for name, (n, s) in ranked},
            "machine": {"platform": platform.platform()}}, indent=1))


if __name__ == "__main__":
    main()
