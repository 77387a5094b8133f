"""Check that the built-in default run under the legacy protocol (`ttsjax run --protocol legacy`: the ci subsets,
surrogate VLM, Par 3 Ser 2, the rules before the protocol work) still gives the committed reference results.

    python experiments/check_default_run.py            # run it, compare with results/reference/default_run/
    python experiments/check_default_run.py --write    # (re)write the reference from this checkout

The reference was written by this script at the commit before the package layout (issue 11), when these rules
were the default, and is compared after every change that must not change the legacy protocol's behaviour. Every
value of the reference's `metrics.json` must be equal (later versions may add metrics); `episodes.parquet` must
hold the reference's columns with equal values (later versions may add columns; its bytes are reported too:
they also carry the pyarrow version that wrote them). Exit 0 when identical, 1 otherwise, with what differs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REFERENCE = Path(__file__).resolve().parents[1] / "results" / "reference" / "default_run"
FILES = ("metrics.json", "episodes.parquet")
ARGS = ("--protocol", "legacy")


def run_default(out: Path) -> None:
    """The README's main job, as a user runs it: `ttsjax run` with no options but a results folder."""
    subprocess.run([sys.executable, "-m", "ttsjax.cli", "run", *ARGS, "--out", str(out), "--quiet"], check=True,
                   stdout=subprocess.DEVNULL)


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def same(a, b) -> bool:
    """Exact equality of two column values (nested lists of numbers), NaN equal to NaN (a no-stop episode's
    stop position is NaN)."""
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:
        return True
    return type(a) is type(b) and a == b


def compare(run: Path, reference: Path = REFERENCE) -> list[str]:
    """What differs between a run folder and the reference (empty: identical)."""
    import pyarrow.parquet as pq

    problems = []
    read = lambda folder: json.loads((folder / "metrics.json").read_text())  # noqa: E731
    diff = differing(read(run), read(reference))
    if diff:
        problems.append(f"metrics.json differs at {diff[:5]}")
    got, want = pq.read_table(run / "episodes.parquet"), pq.read_table(reference / "episodes.parquet")
    missing = [c for c in want.column_names if c not in got.column_names]
    if missing:
        problems.append(f"episodes.parquet: columns {missing} missing")
    cols = [c for c in want.column_names if c in got.column_names and (
        got.schema.field(c).type != want.schema.field(c).type or not same(got[c].to_pylist(), want[c].to_pylist()))]
    if cols:
        problems.append(f"episodes.parquet: columns {cols} differ")
    return problems


def differing(got, want, path: str = "") -> list[str]:
    """Key paths where `want` (the reference) has a value that `got` lacks or holds differently; keys only in
    `got` are allowed (metrics added later)."""
    if isinstance(want, dict):
        if not isinstance(got, dict):
            return [path or "/"]
        return [p for k in want for p in (differing(got[k], want[k], f"{path}/{k}") if k in got else [f"{path}/{k}"])]
    return [] if same(got, want) else [path or "/"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="write the reference from this checkout")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        run_default(out)
        if args.write:
            REFERENCE.mkdir(parents=True, exist_ok=True)
            for f in FILES + ("config.json",):
                shutil.copyfile(out / f, REFERENCE / f)
            print(f"wrote the reference to {REFERENCE}")
            return 0
        problems = compare(out)
        for f in FILES:
            mine, ref = sha256(out / f), sha256(REFERENCE / f)
            print(f"{f}: sha256 {mine[:16]} " + ("= reference" if mine == ref else f"!= reference {ref[:16]}"))
    for p in problems:
        print("DIFFERS:", p)
    print("identical to the reference" if not problems else "NOT identical to the reference")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
