"""Score grids with shared trajectories: each configuration's records equal a run of it alone."""

import numpy as np
import pytest

from ttsjax.evaluation import grid
from ttsjax.evaluation import loop as EV
from ttsjax.world import episodes

CONFIG = EV.EvalConfig(proposer="surrogate", p_max=3, s_max=2, engine="rigid", resolution=8, max_decisions=12,
                       batch_size=4, decision_time=3.0, safety="corridor")
WEIGHTS = np.array([[0.5, 0.3, 0.2], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.2, 0.3, 0.5],
                    [0.5, 0.3, 0.2]], np.float32)
ALPHA = np.array([10.0, 10.0, 2.0, 10.0, 40.0, 1.0], np.float32)


@pytest.fixture(scope="module")
def setup():
    ev = EV.Evaluator(CONFIG)
    eps = episodes.load_split("ci_ts")[:6]
    result = grid.ScoreGrid(ev).run(eps, ev.default_params(), WEIGHTS, ALPHA, seed=3)
    return ev, eps, result


def test_each_configuration_equals_its_own_run(setup):
    ev, eps, result = setup
    base = ev.default_params()
    seen = set()
    for c in range(len(WEIGHTS)):
        params = base.replace(score=base.score.replace(weights=WEIGHTS[c], alpha=ALPHA[c]))
        alone = {r.episode_id: r for recs, _ in ev.run(eps, params, seed=3) for r in recs}
        assert [r.episode_id for r in result.records[c]] == [e.episode_id for e in eps]
        for r in result.records[c]:
            a = alone[r.episode_id]
            assert (r.termination, r.stop_index, r.decisions, r.tokens, r.collision) == \
                   (a.termination, a.stop_index, a.decisions, a.tokens, a.collision)
            np.testing.assert_allclose(r.path, a.path, atol=1e-4)
            np.testing.assert_allclose(r.waypoints, a.waypoints, atol=1e-5)
            seen.add((r.episode_id, r.decisions, tuple(np.round(r.path[-1], 2))))
    assert len(seen) > len(eps)                      # the configurations really lead to different flights


def test_shared_prefixes_save_work_and_counts_are_consistent(setup):
    _, eps, result = setup
    assert result.naive_decisions == sum(r.decisions for rs in result.records for r in rs)
    # configurations 0 and 5 differ only in alpha; 0 is listed twice in effect at the root: sharing must help
    assert len(eps) <= result.node_decisions < result.naive_decisions
    assert result.flights >= result.node_decisions


def test_bad_grids_are_rejected(setup):
    ev, eps, _ = setup
    g = grid.ScoreGrid(ev)
    with pytest.raises(ValueError, match="weights must be"):
        g.run(eps, ev.default_params(), np.ones((2, 2)), np.ones(2))
    with pytest.raises(ValueError, match="alpha finite and > 0"):
        g.run(eps, ev.default_params(), np.ones((2, 3)), np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match="alpha finite"):
        g.run(eps, ev.default_params(), np.full((1, 3), np.nan), np.ones(1))


SHARDED = r"""
import os
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import json, sys
import numpy as np
from ttsjax.world import episodes
from ttsjax.evaluation import grid
from ttsjax.evaluation import loop as EV
sys.path.insert(0, os.path.dirname(sys.argv[1]))
import test_grid as T
ev = EV.Evaluator(T.CONFIG)
eps = episodes.load_split("ci_ts")[:4]
out = {}
for n in (1, 2):
    r = grid.ScoreGrid(ev, devices=n).run(eps, ev.default_params(), T.WEIGHTS, T.ALPHA, seed=3)
    out[n] = [[(x.termination, x.decisions, x.path[-1].round(3).tolist()) for x in rs] for rs in r.records]
print(json.dumps({"same": out[1] == out[2], "n": len(out[1])}))
"""


@pytest.mark.slow  # a subprocess with its own compiles (~25 s from an empty cache): `pytest -m slow`
def test_splitting_batches_over_two_host_devices_gives_the_same_records(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "sharded.py"
    script.write_text(SHARDED)
    res = subprocess.run([sys.executable, str(script), str(Path(__file__))], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads(res.stdout.strip().splitlines()[-1]) == {"same": True, "n": len(WEIGHTS)}
