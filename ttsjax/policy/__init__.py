"""Policies: the Explore-Refine-Select scorer and pipeline, the proposers (surrogate VLM, baselines, the learned CMA
policy, a real VLM behind an OpenAI-compatible server). Imports `ttsjax.sim` and `ttsjax.world` only."""
