"""The search space of a calibration: which knobs are fitted and over what bounds.

`--knobs` is a comma-separated list of knob names (`ttsjax.evaluation.knobs`: `surrogate.<field>`,
`detector.<field>`), each optionally with its bounds: `NAME`, `NAME=LO:HI` or `NAME=LO:HI:log`. Without bounds a
knob takes its entry of `SEARCH_BOUNDS`, else [0, 1] for a probability, else [default / 4, default * 4] on a log
scale. The optimiser works in the unit cube: coordinate u in [0, 1] is LO + u (HI - LO), or LO (HI / LO) ** u on
a log scale. Bounds must lie inside the knob's valid range (`knobs.knob_problem`).
"""

from __future__ import annotations

import dataclasses
import math

from ttsjax.evaluation import knobs as K
from ttsjax.evaluation.options import SettingsError

# The knobs a default calibration fits: those that move NE / SR / OSR / SPL and their split differences under the
# baseline protocol (docs/calibrate.md says why each): how the surrogate finds its way (hint following, blind
# bearing noise, obstacle awareness), how it recognises the target (px50, and the unseen-object factor that alone
# separates UO from TS), and the detector that turns an approach into a stop (peak probability, px50, look-alikes).
DEFAULT_KNOBS = (
    "surrogate.p_follow_hint", "surrogate.blind_bearing_noise", "surrogate.p_obstacle_aware",
    "surrogate.recog_px50", "surrogate.unseen_px_factor", "surrogate.unseen_map_factor",
    "detector.detect_prob", "detector.false_stop_prob", "detector.px50",
)
# (lo, hi, log) search bounds of knobs whose valid range is unbounded or too wide to search
SEARCH_BOUNDS: dict[str, tuple[float, float, bool]] = {
    "surrogate.blind_bearing_noise": (0.05, 2.0, True),
    "surrogate.bearing_noise": (0.02, 1.0, True),
    "surrogate.range_noise": (0.02, 1.0, True),
    "surrogate.recog_px50": (2.0, 64.0, True),
    "surrogate.recog_px_scale": (0.1, 2.0, True),
    "surrogate.unseen_px_factor": (0.5, 8.0, True),
    "surrogate.unseen_map_factor": (1.0, 8.0, True),
    "surrogate.step_median": (2.0, 15.0, True),
    "surrogate.step_sigma": (0.05, 1.5, True),
    "surrogate.down_bias": (0.0, 3.0, False),
    "surrogate.notice_factor": (0.0, 1.0, False),
    "surrogate.clear_margin": (0.5, 10.0, True),
    "surrogate.approach_margin": (0.5, 15.0, True),
    "detector.px50": (4.0, 128.0, True),
    "detector.px_scale": (0.1, 2.0, True),
    "detector.vis_power": (0.0, 4.0, False),
    "detector.sim_power": (0.0, 6.0, False),
}


@dataclasses.dataclass(frozen=True)
class Dimension:
    """One fitted knob: `name`, bounds [lo, hi], log scale or linear."""

    name: str
    lo: float
    hi: float
    log: bool = False

    def value(self, u: float) -> float:
        """The knob's value at unit coordinate u (clipped to [0, 1])."""
        u = min(max(float(u), 0.0), 1.0)
        if self.log:
            return float(math.exp(math.log(self.lo) + u * (math.log(self.hi) - math.log(self.lo))))
        return float(self.lo + u * (self.hi - self.lo))

    def unit(self, value: float) -> float:
        """The unit coordinate of a value (clipped to the bounds)."""
        v = min(max(float(value), self.lo), self.hi)
        if self.log:
            return (math.log(v) - math.log(self.lo)) / (math.log(self.hi) - math.log(self.lo))
        return (v - self.lo) / (self.hi - self.lo)

    def describe(self) -> str:
        return f"{self.name}={self.lo:g}:{self.hi:g}" + (":log" if self.log else "")

    def asdict(self) -> dict:
        return dataclasses.asdict(self)


def default_bounds(name: str) -> tuple[float, float, bool]:
    """(lo, hi, log) of knob `name` without bounds given (see the module docstring)."""
    if name in SEARCH_BOUNDS:
        return SEARCH_BOUNDS[name]
    rng = K.knob_ranges()[name]
    if rng.get("low") == 0.0 and rng.get("high") == 1.0:
        return 0.0, 1.0, False
    section, field = name.split(".", 1)
    if section == "surrogate":
        from ttsjax.policy.proposers import SurrogateParams as cls
    else:
        from ttsjax.sim.detector import DetectorParams as cls
    default = float(getattr(cls(), field))
    if default <= 0:
        raise SettingsError(f"--knobs {name}: give its bounds, {name}=LO:HI (no default search range)")
    return default / 4.0, default * 4.0, True


def parse_knobs(text: str | None) -> list[Dimension]:
    """The dimensions of a `--knobs` value (None: `DEFAULT_KNOBS`); SettingsError names what is wrong."""
    items = list(DEFAULT_KNOBS) if text is None else [s.strip() for s in text.split(",") if s.strip()]
    if not items:
        raise SettingsError("--knobs is empty; give knob names, e.g. surrogate.p_follow_hint,detector.detect_prob")
    dims: list[Dimension] = []
    for item in items:
        name, eq, bounds = item.partition("=")
        name = name.strip()
        if name not in K.knob_ranges():
            raise SettingsError(f"--knobs: {K.knob_problem(name, 0.0)}")
        if any(d.name == name for d in dims):
            raise SettingsError(f"--knobs: {name} is given twice")
        if not eq:
            lo, hi, log = default_bounds(name)
        else:
            parts = bounds.split(":")
            if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] not in ("log", "lin")):
                raise SettingsError(f"--knobs {item!r}: expected NAME=LO:HI or NAME=LO:HI:log")
            try:
                lo, hi = float(parts[0]), float(parts[1])
            except ValueError:
                raise SettingsError(f"--knobs {item!r}: bounds must be numbers") from None
            log = len(parts) == 3 and parts[2] == "log"
            if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
                raise SettingsError(f"--knobs {item!r}: bounds must be finite with LO < HI")
            if log and lo <= 0:
                raise SettingsError(f"--knobs {item!r}: a log scale needs LO > 0")
        for v in (lo, hi):
            if problem := K.knob_problem(name, v):
                raise SettingsError(f"--knobs {name} bounds [{lo:g}, {hi:g}]: {problem}")
        dims.append(Dimension(name, float(lo), float(hi), bool(log)))
    return dims


def to_knobs(dims, u) -> dict[str, float]:
    """{name: value} of a unit-cube point."""
    return {d.name: d.value(x) for d, x in zip(dims, u)}


def to_unit(dims, knobs: dict) -> list[float]:
    return [d.unit(knobs[d.name]) for d in dims]
