"""ttsjax: a JAX-accelerated batch evaluator for test-time-scaled vision-language navigation of UAVs.

The packages are layers; each imports only the layers below it (checked in CI, see docs/ARCHITECTURE.md):

  ttsjax.cli         the `ttsjax` command line (argparse only)
  ttsjax.sweep       grid files: spec, plan, launch, summary
  ttsjax.viz         top-down maps and figure helpers
  ttsjax.evaluation  settings, the decision loop, score grids, metrics, the results folder, rescoring
  ttsjax.policy      scorer, Explore-Refine-Select pipeline, proposers, the learned policy, the real-VLM client
  ttsjax.sim         airframe, flight, collisions, depth and RGB views, stop detector, assistant hints
  ttsjax.world       maps, objects, episodes and splits, instruction text

The scorer as a library: `from ttsjax import scoring` (= `ttsjax.policy.scoring`). The other modules that were
public before the packages existed resolve the same way (`from ttsjax import episodes`), so scripts written
against them keep working.
"""

import importlib

__version__ = "0.1.0"

MOVED_MODULES = {
    "scoring": "ttsjax.policy.scoring", "pipeline": "ttsjax.policy.pipeline", "proposers": "ttsjax.policy.proposers",
    "evaluate": "ttsjax.evaluation.loop", "metrics": "ttsjax.evaluation.metrics",
    "results": "ttsjax.evaluation.results", "episodes": "ttsjax.world.episodes", "maps": "ttsjax.world.maps",
    "depth": "ttsjax.sim.depth", "collision": "ttsjax.sim.collision", "flight": "ttsjax.sim.flight",
    "quadrotor": "ttsjax.sim.quadrotor",
}


def __getattr__(name: str):
    if name in MOVED_MODULES:
        return importlib.import_module(MOVED_MODULES[name])
    raise AttributeError(f"module 'ttsjax' has no attribute {name!r}")
