"""The built-in default run under the legacy protocol (`ttsjax run --protocol legacy`) against the reference
committed before the package layout (results/reference/default_run/, written by experiments/check_default_run.py
at the commit before it, when these rules were the default).

The byte-for-byte check is the script (`python experiments/check_default_run.py`); here the discrete outcomes
must be exactly the reference's and the floats within 1e-4 m (or 1e-6 relative), so a refactor that changes
behaviour fails the suite while another CPU's float32 rounding alone does not: on a fresh AMD EPYC machine
(2026-12-22) every discrete column matched and the floats differed by up to 3.1e-5 m (waypoints, path) and
1.6e-5 m (NE), a few float32 ulps carried through whole flights. The earlier bound, 1e-9 relative, is below one
float32 ulp (1.2e-7), so it asked for bit-identical floats after all.
"""

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
from conftest import shipped_env

ROOT = Path(__file__).resolve().parents[1]
REF = ROOT / "results" / "reference" / "default_run"
DISCRETE = ("episode_id", "split", "difficulty", "success", "oracle_success", "stopped_early", "collision",
            "termination", "tokens", "decisions", "stop_index")


def _check_script():
    spec = importlib.util.spec_from_file_location("check_default_run", ROOT / "experiments/check_default_run.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _close(a, b) -> bool:
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-4)
    return a == b


def test_default_run_matches_the_reference(tmp_path):
    """In a subprocess with the XLA flags users run with (the suite compiles with LLVM optimizations off,
    tests/conftest.py), so the build users run is the one matched against the reference."""
    out = tmp_path / "run"
    subprocess.run([sys.executable, "-m", "ttsjax.cli", "run", *_check_script().ARGS, "--out", str(out), "--quiet"],
                   env=shipped_env(), check=True, timeout=1200)
    got, want = pq.read_table(out / "episodes.parquet"), pq.read_table(REF / "episodes.parquet")
    for col in want.column_names:
        assert got.schema.field(col).type == want.schema.field(col).type, col
    for col in DISCRETE:
        assert got[col].to_pylist() == want[col].to_pylist(), col
    for col in set(want.column_names) - set(DISCRETE):
        assert _close(got[col].to_pylist(), want[col].to_pylist()), col
    metrics, ref = json.loads((out / "metrics.json").read_text()), json.loads((REF / "metrics.json").read_text())
    assert _close(_only(metrics, ref), ref)


def _only(got, want):
    """`got` restricted to the keys of `want`, recursively (metrics added after the reference are ignored)."""
    if isinstance(want, dict) and isinstance(got, dict):
        return {k: _only(got[k], want[k]) if k in got else None for k in want}
    return got


def test_the_check_script_sees_a_changed_value(tmp_path):
    import pyarrow as pa

    check = _check_script()
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.json").write_bytes((REF / "metrics.json").read_bytes())
    table = pq.read_table(REF / "episodes.parquet")
    pq.write_table(table, run / "episodes.parquet")
    assert check.compare(run, REF) == []                      # same values (NaN stop positions included)
    ne = table["ne"].to_pylist()
    ne[3] += 1e-6
    pq.write_table(table.set_column(table.column_names.index("ne"), "ne", pa.array(ne)), run / "episodes.parquet")
    assert check.compare(run, REF) == ["episodes.parquet: columns ['ne'] differ"]
    (run / "metrics.json").write_text((REF / "metrics.json").read_text().replace("25.0", "25.5", 1))
    assert any(p.startswith("metrics.json differs") for p in check.compare(run, REF))
