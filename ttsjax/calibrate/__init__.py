"""`ttsjax calibrate`: fit the traced knobs of the surrogate VLM and the stop detector to target metrics
(docs/calibrate.md). `targets` reads and checks the targets file, `space` the fitted knobs and their bounds,
`fit` runs CMA-ES with each generation flown as one batched program, `report` writes the fitted knob file, the
residual table and the convergence figure."""

from ttsjax.calibrate.fit import CalibrationError, Setup, calibrate, objective
from ttsjax.calibrate.space import DEFAULT_KNOBS, Dimension, parse_knobs
from ttsjax.calibrate.targets import DEFAULT_TARGETS, Target, Targets, TargetsError, load_targets

__all__ = ["CalibrationError", "DEFAULT_KNOBS", "DEFAULT_TARGETS", "Dimension", "Setup", "Target", "Targets",
           "TargetsError", "calibrate", "load_targets", "objective", "parse_knobs"]
