"""The calibration loop (`ttsjax calibrate`, docs/calibrate.md): CMA-ES over the unit cube of the fitted knobs,
each generation's population evaluated as ONE `Evaluator.run_many` program (every setting a slot configuration,
every setting on every episode, common random numbers), the objective a weighted mean of squared residuals
normalised by each target's tolerance.

The folder (`--out`):
  config.json                   what the calibration is (compared on --resume), "format": "ttsjax.calibration/1"
  generations/gen-NNNNN.json    one file per finished generation: its population (unit point, knobs, metrics per
                                split, objective), its summary, and the optimiser's state after it (pickled, b64)
  final.json                    the final evaluation: the start, the best setting evaluated and the optimiser's
                                mean, re-flown on fresh random draws (seed + 1), with bootstrap intervals
  checks.json                   (--checks) the check rows with the fitted detector knobs
  fitted_knobs.json             the knob file `ttsjax run --surrogate-params` takes
  residuals.md, residuals.json  the residual table against the targets
  convergence.png               best / median objective per generation, the mean's knobs
Every file is written whole and moved into place (`ttsjax.world.files.atomic_write`). A generation is the unit of
work kept: a kill loses at most the generation being flown; `--resume` continues after the last generation file,
from the optimiser state it holds (the optimiser draws from its own random state, pickled with it, so a resumed
calibration asks for the same populations as an uninterrupted one).
"""

from __future__ import annotations

import argparse
import base64
import dataclasses
import json
import math
import pickle
import shutil
import time
from pathlib import Path

import numpy as np

from ttsjax.calibrate import space as SP
from ttsjax.calibrate.targets import Targets
from ttsjax.evaluation import knobs as K
from ttsjax.evaluation.options import RunOptions, SettingsError
from ttsjax.evaluation.results import eval_as_written

CALIBRATION_FORMAT = "ttsjax.calibration/1"
GEN_DIR = "generations"
OUTPUTS = ("fitted_knobs.json", "residuals.md", "residuals.json", "convergence.png")
RESULT_FILES = ("final.json", "checks.json") + OUTPUTS
# config.json keys that do not change what a generation computes: not compared on --resume
RESUME_IGNORED = frozenset({"generations", "out_dir", "resume", "overwrite", "checks", "command", "quiet"})
MISSING_PENALTY = 100.0       # squared residual of a target whose metric has no valid episode
DIAGNOSTICS = ("collision", "cause_false_stop", "cause_missed_stop", "cause_success", "decisions")
FINAL_BOOTSTRAP = 1000


class CalibrationError(SettingsError):
    """A calibration folder or setting that cannot be used (a user error: one `ttsjax: error: ...` line)."""


@dataclasses.dataclass
class Setup:
    """What a calibration is: targets, fitted knobs, optimiser and run settings."""

    targets: Targets
    dims: list
    population: int = 64
    generations: int = 10
    episodes: int | None = 64           # first N of each split (None: all)
    seed: int = 0
    sigma0: float = 0.25                # initial CMA step size, in unit-cube coordinates
    protocol: str = "baseline"
    engine: str = "rigid"
    resolution: int = 16
    par: int = 1
    ser: int = 1
    batch_size: int = 256
    base: str | None = None             # the knob file or built-in set the fit starts from (and keeps for the knobs
    #                                     it does not fit); None: the protocol's ("paper_single_pass" under baseline)
    checks: bool = False
    tail: str = "full"
    max_decisions: int = 200
    decision_time: float = 5.0

    def __post_init__(self):
        if self.base is None:
            from ttsjax.evaluation import protocol

            self.base = protocol.knob_set(self.protocol)

    def run_args(self, **over) -> argparse.Namespace:
        """The `ttsjax run` options of the simulated row (what `runspec` builds the config and params from)."""
        opts = dict(vars(RunOptions()), split=",".join(self.targets.splits), episodes=self.episodes,
                    proposer="surrogate", protocol=self.protocol, par=self.par, ser=self.ser, engine=self.engine,
                    resolution=self.resolution, batch_size=self.batch_size, seed=self.seed, tail=self.tail,
                    max_decisions=self.max_decisions, decision_time=self.decision_time)
        opts.update(detector_param=[], surrogate_params=self.base)
        opts.update(over)
        return argparse.Namespace(**opts)

    def run_command(self, knob_file: str, seed: int | None = None) -> str:
        """The `ttsjax run` command line that flies the knob file's setting on the fit's episodes (seed: default
        the fit's; the final evaluation's, seed + 1, reproduces the residual table)."""
        eps = f" --episodes {self.episodes}" if self.episodes else ""
        extra = "".join(f" --{k.replace('_', '-')} {getattr(self, k)}" for k, v in
                        (("max_decisions", 200), ("decision_time", 5.0)) if getattr(self, k) != v)
        return (f"ttsjax run --split {','.join(self.targets.splits)}{eps} --par {self.par} --ser {self.ser} "
                f"--engine {self.engine} --resolution {self.resolution} --protocol {self.protocol}{extra} "
                f"--seed {self.seed if seed is None else seed} --surrogate-params {knob_file}")


# ---- objective -------------------------------------------------------------------------------------------

def residuals(targets, metrics: dict) -> list[float]:
    """Normalised residual of each target (`Target.residual`) given {split: {metric: value}}."""
    return [t.residual((metrics.get(t.split) or {}).get(t.metric)) for t in targets]


def objective(targets, metrics: dict) -> float:
    """Weighted mean of the squared normalised residuals (a missing metric counts `MISSING_PENALTY`): 1 means
    every target off by exactly its tolerance; a setting that meets every target scores <= 1 (not conversely)."""
    ws = [t.weight for t in targets]
    sq = [r * r if math.isfinite(r) else MISSING_PENALTY for r in residuals(targets, metrics)]
    total = sum(ws)
    return float(sum(w * s for w, s in zip(ws, sq)) / total) if total > 0 else 0.0


# ---- evaluation ------------------------------------------------------------------------------------------

class Simulator:
    """One compiled program for the calibration's row: `evaluate(knob sets)` flies every setting on every
    episode in one `run_many` call and returns each setting's metrics per split."""

    def __init__(self, setup: Setup, evaluator=None, max_settings: int | None = None):
        from ttsjax.evaluation import loop as EV
        from ttsjax.evaluation import runspec
        from ttsjax.evaluation.settings import metric_names

        self.setup = setup
        args = setup.run_args()
        problems = runspec.value_problems(args)
        if problems:
            raise CalibrationError(problems[0])
        self.splits, self.episodes = runspec.load_episodes(args)
        n_items = len(self.episodes) * max(max_settings or setup.population, 1)
        try:
            config = runspec.eval_config(args, n_items)
        except (ValueError, KeyError) as e:
            raise CalibrationError(str(e)) from None
        self.ev = evaluator if evaluator is not None else EV.Evaluator(config)
        self.config = self.ev.config
        self.base = runspec.eval_params(self.ev, args)
        wanted = list(dict.fromkeys(list(setup.targets.metrics) + list(DIAGNOSTICS)))
        self.names = tuple(n for n in wanted if n in metric_names(self.config))
        self.episode_ids_hash = runspec.ids_hash([e.episode_id for e in self.episodes])
        self.stats: dict = {}

    def start_knobs(self, dims) -> dict[str, float]:
        """The values the fitted knobs have before the fit (defaults, or the base knob file's)."""
        return {d.name: K.get_knob(self.base, d.name) for d in dims}

    def evaluate(self, knob_sets, seed: int, bootstrap: int = 0, on_decision=None) -> list[dict]:
        """[{split: metrics dict}] of each knob set ({name: value}, applied over the base), one `run_many`."""
        from ttsjax.evaluation import metrics as M

        params = [K.apply_knobs(self.base, ks) for ks in knob_sets]
        records: list[list] = [[] for _ in params]
        t0 = time.perf_counter()
        for c, recs, _table in self.ev.run_many(self.episodes, params, seed=seed, on_decision=on_decision):
            records[c] += recs
        wall = time.perf_counter() - t0
        out = []
        for recs in records:
            m = M.compute_metrics(recs, self.names, by=("split",), bootstrap=bootstrap, seed=seed)
            out.append({s: m.get(s, {}) for s in self.splits})
        self.stats = {"wall_s": wall, "settings": len(params), "episodes": len(self.episodes),
                      "episode_decisions": int(sum(r.decisions for rs in records for r in rs)),
                      "loop": dict(self.ev.stats)}
        return out


def _point_metrics(m: dict, names) -> dict:
    """{split: {metric: value}} (no intervals) of a per-split metrics dict."""
    return {s: {k: v.get(k) for k in names} for s, v in m.items()}


# ---- the folder ------------------------------------------------------------------------------------------

def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _write_json(path: Path, obj) -> None:
    from ttsjax.world.files import atomic_write_text

    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=True, allow_nan=False) + "\n")


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def holds_calibration(out: Path) -> bool:
    """True if `out` holds a calibration, False if it may take one (absent, or empty but for the lock and
    temporaries); CalibrationError otherwise (a file, or a folder of other files)."""
    from ttsjax.evaluation.run_folder import LOCK_NAME
    from ttsjax.world.files import TMP_PATTERN

    if not out.exists():
        return False
    if not out.is_dir():
        raise CalibrationError(f"{out} is a file, not a folder")
    cfg = _read_json(out / "config.json")
    if isinstance(cfg, dict) and cfg.get("format") == CALIBRATION_FORMAT:
        return True
    if (out / "config.json").exists():
        raise CalibrationError(f"{out} holds no calibration: its config.json has no \"format\": "
                               f"\"{CALIBRATION_FORMAT}\"; choose another --out")
    import fnmatch

    foreign = sorted(e.name for e in out.iterdir() if e.name != LOCK_NAME and not fnmatch.fnmatch(e.name, TMP_PATTERN)
                     and not (e.name == GEN_DIR and e.is_dir() and not any(e.iterdir())))
    if foreign:
        raise CalibrationError(f"{out} is not empty and holds no calibration ({foreign[0]} is not a calibration's "
                               "file); choose another --out")
    return False


def config_doc(setup: Setup, sim: Simulator, out: Path, command) -> dict:
    import cma

    from ttsjax.evaluation import runspec

    return _jsonable({
        "format": CALIBRATION_FORMAT, "command": command, "out_dir": str(out),
        "targets": {"path": setup.targets.path, "name": setup.targets.name, "text": setup.targets.text},
        "knobs": [d.asdict() for d in setup.dims],
        "start": sim.start_knobs(setup.dims),
        "optimiser": {"name": "CMA-ES (pycma)", "version": cma.__version__, "population": setup.population,
                      "sigma0": setup.sigma0, "space": "unit cube of the knobs' bounds", "seed": setup.seed},
        "generations": setup.generations, "checks": setup.checks,
        "run": {"protocol": setup.protocol, "engine": setup.engine, "resolution": setup.resolution, "par": setup.par,
                "ser": setup.ser, "seed": setup.seed, "base_knob_file": setup.base, "tail": setup.tail,
                "max_decisions": setup.max_decisions, "decision_time": setup.decision_time,
                "base_knobs": K.read_knob_file(setup.base) if setup.base else {}},
        "splits": sim.splits, "episodes_per_split": setup.episodes, "episodes": len(sim.episodes),
        "episode_ids_hash": sim.episode_ids_hash, "eval": dataclasses.asdict(sim.config),
        "metric_names": list(sim.names),
        "equivalent_run": setup.run_command(str(out / "fitted_knobs.json"), final_seed(setup)),
        "proposer_params": runspec.params_dict(sim.base.proposer),
        "detector_params": runspec.params_dict(sim.base.detector),
        "detect_prob": float(sim.base.detect_prob), "false_stop_prob": float(sim.base.false_stop_prob),
    })


def _differences(stored: dict, new: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(stored) | set(new)):
        if not prefix and k in RESUME_IGNORED:
            continue
        a, b = stored.get(k, "<absent>"), new.get(k, "<absent>")
        if k == "eval" and isinstance(a, dict) and isinstance(b, dict):
            a = {kk: vv for kk, vv in a.items() if kk != "batch_size"}
            b = {kk: vv for kk, vv in b.items() if kk != "batch_size"}
            a = eval_as_written(a, b)       # a calibration written before a field: what it ran then
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: stored {_short(a)}, now {_short(b)}")
    return out


def _short(x, n: int = 70) -> str:
    text = json.dumps(x, sort_keys=True)
    return text if len(text) <= n else text[: n - 3] + "..."


def generation_files(out: Path) -> list[Path]:
    return sorted((out / GEN_DIR).glob("gen-*.json")) if (out / GEN_DIR).is_dir() else []


def load_generations(out: Path) -> list[dict]:
    """The finished generations in order; a gap or an unreadable file is a CalibrationError."""
    gens = []
    for i, path in enumerate(generation_files(out)):
        doc = _read_json(path)
        if not isinstance(doc, dict) or doc.get("generation") != i:
            raise CalibrationError(f"{path}: not generation {i} of this calibration (unreadable or out of order); "
                                   "remove it and the later ones to resume from generation " + str(i))
        gens.append(doc)
    return gens


# ---- the optimiser ---------------------------------------------------------------------------------------

def new_optimiser(setup: Setup, x0):
    """pycma's CMA-ES on the unit cube (its BoundTransform keeps every point inside), drawing from its own
    RandomState (pickled with it: resumes exactly); no stopping rule but the number of generations."""
    import cma

    rs = np.random.RandomState(setup.seed)
    opts = {"bounds": [0.0, 1.0], "popsize": setup.population, "verbose": -9, "randn": rs.randn,
            "seed": np.nan, "tolfun": 0.0, "tolx": 0.0, "tolfunhist": 0.0, "tolstagnation": 10**9,
            "maxiter": 10**9}
    if len(x0) == 1:   # pycma 4.5 fails to cap the step size of a 1-D problem (DiagonalDecoding of one value)
        opts["maxstd"] = np.inf
    return cma.CMAEvolutionStrategy(list(map(float, x0)), setup.sigma0, opts)


def dump_optimiser(es) -> str:
    return base64.b64encode(pickle.dumps(es)).decode("ascii")


def load_optimiser(text: str, version: str):
    import cma

    if version != cma.__version__:
        raise CalibrationError(f"the checkpoint's optimiser state was written by cma {version}; cma "
                               f"{cma.__version__} is installed (install cma=={version} to resume)")
    return pickle.loads(base64.b64decode(text))  # noqa: S301 - our own checkpoint, in the user's own folder


def _mean_unit(es) -> list[float]:
    return [min(max(float(x), 0.0), 1.0) for x in es.result.xfavorite]


# ---- the calibration -------------------------------------------------------------------------------------

def calibrate(setup: Setup, out, *, resume: bool = False, overwrite: bool = False, command=None, log=None,
              evaluator=None, progress=None) -> dict:
    """Run (or continue) a calibration into `out`; returns {"final": ..., "generations": [...], "out": out}.
    `log(line)` reports each generation; `evaluator` reuses a compiled program (tests); `progress`, a
    `ttsjax.evaluation.progress.Progress`, is restarted for each generation and called after its every decision."""
    from ttsjax.evaluation.run_folder import check_writable, lock_folder, make_folder

    out = Path(out)
    log = log or (lambda line: None)
    check_writable(out)
    held = holds_calibration(out)
    if held and not (resume or overwrite):
        raise CalibrationError(f"{out} holds a calibration; pass --resume to continue it or --overwrite to replace it")
    sim = Simulator(setup, evaluator, max_settings=max(setup.population, 3))
    doc = config_doc(setup, sim, out, command)
    if held and resume and not overwrite:
        stored = _read_json(out / "config.json")
        diff = _differences(stored, doc)
        if diff:
            raise CalibrationError(f"{out} holds another calibration ({diff[0]}); resume it with its own settings, "
                                   "or choose another --out")
    make_folder(out)
    lock = lock_folder(out)
    try:
        if overwrite and held:
            for name in RESULT_FILES:
                (out / name).unlink(missing_ok=True)
            shutil.rmtree(out / GEN_DIR, ignore_errors=True)
        _write_json(out / "config.json", doc)
        (out / GEN_DIR).mkdir(exist_ok=True)
        return _loop(setup, sim, out, log, progress)
    finally:
        lock.close()
        (out / ".ttsjax.lock").unlink(missing_ok=True)


def _loop(setup: Setup, sim: Simulator, out: Path, log, progress) -> dict:
    import cma

    from ttsjax.evaluation.run_folder import file_op

    dims = setup.dims
    gens = load_generations(out)
    start = sim.start_knobs(dims)
    if gens:
        es = load_optimiser(gens[-1]["optimiser_state"], gens[-1]["optimiser_version"])
        log(f"resuming after generation {len(gens) - 1} of {out}")
    else:
        es = new_optimiser(setup, SP.to_unit(dims, start))
    if len(gens) < setup.generations:
        for name in RESULT_FILES:     # outputs of a shorter calibration: made again at the new end
            (out / name).unlink(missing_ok=True)
    targets = setup.targets.targets
    for g in range(len(gens), setup.generations):
        t0 = time.perf_counter()
        units = [[min(max(float(v), 0.0), 1.0) for v in x] for x in es.ask()]
        knob_sets = [SP.to_knobs(dims, u) for u in units]
        on_decision = None
        if progress is not None:
            progress.restart(len(knob_sets) * len(sim.episodes), 0, f"generation {g + 1}/{setup.generations}")
            on_decision = lambda d, active, finished: progress(finished, d, active)  # noqa: E731
        metrics = sim.evaluate(knob_sets, setup.seed, on_decision=on_decision)
        fs = [objective(targets, m) for m in metrics]
        es.tell([np.asarray(u) for u in units], fs)
        order = int(np.argmin(fs))
        gen = _jsonable({
            "generation": g, "wall_s": time.perf_counter() - t0, "simulation": sim.stats,
            "population": [{"unit": u, "knobs": k, "objective": f, "metrics": _point_metrics(m, sim.names)}
                           for u, k, f, m in zip(units, knob_sets, fs, metrics)],
            "best_index": order, "objective_best": fs[order], "objective_median": float(np.median(fs)),
            "mean_unit": _mean_unit(es), "mean_knobs": SP.to_knobs(dims, _mean_unit(es)), "sigma": float(es.sigma),
            "optimiser_version": cma.__version__, "optimiser_state": dump_optimiser(es),
        })
        file_op("calibration_generation")
        _write_json(out / GEN_DIR / f"gen-{g:05d}.json", gen)
        gens.append(gen)
        log(f"generation {g + 1}/{setup.generations}: best {fs[order]:.3g}, median {np.median(fs):.3g}, "
            f"sigma {es.sigma:.3g}, {gen['wall_s']:.0f} s ({sim.stats['episode_decisions']} episode decisions)")
    final = _read_json(out / "final.json")
    if not (isinstance(final, dict) and final.get("generations") == len(gens)):
        final = final_evaluation(setup, sim, gens, start, out)
        _write_json(out / "final.json", final)
    checks = None
    if setup.checks and setup.targets.checks:
        checks = _read_json(out / "checks.json")
        if not (isinstance(checks, dict) and checks.get("generations") == len(gens)):
            checks = run_checks(setup, sim, final)
            _write_json(out / "checks.json", checks)
    from ttsjax.calibrate import report

    report.write_outputs(setup, sim, gens, final, checks, out)
    return {"out": out, "final": final, "generations": gens, "checks": checks}


def best_evaluated(gens: list[dict]) -> dict:
    """The member of all generations with the lowest objective (the first such)."""
    best = None
    for g in gens:
        for m in g["population"]:
            if best is None or m["objective"] < best["objective"]:
                best = m
    return best


def final_seed(setup: Setup) -> int:
    """The seed of the final evaluation: fresh random draws, not those the fit selected on."""
    return (setup.seed + 1) % 2**32


def final_evaluation(setup: Setup, sim: Simulator, gens: list[dict], start: dict, out: Path) -> dict:
    """The start, the best evaluated setting and the optimiser's mean, flown again on fresh random draws
    (seed + 1) in one run_many, with bootstrap intervals; the fitted setting is the one of the three with the
    lowest objective on these draws."""
    candidates = {"start": dict(start)}
    if gens:
        candidates["best_evaluated"] = dict(best_evaluated(gens)["knobs"])
        candidates["optimiser_mean"] = dict(gens[-1]["mean_knobs"])
    seed = final_seed(setup)
    names = list(candidates)
    metrics = sim.evaluate([candidates[n] for n in names], seed, bootstrap=FINAL_BOOTSTRAP)
    rows = {}
    for n, m in zip(names, metrics):
        rows[n] = {"knobs": candidates[n], "objective": objective(setup.targets.targets, m), "metrics": m}
    fitted = min(names, key=lambda n: rows[n]["objective"])   # the start too: a fit never ends worse than it
    return _jsonable({"generations": len(gens), "seed": seed, "candidates": rows, "fitted": fitted,
                      "simulation": sim.stats})


def run_checks(setup: Setup, sim: Simulator, final: dict) -> dict:
    """Each check row (another proposer; `Targets.checks`) on the fit's episodes, with the fitted detector knobs
    (its own compiled program), fresh draws (seed + 1), bootstrap intervals."""
    from ttsjax.evaluation import loop as EV
    from ttsjax.evaluation import metrics as M
    from ttsjax.evaluation import runspec
    from ttsjax.evaluation.settings import metric_names

    fitted = final["candidates"][final["fitted"]]["knobs"]
    base_file = K.read_knob_file(setup.base) if setup.base else {}
    detector = {k: v for k, v in {**base_file, **fitted}.items() if k.startswith("detector.")}
    rows = {}
    for check in setup.targets.checks:
        args = setup.run_args(proposer=check.proposer, assistant=check.assistant, par=1, ser=1,
                              surrogate_params="handset")     # the detector knobs below are the base's and fit's
        config = runspec.eval_config(args, len(sim.episodes))
        ev = EV.Evaluator(config)
        params = K.apply_knobs(runspec.eval_params(ev, args), detector)
        records = []
        t0 = time.perf_counter()
        for _c, recs, _t in ev.run_many(sim.episodes, [params], seed=final["seed"]):
            records += recs
        names = tuple(n for n in dict.fromkeys([t.metric for t in check.targets] + list(DIAGNOSTICS))
                      if n in metric_names(config))
        m = M.compute_metrics(records, names, by=("split",), bootstrap=FINAL_BOOTSTRAP, seed=final["seed"])
        rows[check.name] = {"label": check.label, "proposer": check.proposer, "assistant": check.assistant,
                            "detector_knobs": detector, "wall_s": time.perf_counter() - t0,
                            "metrics": {s: m.get(s, {}) for s in sim.splits}}
    return _jsonable({"generations": final["generations"], "seed": final["seed"], "rows": rows})
