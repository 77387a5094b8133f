"""The experiment scripts run end to end on tiny settings and write what they promise."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow  # the experiment 6 script end to end (~60 s of compiles): `pytest -m slow`
def test_score_grid_script_writes_table_figures_and_timing(tmp_path):
    out = tmp_path / "grid"
    res = subprocess.run(
        [sys.executable, str(ROOT / "experiments/score_grid.py"), "--episodes", "3", "--step", "0.5", "--alphas",
         "5,20", "--peer-configs", "2", "--holdout", "2", "--devices", "1", "--resolution", "8", "--out", str(out)],
        capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    for name in ("config.json", "configs.csv", "outcomes.parquet", "heatmap.png", "alpha.png", "table.md"):
        assert (out / name).exists(), name
    timing = json.loads((out / "timing.json").read_text())
    assert timing["configurations"] == 12 and timing["episodes"] == 3
    assert timing["node_decisions"] <= timing["naive_decisions"]
    assert timing["peer"]["episodes_compared"] == 6 and len(timing["holdout"]["rows"]) == 1  # no 0.5/0.3/0.2 here
    table = pq.read_table(out / "outcomes.parquet")
    assert table.num_rows == 12 * 3
    assert sum(1 for _ in open(out / "configs.csv")) == 13


def test_sweep_plots_read_the_committed_summaries(tmp_path):
    for script, folder, png in (("budget_plot.py", "equal_budget_sweep", "budget.png"),
                                ("goal_safety_plot.py", "goal_safety", "goal_safety.png")):
        dst = tmp_path / folder
        dst.mkdir()
        shutil.copy(ROOT / "results" / folder / "summary.csv", dst / "summary.csv")
        res = subprocess.run([sys.executable, str(ROOT / "experiments" / script), str(dst)], capture_output=True,
                             text=True, timeout=300, cwd=ROOT)
        assert res.returncode == 0, res.stderr[-3000:]
        assert (dst / png).stat().st_size > 10_000
    rows = (tmp_path / "equal_budget_sweep" / "table.md").read_text().count("\n| ")
    assert rows == 1 + 13   # the header and one row per configuration
