"""ttsjax: a JAX-accelerated batch evaluator for test-time-scaled vision-language navigation of UAVs."""

__version__ = "0.1.0"
