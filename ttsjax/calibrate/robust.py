"""How robust is each headline conclusion to the surrogate's knobs (docs/robustness.md): the conclusions as pairs
of configurations, an ensemble of knob settings consistent with the single-pass evidence, and every setting's
effect on common random numbers, flown as batched programs.

A *conclusion* is a paired difference of success rates, B - A in points, on the same episodes and random draws
(`EvalConfig.streams = "crn"`): e.g. ERS (Par 3, Ser 2) minus the single pass under `paper` safety. Its *arms*
are grouped by their static settings (safety, goal mode, hints) and their Par and Ser; each group is one compiled
program (`p_max` / `s_max` its Par / Ser: an arm never pays for another's calls), and a chunk of settings is one
`Evaluator.run_many` call per group, every (setting, arm) pair a slot configuration, as `ttsjax sweep` and
`ttsjax calibrate` run theirs.

The *ensemble* (`consistency`, `from_generations`, `prior_draws`): knob settings whose single pass (the
calibration's row: Par 1, Ser 1, the baseline protocol; `ttsjax.calibrate.fit.Simulator`) meets every target of
a targets file (default: the paper's single pass) within `scale` times an effective tolerance that adds the
simulated value's own 95 % half-width to the target's tolerance (itself a 95 % half-width):
sqrt(tol^2 + (1.96 se)^2) on each side, since a 32-episode estimate cannot be held to a 1,418-episode interval.
se: binomial for the rates (SR, OSR; SPL conservatively too), value / sqrt(n) for NE (coefficient of variation
1, the targets file's own assumption). Settings come from a calibration's generations (members filtered, no
flight) or from rejection sampling around the default over a box prior (`prior_draws`).

Outputs are written whole and moved into place, one file per chunk of settings, so a killed run loses at most
the chunk being flown and the same command continues it (`run_chunks`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from ttsjax.calibrate import space as SP
from ttsjax.evaluation import knobs as K
from ttsjax.evaluation.options import SettingsError

# the knob set the studies are centred on (knobs a setting does not set keep its values): the hand-set knobs, as
# when the committed ensembles and sensitivity were made (the baseline protocol's default before 2026-12-22)
STUDY_BASE = "handset"
RATE_METRICS = ("SR", "OSR", "SPL")        # in %, binomial sampling error (SPL: conservative, Bhatia-Davis)
Z95 = 1.96


class RobustnessError(SettingsError):
    """Bad input to the robustness or sensitivity tools (one `ttsjax: error: ...` line, exit 2)."""


# ---- conclusions -----------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Arm:
    """One configuration of a conclusion: static safety, goal mode and assistant level, traced Par, Ser and
    reflection regime. assistant None: the protocol's (the baseline's L1 hint at every decision); "none": no
    hints."""

    safety: str
    goal_mode: str = "oracle"
    par: int = 3
    ser: int = 2
    reflection: str = "helps"
    assistant: str | None = None

    @property
    def key(self) -> str:
        hints = "" if self.assistant is None else f"-{self.assistant}"
        return f"{self.safety}-{self.goal_mode}-p{self.par}s{self.ser}-{self.reflection}{hints}"

    @property
    def group(self) -> tuple:
        """The compiled program it runs in: its static settings and its own Par / Ser as the maxima (arms of
        other Par or Ser in one program would pay for its largest Par x Ser on every decision)."""
        return self.safety, self.goal_mode, self.assistant, self.par, self.ser


@dataclasses.dataclass(frozen=True)
class Conclusion:
    """Effect = SR(b) - SR(a), points. `claim`: the sign the project's text states (+1 / -1); `source`: where."""

    name: str
    label: str
    a: Arm
    b: Arm
    claim: int
    source: str


SINGLE = Arm("paper", par=1, ser=1)     # one candidate: the safety term never matters
SINGLE_NO_HINTS = Arm("paper", par=1, ser=1, assistant="none")
CONCLUSIONS = (
    Conclusion("ers_vs_single_paper", "ERS (3, 2) - single pass, paper safety", SINGLE, Arm("paper"), -1,
               "README Table 1 (baseline protocol): 21.9 vs 30.5; results/crn paired: -7 to -10"),
    Conclusion("ers_vs_single_paper_view", "ERS (3, 2) - single pass, paper_view safety", SINGLE,
               Arm("paper_view"), -1, "README Table 1: 28.6 vs 30.5"),
    Conclusion("ers_vs_single_corridor", "ERS (3, 2) - single pass, corridor safety", SINGLE, Arm("corridor"), +1,
               "README paired Table 1: +16.9 [+14.9, +18.8]"),
    Conclusion("ers_vs_single_paper_no_hints", "ERS (3, 2) - single pass, paper safety, no hints", SINGLE_NO_HINTS,
               Arm("paper", assistant="none"), +1, "README paired Table 1 (no hints): +7.3 [+6.1, +8.5]"),
    Conclusion("ers_vs_single_paper_view_no_hints", "ERS (3, 2) - single pass, paper_view safety, no hints",
               SINGLE_NO_HINTS, Arm("paper_view", assistant="none"), +1,
               "README paired Table 1 (no hints): +7.9 [+6.7, +9.2]"),
    Conclusion("ers_vs_single_corridor_no_hints", "ERS (3, 2) - single pass, corridor safety, no hints",
               SINGLE_NO_HINTS, Arm("corridor", assistant="none"), +1,
               "README paired Table 1 (no hints): +5.1 [+4.0, +6.3]"),
    Conclusion("ers_vs_single_paper_pixel", "ERS (3, 2) - single pass, paper_pixel safety", SINGLE,
               Arm("paper_pixel"), +1, "no earlier claim (no Table 1 row): the sign the ensemble found, "
               "+27.6 in results/robustness/ensemble; the published RoI read around the candidate's own pixel"),
    Conclusion("corridor_vs_paper", "ERS (3, 2): corridor - paper safety", Arm("paper"), Arm("corridor"), +1,
               "README (legacy protocol): 52.3 vs 20.1"),
    Conclusion("best_of_n_vs_ers", "best-of-6 - ERS (3, 2) at 6 calls, corridor", Arm("corridor"),
               Arm("corridor", par=6, ser=1), +1, "README equal budget (legacy): 55.4 vs 52.2"),
    Conclusion("reflection_helps_vs_neutral", "ERS (3, 2): reflection helps - neutral, corridor",
               Arm("corridor", reflection="neutral"), Arm("corridor"), +1,
               "README equal budget (legacy): 52.2 vs 52.0"),
    Conclusion("reflection_helps_vs_noop", "ERS (3, 2): reflection helps - no-op, corridor",
               Arm("corridor", reflection="noop"), Arm("corridor"), +1, "issue 14: the true no-op neutral variant"),
    Conclusion("oracle_vs_bearing_goal", "ERS (3, 2): oracle - bearing goal, paper_view", Arm("paper_view", "bearing"),
               Arm("paper_view"), +1, "README Table 1: 28.6 vs 23.3"),
)


def conclusion_arms(conclusions=CONCLUSIONS) -> list[Arm]:
    """The distinct arms, in first-use order."""
    return list(dict.fromkeys(a for c in conclusions for a in (c.a, c.b)))


def plan_arms(conclusions=CONCLUSIONS) -> list[str]:
    """What a run's chunk files depend on, for its plan: the arms' keys. A conclusion's claim, label or source
    only enters the summary, so editing one (or adding a conclusion over the same arms) reuses every chunk."""
    return [a.key for a in conclusion_arms(conclusions)]


def arm_params(base, knobs: dict, reflection: str):
    """`base` (an arm's `EvalParams`, reflection helps) with the knobs set, then the reflection regime's knobs (the
    regime wins: a no-op stays a no-op whatever `surrogate.anchor` the setting has)."""
    import jax.numpy as jnp

    from ttsjax.policy import proposers as P

    params = K.apply_knobs(base, knobs)
    regime = P.REFLECTION_REGIMES[reflection]
    if regime:
        params = params.replace(proposer=params.proposer.replace(**{k: jnp.float32(v) for k, v in regime.items()}))
    return params


class ConclusionBench:
    """The compiled programs of the conclusions' arms: `evaluate(knob sets)` flies every (setting, arm) on every
    episode, one `run_many` per group, and returns {arm key: success (settings, episodes) bool}."""

    def __init__(self, run_args: argparse.Namespace, episodes, max_settings: int, conclusions=CONCLUSIONS,
                 evaluators: dict | None = None):
        from ttsjax.evaluation import loop as EV
        from ttsjax.evaluation import runspec

        self.conclusions = tuple(conclusions)
        self.episodes = list(episodes)
        self.ids = [e.episode_id for e in self.episodes]
        evaluators = {} if evaluators is None else evaluators
        groups: dict[tuple, list[Arm]] = {}
        for arm in conclusion_arms(self.conclusions):
            groups.setdefault(arm.group, []).append(arm)
        self.groups, self.base, self.configs = groups, {}, {}
        for (safety, goal, assistant, _par, _ser), arms in groups.items():
            hints = {} if assistant is None else {"assistant": assistant}
            args = argparse.Namespace(**{**vars(run_args), "safety": safety, "goal_mode": goal, **hints})
            n_items = max_settings * len(arms) * len(self.episodes)
            config = runspec.eval_config(args, n_items, max(a.par for a in arms), max(a.ser for a in arms))
            if config not in evaluators:
                evaluators[config] = EV.Evaluator(config)
            self.configs[arms[0].group] = config
            for arm in arms:
                a = argparse.Namespace(**{**vars(args), "par": arm.par, "ser": arm.ser, "reflection": "helps"})
                self.base[arm] = (evaluators[config], runspec.eval_params(evaluators[config], a))

    def evaluate(self, knob_sets, seed: int) -> dict[str, np.ndarray]:
        from ttsjax.evaluation import metrics as M

        position = {i: k for k, i in enumerate(self.ids)}
        out = {}
        for arms in self.groups.values():
            ev = self.base[arms[0]][0]
            pairs = [(s, arm) for s in range(len(knob_sets)) for arm in arms]
            params = [arm_params(self.base[arm][1], knob_sets[s], arm.reflection) for s, arm in pairs]
            success = np.zeros((len(pairs), len(self.ids)), bool)
            seen = np.zeros_like(success)
            for c, recs, _table in ev.run_many(self.episodes, params, seed=seed):
                if not recs:
                    continue
                sr = M.per_episode(recs, ("SR",))["SR"][0]
                for r, v in zip(recs, np.asarray(sr)):
                    success[c, position[r.episode_id]] = v > 0
                    seen[c, position[r.episode_id]] = True
            if not seen.all():
                raise RuntimeError("run_many returned fewer episodes than it was given")
            for arm in arms:
                rows = [j for j, (_s, a) in enumerate(pairs) if a == arm]
                out[arm.key] = success[rows]
        return out


# ---- effects and their summary ---------------------------------------------------------------------------

def effects(success: dict, conclusions=CONCLUSIONS, bootstrap: int = 1000, seed: int = 0) -> dict:
    """{conclusion: {"effect": (S,), "ci": (S, 2), "a": (S,), "b": (S,)}} in SR points, from {arm key: success
    (S, E)}: the effect is mean(b) - mean(a) over the episodes, its interval a paired percentile bootstrap
    (`ttsjax.evaluation.compare.paired_bootstrap`, one set of resampled episodes shared by every setting).
    "pooled": (mean, lo, hi), the ensemble's mean effect, its interval the same bootstrap over episodes of the
    per-episode difference averaged over the settings (the settings are taken as given, not resampled)."""
    from ttsjax.evaluation import compare as CMP

    out = {}
    for c in conclusions:
        a = np.asarray(success[c.a.key], np.float64) * 100
        b = np.asarray(success[c.b.key], np.float64) * 100
        index = CMP.resample_index(a.shape[1], bootstrap, seed)
        ci = np.array([CMP.paired_bootstrap(b[s] - a[s], index) for s in range(a.shape[0])]).reshape(-1, 2)
        pooled = (b - a).mean(0)
        out[c.name] = {"effect": b.mean(1) - a.mean(1), "ci": ci, "a": a.mean(1), "b": b.mean(1),
                       "pooled": (float(pooled.mean()), *CMP.paired_bootstrap(pooled, index))}
    return out


def spread_sd(effect: np.ndarray, ci: np.ndarray) -> float:
    """The settings' spread of effects net of episode noise: sqrt(max(0, var(effects) - mean(se^2))), se = a
    setting's 95 % interval width / 3.92 (a method-of-moments estimate of the between-setting sd)."""
    effect, ci = np.asarray(effect, np.float64), np.asarray(ci, np.float64).reshape(-1, 2)
    if effect.size < 2:
        return 0.0
    se = (ci[:, 1] - ci[:, 0]) / (2 * Z95)
    return float(np.sqrt(max(0.0, np.var(effect, ddof=1) - np.mean(se ** 2))))


def summarise(effect_rows: dict, conclusions=CONCLUSIONS) -> list[dict]:
    """Per conclusion over the ensemble: the fraction of settings whose effect has the claimed sign (a zero
    effect does not hold), the fractions above and below 0, the median and the 5-95 % range (numpy's linear
    percentiles), and the fraction whose paired interval excludes 0 on the claimed side."""
    rows = []
    for c in conclusions:
        e = np.asarray(effect_rows[c.name]["effect"], np.float64)
        ci = np.asarray(effect_rows[c.name]["ci"], np.float64).reshape(-1, 2)
        sure = (ci[:, 0] > 0) if c.claim > 0 else (ci[:, 1] < 0)
        rows.append({"name": c.name, "label": c.label, "claim": c.claim, "source": c.source, "n": int(e.size),
                     "holds": float(np.mean(np.sign(e) == c.claim)), "positive": float(np.mean(e > 0)),
                     "negative": float(np.mean(e < 0)), "median": float(np.median(e)),
                     "p05": float(np.percentile(e, 5)), "p95": float(np.percentile(e, 95)),
                     "significant": float(np.mean(sure)), "spread_sd": spread_sd(e, ci)})
        if "pooled" in effect_rows[c.name]:
            rows[-1]["pooled"] = [float(v) for v in effect_rows[c.name]["pooled"]]
    return rows


def summary_markdown(rows: list[dict], reference: dict | None = None) -> str:
    """The "How robust is each conclusion" table: claim, fraction where its sign holds, median, 5-95 % range;
    `reference` {conclusion: (effect, lo, hi)}: the hand-set default's effect and paired interval."""
    head = ("| conclusion (B - A, SR points) | claimed sign | sign holds | median | 5-95 % range | CI excludes 0 | "
            "ensemble mean [95 %] | spread net of noise (sd) |")
    lines = [head + (" reference knobs [95 %] |" if reference else ""),
             "|---|---|---|---|---|---|---|---|" + ("---|" if reference else "")]
    for r in rows:
        pooled = r.get("pooled")
        mean = f"{pooled[0]:+.1f} [{pooled[1]:+.1f}, {pooled[2]:+.1f}]" if pooled else "–"
        line = (f"| {r['label']} | {'+' if r['claim'] > 0 else '-'} | {100 * r['holds']:.0f} % of {r['n']} | "
                f"{r['median']:+.1f} | [{r['p05']:+.1f}, {r['p95']:+.1f}] | {100 * r['significant']:.0f} % | "
                f"{mean} | {r.get('spread_sd', 0.0):.1f} |")
        if reference:
            e, lo, hi = reference[r["name"]]
            line += f" {e:+.1f} [{lo:+.1f}, {hi:+.1f}] |"
        lines.append(line)
    return "\n".join(lines) + "\n"


# ---- the ensemble ----------------------------------------------------------------------------------------

def sampling_error(metric: str, value: float, n: int) -> float:
    """The simulated value's standard error at n episodes (module docstring)."""
    if n <= 0 or value is None or not math.isfinite(value):
        return math.inf
    if metric in RATE_METRICS:
        q = min(max(value / 100.0, 0.0), 1.0)
        return 100.0 * math.sqrt(q * (1 - q) / n)
    if metric == "NE":
        return abs(value) / math.sqrt(n)
    return 0.0


def consistency(targets, metrics: dict, n: dict, scale: float = 1.0, noise: bool = True) -> float:
    """The largest |residual| of a setting over the targets, each residual (simulated - value) over `scale` x the
    effective tolerance on its side (sqrt(tol^2 + (1.96 se)^2); tol alone with noise False); the setting is consistent
    when it is <= 1. `metrics` {split: {metric: value}}, `n` {split: episodes}; a missing value is inf."""
    worst = 0.0
    for t in targets:
        v = (metrics.get(t.split) or {}).get(t.metric)
        if v is None or not math.isfinite(v):
            return math.inf
        below, above = t.tolerance
        se = sampling_error(t.metric, v, n.get(t.split, 0)) if noise else 0.0
        tol = math.sqrt((above if v > t.value else below) ** 2 + (Z95 * se) ** 2)
        worst = max(worst, abs(v - t.value) / (scale * tol))
    return worst


def from_generations(generations: list[dict], targets, n: dict, scale: float, noise: bool = True) -> list[dict]:
    """The members of a calibration's generations (`gen-*.json` documents) consistent with `targets`: [{"source":
    "generation G member M", "knobs", "metrics", "consistency"}], generation order, duplicates dropped."""
    out, seen = [], set()
    for g in generations:
        for m, member in enumerate(g.get("population", [])):
            worst = consistency(targets, member.get("metrics") or {}, n, scale, noise)
            key = tuple(sorted(member["knobs"].items()))
            if worst <= 1.0 and key not in seen:
                seen.add(key)
                out.append({"source": f"generation {g['generation']} member {m}", "knobs": dict(member["knobs"]),
                            "metrics": member.get("metrics"), "consistency": worst})
    return out


DEFAULT_PRIOR_KNOBS = SP.DEFAULT_KNOBS + ("surrogate.down_bias", "surrogate.p_correct", "surrogate.p_avoid",
                                          "surrogate.anchor", "surrogate.candidate_correlation")


def prior_draws(dims, start: dict, n: int, width: float, seed: int) -> list[dict]:
    """n knob settings from the box prior: each knob uniform within +-`width` of its start value in the unit
    coordinates of its search bounds (`ttsjax.calibrate.space`; log scales where they are), clipped to [0, 1]."""
    if not (math.isfinite(width) and 0 < width <= 1):
        raise RobustnessError(f"--prior-width must be in (0, 1], got {width}")
    u0 = np.asarray(SP.to_unit(dims, start))
    rng = np.random.default_rng(seed)
    units = np.clip(u0 + rng.uniform(-width, width, size=(n, len(dims))), 0.0, 1.0)
    return [SP.to_knobs(dims, u) for u in units]


# ---- chunked, resumable evaluation -----------------------------------------------------------------------

def read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def write_json(path: Path, obj) -> None:
    from ttsjax.world.files import atomic_write_text

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(jsonable(obj), indent=1, sort_keys=True, allow_nan=False) + "\n")


def jsonable(x):
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def run_chunks(folder: Path, label: str, settings: list[dict], chunk: int, compute, log=print,
               until=None) -> list[dict]:
    """`compute(knob sets) -> {field: per-setting list}` over `settings` in chunks of `chunk`, each chunk's result
    written to folder/<label>-NNNNN.json whole; a chunk file that holds the same settings is reused (resume).
    Returns the chunks' documents in order; stops early once `until(documents so far)` is true."""
    docs = []
    for i, lo in enumerate(range(0, len(settings), chunk)):
        part = settings[lo: lo + chunk]
        path = Path(folder) / f"{label}-{i:05d}.json"
        doc = read_json(path)
        if isinstance(doc, dict) and doc.get("settings") == jsonable(part):
            log(f"{label} chunk {i}: kept ({path.name})")
        else:
            import time

            t0 = time.perf_counter()
            doc = jsonable({"chunk": i, "settings": part, **compute(part)})
            doc["wall_s"] = time.perf_counter() - t0
            write_json(path, doc)
            log(f"{label} chunk {i}: {len(part)} settings in {doc['wall_s']:.0f} s")
        docs.append(doc)
        if until is not None and until(docs):
            break
    return docs


# plan keys that change no chunk's content (chunk files are recognised by their settings): a rerun may change them
PLAN_IGNORED = frozenset({"settings", "tolerance_scale", "bootstrap", "candidates"})


def same_plan(stored: dict, plan: dict) -> list[str]:
    """The plan keys that differ (`PLAN_IGNORED` aside)."""
    plan = jsonable(plan)
    return sorted(k for k in set(plan) | set(stored) if k not in PLAN_IGNORED and plan.get(k) != stored.get(k))


def check_folder(out: Path, plan: dict, overwrite: bool, kind: str) -> None:
    """Refuse a folder that holds another run of this tool (its config.json "plan" differs beyond `PLAN_IGNORED`)
    or other files; with `overwrite`, remove a run of this tool first."""
    import shutil

    cfg = out / "config.json"
    if not out.exists():
        return
    if not out.is_dir():
        raise RobustnessError(f"{out} is a file, not a folder")
    stored = read_json(cfg)
    if overwrite:
        if stored is None and any(out.iterdir()):
            raise RobustnessError(f"{out} holds files that are not a {kind} run; choose another --out")
        shutil.rmtree(out)
        return
    if stored is None:
        if any(out.iterdir()):
            raise RobustnessError(f"{out} is not empty and holds no {kind} run; choose another --out")
        return
    diff = same_plan(stored.get("plan") or {}, plan) if stored.get("kind") == kind else []
    if stored.get("kind") != kind or diff:
        raise RobustnessError(f"{out} holds another {kind} run (differs in {', '.join(diff) or 'kind'}); rerun it "
                              "with its own settings, choose another --out, or pass --overwrite")
