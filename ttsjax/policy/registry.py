"""The proposer registry: every JAX-native proposer by name. It sits above the proposers it registers and
imports them (they never import it), so adding a proposer never creates an import cycle.

    make_proposer("surrogate", safety_notice=False)
    PROPOSERS          # name -> factory (a class, or a function for the CMA variants)

Unknown names raise a KeyError that lists the valid ones.
"""

from __future__ import annotations

from ttsjax.policy.proposers import FixedActionProposer, RandomProposer, StraightToGoal, SurrogateVLM


def _cma(greedy: bool):
    def make(**kwargs):
        # imported here: the learned policy's training stack (optax) is not needed before a CMA run
        from ttsjax.policy.learned.proposer import CMAProposer

        return CMAProposer(greedy=greedy, **kwargs)

    return make


PROPOSERS = {"surrogate": SurrogateVLM, "random": RandomProposer, "fixed": FixedActionProposer,
             "straight": StraightToGoal, "cma": _cma(greedy=False), "cma_greedy": _cma(greedy=True)}


def make_proposer(name: str, **kwargs):
    """A proposer by registry name; unknown names list the valid ones."""
    if name not in PROPOSERS:
        raise KeyError(f"unknown proposer {name!r}; valid: {sorted(PROPOSERS)}")
    return PROPOSERS[name](**kwargs)
