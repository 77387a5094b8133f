"""Compare two results folders of the same episodes (e.g. one run before and one after a change of the loop):
discrete outcomes must be identical, floats are reported as the largest absolute difference.

    python experiments/compare_runs.py RUN_A RUN_B [--json out.json]

Discrete, per episode: success, oracle_success, stopped_early, collision, termination, decisions, stop_index,
and the chosen candidate of every decision. Floats: ne, path_length, every path point, stop position; per
decision the position, waypoint, candidates and scores. Also says whether the two episodes tables (and the
decisions tables) are equal value for value. Exit 0 when the discrete outcomes agree, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

DISCRETE = ("success", "oracle_success", "stopped_early", "collision", "termination", "decisions", "stop_index")
FLOATS = ("ne", "path_length")
DECISION_FLOATS = ("position", "waypoint", "candidates", "score_total")


def _by_id(table, key):
    rows = table.to_pylist()
    return {key(r): r for r in rows}


def _maxdiff(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape:
        return float("inf")
    both_nan = np.isnan(a) & np.isnan(b)
    d = np.where(both_nan, 0.0, np.abs(a - b))
    return float(np.nanmax(d, initial=0.0)) if d.size else 0.0


def same(x, y) -> bool:
    """Exact equality of two column values (nested lists of numbers), NaN equal to NaN."""
    if isinstance(x, list) and isinstance(y, list):
        return len(x) == len(y) and all(same(u, v) for u, v in zip(x, y))
    if isinstance(x, float) and isinstance(y, float) and x != x and y != y:
        return True
    return type(x) is type(y) and x == y


def _tables_equal(a, b) -> bool:
    return a.schema == b.schema and all(same(a[c].to_pylist(), b[c].to_pylist()) for c in a.column_names)


def compare(a_dir, b_dir) -> dict:
    """The comparison of two run folders (their consolidated episodes / decisions tables)."""
    ea, eb = (pq.read_table(f"{d}/episodes.parquet") for d in (a_dir, b_dir))
    da, db = (pq.read_table(f"{d}/decisions.parquet") for d in (a_dir, b_dir))
    a, b = _by_id(ea, lambda r: r["episode_id"]), _by_id(eb, lambda r: r["episode_id"])
    if set(a) != set(b):
        raise SystemExit(f"the runs hold different episodes ({len(set(a) ^ set(b))} differ)")
    dec_a = _by_id(da, lambda r: (r["episode_id"], r["step"]))
    dec_b = _by_id(db, lambda r: (r["episode_id"], r["step"]))
    discrete = {}
    for k in sorted(a):
        bad = [c for c in DISCRETE if a[k][c] != b[k][c]]
        if not bad:
            chosen_a = [dec_a[(k, s)]["chosen"] for s in range(a[k]["decisions"])]
            chosen_b = [dec_b[(k, s)]["chosen"] for s in range(b[k]["decisions"])]
            if chosen_a != chosen_b:
                bad.append("chosen")
        if bad:
            discrete[k] = bad
    same = [k for k in a if k not in discrete]
    floats = {c: max((_maxdiff(a[k][c], b[k][c]) for k in same), default=0.0) for c in FLOATS}
    floats["path"] = max((_maxdiff(a[k]["path"], b[k]["path"]) for k in same), default=0.0)
    floats["stop_position"] = max((_maxdiff(a[k]["stop_position"], b[k]["stop_position"]) for k in same),
                                  default=0.0)
    keys = [(k, s) for k in same for s in range(a[k]["decisions"])]
    for c in DECISION_FLOATS:
        floats[f"decision_{c}"] = max((_maxdiff(dec_a[x][c], dec_b[x][c]) for x in keys), default=0.0)
    order = lambda t, cols: t.sort_by([(c, "ascending") for c in cols])  # noqa: E731
    return {
        "runs": {"a": _described(a_dir), "b": _described(b_dir)},
        "episodes": len(a), "decisions": len(da),
        "discrete_differ": discrete, "float_max_abs_diff_m": floats,
        "episodes_table_equal": _tables_equal(order(ea, ["episode_id"]), order(eb, ["episode_id"])),
        "decisions_table_equal": _tables_equal(order(da, ["episode_id", "step"]), order(db, ["episode_id", "step"])),
        "episode_order_equal": ea.column("episode_id").to_pylist() == eb.column("episode_id").to_pylist(),
    }


def _described(folder) -> dict:
    """The run's folder, protocol and knob set (from its config.json), so a comparison names what it compares."""
    path = Path(folder) / "config.json"
    cfg = json.loads(path.read_text()) if path.exists() else {}
    return {"folder": str(folder), "protocol": cfg.get("protocol"), "knobs": cfg.get("surrogate_params_from"),
            "eval": cfg.get("eval")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--json", default=None, help="also write the comparison here")
    args = ap.parse_args(argv)
    result = compare(args.a, args.b)
    text = json.dumps(result, indent=1)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return 1 if result["discrete_differ"] else 0


if __name__ == "__main__":
    sys.exit(main())
