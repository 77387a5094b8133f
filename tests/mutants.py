"""A mutation check: each mutant in tests/mutants.toml (a file, an exact source snippet, its replacement, the
test files that must catch it) is applied, one at a time, to a temporary copy of the repository (never the
working tree), and its tests are run there with `python -m pytest -q -x <files>`. A mutant is killed when
those tests fail. Prints one line per mutant and the count; exits 1 if any mutant survives (or a snippet is
not found exactly once, which means the list is stale).

    PYTHONPATH=$PWD python tests/mutants.py                 # every mutant (about 15 min on 2 cores)
    PYTHONPATH=$PWD python tests/mutants.py no_progress     # the mutants whose name contains a word
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

try:
    import tomllib
except ImportError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]


def load(path: Path = ROOT / "tests" / "mutants.toml") -> list[dict]:
    mutants = tomllib.loads(path.read_text())["mutant"]
    for m in mutants:
        missing = {"name", "file", "find", "replace", "tests"} - set(m)
        if missing:
            raise SystemExit(f"mutant {m.get('name')!r}: missing {sorted(missing)}")
    return mutants


def copy_repo(dest: Path) -> None:
    """The tracked and untracked-but-not-ignored files of the checkout (what a commit would hold)."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, check=True,
                           capture_output=True).stdout.decode().split("\0")
    for name in filter(None, files):
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)


def run_mutant(copy: Path, m: dict, env: dict, timeout: float) -> tuple[str, float]:
    """'killed', 'survived', 'stale' (snippet not found exactly once) or 'timeout' (counted as killed: the
    tests did not pass), and seconds."""
    path = copy / m["file"]
    original = path.read_text()
    if original.count(m["find"]) != 1:
        return "stale", 0.0
    path.write_text(original.replace(m["find"], m["replace"]))
    t0 = time.perf_counter()
    try:
        rc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *m["tests"]],
                            cwd=copy, env=env, capture_output=True, timeout=timeout).returncode
        verdict = "survived" if rc == 0 else "killed"
    except subprocess.TimeoutExpired:
        verdict = "timeout"
    finally:
        path.write_text(original)
    return verdict, time.perf_counter() - t0


def main(argv: list[str]) -> int:
    words = [a for a in argv if not a.startswith("-")]
    mutants = [m for m in load() if not words or any(w in m["name"] for w in words)]
    with tempfile.TemporaryDirectory(prefix="ttsjax-mutants-") as tmp:
        copy = Path(tmp) / "repo"
        copy_repo(copy)
        env = {**os.environ, "PYTHONPATH": str(copy), "TTSJAX_TEST_JAX_CACHE": str(Path(tmp) / "jax"),
               "PYTHONDONTWRITEBYTECODE": "1"}
        counts: dict[str, int] = {}
        for m in mutants:
            verdict, secs = run_mutant(copy, m, env, float(m.get("timeout", 900)))
            counts[verdict] = counts.get(verdict, 0) + 1
            print(f"{verdict:9s} {secs:6.1f}s  {m['name']}  ({m['file']}; {' '.join(m['tests'])})", flush=True)
    killed = counts.get("killed", 0) + counts.get("timeout", 0)
    print(f"killed {killed} / {len(mutants)} tried; " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    return 0 if killed == len(mutants) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
