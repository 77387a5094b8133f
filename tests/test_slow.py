"""Slow checks (`python -m pytest -q -m slow`): the surrogate's calibration on a real slice of `ts`."""

import pytest

from ttsjax.evaluation import loop as EV
from ttsjax.world import episodes


@pytest.mark.slow
def test_single_pass_surrogate_stays_in_the_baselines_range():
    eps = episodes.load_split("ts")[:256]
    config = EV.EvalConfig(p_max=1, s_max=1, engine="rigid", resolution=16, batch_size=128)
    _, metrics, _ = EV.evaluate(eps, config, par=1, ser=1)
    # The baseline's single pass: SR 15-30 % (docs/surrogate.md); 256 episodes give about +-5 points.
    assert 15.0 <= metrics["ts"]["SR"] <= 35.0
    assert metrics["ts"]["OSR"] >= metrics["ts"]["SR"]
