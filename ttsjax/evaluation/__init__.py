"""Evaluation: run settings, the closed decision loop, score grids, metrics, the results folder and rescoring.
Imports `ttsjax.policy`, `ttsjax.sim` and `ttsjax.world` only."""
