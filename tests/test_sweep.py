"""`ttsjax sweep`: grid files (TOML = YAML), validation before anything runs, groups, one results folder per
configuration equal to a plain run of it alone, interruption and resume, the CLI."""

import csv
import json
import shutil

import jax.numpy as jnp
import pytest

from ttsjax import cli
from ttsjax import sweep as S
from ttsjax.evaluation import knobs as K
from ttsjax.evaluation import loop as EV
from ttsjax.evaluation import protocol
from ttsjax.evaluation import results as R
from ttsjax.world import episodes


def protocol_params(ev, par, ser, name=protocol.DEFAULT_PROTOCOL):
    """What `ttsjax run` flies without knob options: the built-in parameters with its protocol's knob set over
    them (`protocol.default_knobs`; the baseline's fit to the paper's single pass)."""
    return K.apply_knobs(ev.default_params(par, ser), protocol.default_knobs(name))


FIXED = """[fixed]
split = "ci_ts"
episodes = 4
engine = "rigid"
resolution = 8
max_decisions = 12
decision_time = 3.0
batch_size = 4
ser = 2
"""
# Two groups: g0 = paper safety, Par 1 and 2 (one compiled program, configurations on a batch axis);
# g1 = corridor safety (static: its own program). Shapes match tests/test_evaluate.py's CONFIG.
GRID = FIXED + """
[grid]
par = [1, 2]

[[include]]
par = 2
safety = "corridor"
alpha = 5.0
"""


def write(tmp_path, text, name="grid.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def evaluators():
    return {}


@pytest.fixture(scope="module")
def full(tmp_path_factory, evaluators):
    """The uninterrupted sweep."""
    d = tmp_path_factory.mktemp("sweep")
    grid = write(d, GRID)
    return grid, S.run_sweep(grid, d / "out", evaluators=evaluators)


# ---- (a) grid files --------------------------------------------------------------------------------------

def test_toml_and_yaml_expand_identically(tmp_path):
    toml = write(tmp_path, """name = "ab"
[fixed]
split = "ci"
engine = "rigid"
surrogate.p_correct = 0.3
[grid]
par = [1, 3]
safety = ["paper", "corridor"]
weights = [[0.5, 0.3, 0.2], [0.2, 0.3, 0.5]]
[[include]]
par = 6
ser = 1
no_safety_notice = true
""")
    yaml = write(tmp_path, """name: ab
fixed:
  split: ci
  engine: rigid
  surrogate.p_correct: 0.3
grid:
  par: [1, 3]
  safety: [paper, corridor]
  weights:
    - [0.5, 0.3, 0.2]
    - [0.2, 0.3, 0.5]
include:
  - {par: 6, ser: 1, no_safety_notice: true}
""", "grid.yaml")
    a, b = S.load_sweep(toml), S.load_sweep(yaml)
    assert [(c.name, c.settings) for c in a.configs] == [(c.name, c.settings) for c in b.configs]
    assert len(a.configs) == 9 and a.varied_keys == ["par", "safety", "weights", "ser", "no_safety_notice"]
    assert a.configs[0].name == "c000_par1_safety-paper_weights-0.5-0.3-0.2_ser2_no_safety_notice-false"
    assert a.configs[0].settings["surrogate.p_correct"] == 0.3
    assert a.configs[0].settings["split"] == "ci_ts,ci_uo,ci_um"
    groups = S.make_groups(a.configs)
    # static settings (safety, the safety notice) split groups; par and weights are a batch axis
    assert [len(g.configs) for g in groups] == [4, 4, 1]
    assert [(g.config.p_max, g.config.s_max) for g in groups] == [(3, 2), (3, 2), (6, 1)]


def test_every_run_option_has_a_class():
    opts = S.run_options()
    assert not [k for k, o in opts.items() if o.role == "unclassified"]
    assert {"par", "ser", "weights", "reflection", "split", "seed", "vlm", "model"} <= set(opts)
    assert not set(S.SWEEP_LEVEL) & set(opts)


# ---- (b) invalid grids -----------------------------------------------------------------------------------

INVALID = [
    ("[fixed]\nparr = 3\n", "unknown key 'parr'; did you mean par?"),
    ("[fixed]\nsurrogate.p_corect = 0.3\n", "did you mean surrogate.p_correct?"),
    ("[fixed]\nout = 'x'\n", "option of the sweep itself"),
    ("[gird]\npar = [1]\n", "unknown top-level key 'gird'; did you mean grid?"),
    ("[grid]\npar = [1, '2']\n", "grid.par[1]: expected an integer >= 1, got '2'"),
    ("[grid]\npar = 3\n", "grid.par: a grid key takes a list of values"),
    ("[fixed]\nno_safety_notice = 1\n", "expected true or false"),
    ("[grid]\npar = []\n", "grid.par: the list of values is empty"),
    ("[grid]\npar = [1, 0]\n", "par must be an integer >= 1, got 0"),
    ("[fixed]\nser = 0\n", "ser must be an integer >= 1, got 0"),
    ("[fixed]\nweights = [0.5, 0.5]\n", "weights must be 3 numbers"),
    ("[fixed]\nweights = [0.5, -0.1, 0.2]\n", "weights must be finite and non-negative"),
    ("[fixed]\nweights = [0.5, nan, 0.2]\n", "weights must be finite and non-negative"),
    ("[grid]\nweights = [0.5, 0.3, 0.2]\n", "a grid key takes a list of weight triples"),
    ("[fixed]\nsplit = 'nope'\n", "unknown split 'nope'"),
    ("[grid]\nsafety = ['paper', 'sideways']\n", "grid.safety[1]: unknown safety mode 'sideways'"),
    ("[fixed]\ngoal_mode = 'psychic'\n", "unknown goal_mode 'psychic'"),
    ("[fixed]\nengine = 'warp'\n", "unknown flight engine 'warp'"),
    ("[fixed]\nproposer = 'oracle'\n", "unknown proposer 'oracle'"),
    ("[fixed]\nresolution = 300\n", "resolution must be in 1..256"),
    ("[fixed]\nroi = 1.5\n", "roi must be in (0, 1]"),
    ("[fixed]\nreflection = 'maybe'\n", "reflection must be one of ['helps', 'neutral', 'noop']"),
    ("[fixed]\nproposer = 'straight'\nreflection = 'neutral'\n", "needs proposer='surrogate'"),
    ("[fixed]\np_max = 2\n[grid]\npar = [1, 3]\n", "par=3 exceeds p_max=2"),
    ("[fixed]\ntemperature = 0.1\n", "configure a real VLM"),
    ("[fixed]\nvlm = 'openai'\n", "vlm='openai' needs model"),
    ("[fixed]\npar = 1\n[grid]\npar = [1, 2]\n", "par is in both [fixed] and [grid]"),
    ("[grid]\npar = [1, 2, 1]\n", "grid.par: repeated values 1"),
    ("[grid]\npar = [1, 2]\n[[include]]\npar = 2\n", "configuration 2 (include[0]) duplicates configuration 1"),
    ("name = 'a b'\n", "name must be"),
    ("[fixed]\npar = 3\npar = 4\n", "cannot parse as TOML"),
    ("[fixed\n", "cannot parse as TOML"),
    # detector.<field>: the DetectorParams knobs, ranges from their metadata (as `--detector-param`)
    ("[fixed]\ndetector.px50 = -1.0\n", "fixed.detector.px50: detector.px50 must be positive, got -1.0"),
    ("[grid]\ndetector.max_box_w = [0.5, 1.5]\n",
     "grid.detector.max_box_w[1]: detector.max_box_w must be in (0, 1], got 1.5"),
    ("[fixed]\ndetector.vis_power = nan\n", "fixed.detector.vis_power: expected a finite number, got nan"),
    ("[fixed]\ndetector.px50 = 'big'\n", "fixed.detector.px50: expected a finite number, got 'big' (a string)"),
    ("[fixed]\ndetector.px_scal = 0.4\n", "unknown key 'detector.px_scal'; did you mean detector.px_scale?"),
    ("[fixed]\ndetector.xyz = 1.0\n", "unknown key 'detector.xyz'; DetectorParams fields: px50, px_scale, "),
    ("[fixed]\ndetector.detect_prob = 0.5\n", "unknown key 'detector.detect_prob'; did you mean detect_prob?"),
    ("[fixed]\nprotocol = 'legacy'\n[grid]\ndetector.px50 = [8.0, 32.0]\n",
     "detector.px50: knobs of the baseline stop detector; they need detector='baseline'"),
]


@pytest.mark.parametrize("text,message", INVALID, ids=[m for _, m in INVALID])
def test_an_invalid_grid_is_rejected_with_the_reason_and_nothing_runs(tmp_path, monkeypatch, text, message):
    monkeypatch.setattr(EV.Evaluator, "run_many", lambda *a, **k: pytest.fail("an invalid grid ran"))
    grid = write(tmp_path, text)
    with pytest.raises(S.GridError) as err:
        S.run_sweep(grid, tmp_path / "out")
    assert message in str(err.value) and str(grid) in str(err.value)
    assert not (tmp_path / "out").exists()


def test_every_problem_is_listed_at_once_and_yaml_errors_name_the_file(tmp_path):
    grid = write(tmp_path, "[fixed]\nparr = 3\nengine = 'warp'\n[grid]\nsafety = ['sideways']\npar = [0]\n")
    with pytest.raises(S.GridError) as err:
        S.load_sweep(grid)
    assert len(err.value.problems) == 4
    bad = write(tmp_path, "grid: {par: [1, 2]\n", "bad.yaml")
    with pytest.raises(S.GridError, match="bad.yaml: invalid grid: cannot parse as YAML"):
        S.load_sweep(bad)
    with pytest.raises(S.GridError, match="use .toml, .yaml or .yml"):
        S.load_sweep(write(tmp_path, "", "grid.json"))
    with pytest.raises(S.GridError, match="expected a number"):   # YAML reads 1e-3 as text: say so
        S.load_sweep(write(tmp_path, "fixed: {alpha: 1e-3}\n", "e.yaml"))


# ---- (c) outputs equal plain runs --------------------------------------------------------------------------

def test_per_configuration_folders_equal_plain_runs_and_the_summary(full):
    grid, result = full
    out = result["out"]
    sweep = result["sweep"]
    names = [c.name for c in sweep.configs]
    assert names == ["c000_par1_safety-paper_alpha10", "c001_par2_safety-paper_alpha10",
                     "c002_par2_safety-corridor_alpha5"]
    assert [g["configurations"] for g in result["groups"]] == [names[:2], names[2:]]   # 2 groups, 2 calls
    eps = episodes.load_split("ci_ts")[:4]
    refs = {}
    for c in sweep.configs:
        cfg = EV.EvalConfig(p_max=2, s_max=2, safety=c.settings["safety"], engine="rigid", resolution=8,
                            max_decisions=12, decision_time=3.0, batch_size=4)
        ev = refs.setdefault(cfg, EV.Evaluator(cfg))
        params = protocol_params(ev, c.settings["par"], 2)
        params = params.replace(score=params.score.replace(alpha=jnp.float32(c.settings["alpha"])))
        _, ref, _ = EV.evaluate(eps, cfg, params, evaluator=ev)
        got = json.loads((out / c.name / "metrics.json").read_text())
        assert set(got) == set(ref)
        for group, values in ref.items():   # intervals too: the bootstrap does not depend on the write order
            for key, v in values.items():
                assert got[group][key] == pytest.approx(v, abs=1e-9), (c.name, group, key)
        stored = json.loads((out / c.name / "config.json").read_text())
        assert stored["par"] == c.settings["par"] and stored["eval"]["safety"] == c.settings["safety"]
        assert stored["settings"] == c.settings and stored["command"] == "ttsjax sweep"
    assert result["metrics"][names[0]] != result["metrics"][names[1]]
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [r["configuration"] for r in rows] == names
    m = result["metrics"][names[2]]["ci_ts"]
    assert float(rows[2]["ci_ts_SR"]) == pytest.approx(m["SR"]) and float(rows[2]["ci_ts_NE"]) == pytest.approx(m["NE"])
    assert float(rows[2]["ci_ts_SR_hi"]) == pytest.approx(m["SR_ci"][1]) and rows[2]["ci_ts_n"] == "4"
    assert rows[2]["safety"] == "corridor" and rows[2]["alpha"] == "5"
    md = (out / "summary.md").read_text()
    assert "| configuration | par | safety | alpha | SR % [95 % CI] | OSR % | NE m |" in md
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["grid_text"] == grid.read_text() and meta["complete"]
    assert [g["id"] for g in meta["groups"]] == ["g0", "g1"] and meta["groups"][0]["p_max"] == 2
    assert all(g["wall_s"] > 0 for g in meta["sessions"][-1]["groups"])
    from ttsjax.evaluation import rescore

    assert rescore.rescore(out / names[1])["changed"] == 0      # an ordinary results folder


# ---- (d) interruption and resume ---------------------------------------------------------------------------

def test_an_interrupted_sweep_resumes_without_redoing_finished_work(tmp_path, monkeypatch, full, evaluators):
    grid, uninterrupted = full
    out = tmp_path / "out"
    append = R.RunWriter.append
    seen = {"c001": 0, "written": 0}

    def interrupting_append(self, records, table):
        if self.out_dir.name.startswith("c001"):
            seen["c001"] += 1
            if seen["c001"] == 2:   # c000 finished, c001 has written its first part, g1 has not started
                raise KeyboardInterrupt
            seen["written"] += len(records)   # the episodes that ended at c001's first ending decision
        return append(self, records, table)

    monkeypatch.setattr(R.RunWriter, "append", interrupting_append)
    with pytest.raises(KeyboardInterrupt):
        S.run_sweep(grid, out, evaluators=evaluators, flush_every=1)
    monkeypatch.setattr(R.RunWriter, "append", append)
    assert not json.loads((out / "sweep.json").read_text())["complete"]
    names = ["c000_par1_safety-paper_alpha10", "c001_par2_safety-paper_alpha10"]
    k = seen["written"]
    assert 1 <= k < 4 and [len(S.done_ids(out / c)) for c in names] == [4, k]
    assert not (out / "c002_par2_safety-corridor_alpha5").exists()
    queued = []
    run_many = EV.Evaluator.run_many

    def counting(self, episodes, params, items, *a, **kw):
        queued.append((len(params), len(items), len(kw.get("pad_episodes") or [])))
        return run_many(self, episodes, params, items, *a, **kw)

    monkeypatch.setattr(EV.Evaluator, "run_many", counting)
    plan = S.describe(S.plan(S.load_sweep(grid), out))
    assert [line.split()[-1] for line in plan.splitlines()[2:5]] == ["done", str(k), "new"]   # "partial k"
    resumed = S.run_sweep(grid, out, evaluators=evaluators)
    # g0 (2 configurations on the batch axis) queues only c001's 4 - k missing episodes, padded to the 4 the
    # uninterrupted group had (pad_episodes: its shapes, its compiled program); g1, not resumed, its 4 as they are
    assert queued == [(2, 4 - k, 4), (1, 4, 0)]
    assert resumed["metrics"] == uninterrupted["metrics"]
    assert (out / "summary.csv").read_text() == (uninterrupted["out"] / "summary.csv").read_text()
    assert S.run_sweep(grid, out, evaluators=evaluators)["groups"] == [] and len(queued) == 2


def test_a_changed_grid_is_refused_a_reordered_or_extended_one_resumes(tmp_path, full, evaluators):
    grid, result = full
    out = tmp_path / "out"
    shutil.copytree(result["out"], out)
    changed = write(tmp_path, GRID.replace("alpha = 5.0", "alpha = 6.0"))
    with pytest.raises(S.SweepMismatchError, match=r"c002_par2_safety-corridor_alpha5 \(par=2, safety=corridor, "
                       r"alpha=5\) is no longer in the grid\n.*--overwrite"):
        S.plan(S.load_sweep(changed), out)
    # the same configurations in another order, plus a new one with a new varied key (seed: a group of its
    # own, g1's compiled program): every name changes, the finished results move with their settings
    extended = write(tmp_path, GRID.replace("par = [1, 2]", "par = [2, 1]") +
                     "\n[[include]]\npar = 2\nsafety = 'corridor'\nseed = 1\n", "x.toml")
    plan = S.plan(S.load_sweep(extended), out)
    assert [(c.name, c.status) for c in plan.configs] == [
        ("c000_par2_safety-paper_alpha10_seed0", "done"), ("c001_par1_safety-paper_alpha10_seed0", "done"),
        ("c002_par2_safety-corridor_alpha5_seed0", "done"), ("c003_par2_safety-corridor_alpha10_seed1", "new")]
    assert plan.renames["c000_par1_safety-paper_alpha10"] == "c001_par1_safety-paper_alpha10_seed0"
    run = S.run_sweep(extended, out, evaluators=evaluators)
    assert [g["configurations"] for g in run["groups"]] == [["c003_par2_safety-corridor_alpha10_seed1"]]
    assert run["metrics"]["c001_par1_safety-paper_alpha10_seed0"] == result["metrics"]["c000_par1_safety-paper_alpha10"]
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == [c.name for c in plan.configs]
    plan = S.plan(S.load_sweep(changed), out, overwrite=True)
    assert [c.status for c in plan.configs] == ["new"] * 3


# ---- (e) the CLI -------------------------------------------------------------------------------------------

def test_the_cli_runs_resumes_and_dry_runs(tmp_path, capsys, monkeypatch, full):
    grid, result = full
    dry = tmp_path / "dry"
    monkeypatch.setattr(EV.Evaluator, "run_many", lambda *a, **k: pytest.fail("--dry-run ran"))
    assert cli.main(["sweep", str(grid), "--out", str(dry), "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert "3 configurations in 2 groups" in printed and "c002_par2_safety-corridor_alpha5" in printed
    assert "g0: safety=paper, p_max=2, s_max=2, batch 4" in printed and not dry.exists()
    bad = write(tmp_path, "[grid]\npar = [0]\n", "bad.toml")
    assert cli.main(["sweep", str(bad), "--out", str(dry)]) == 2
    err = capsys.readouterr().err
    assert "par must be an integer >= 1, got 0" in err and "Traceback" not in err and not dry.exists()
    monkeypatch.undo()
    out = tmp_path / "out"
    shutil.copytree(result["out"], out)
    shutil.rmtree(out / "c002_par2_safety-corridor_alpha5")       # one configuration left to run
    assert cli.main(["sweep", str(grid), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "| c002_par2_safety-corridor_alpha5 | 2 | corridor | 5 |" in printed
    assert "4 episodes evaluated" in printed
    assert (out / "summary.csv").read_text() == (result["out"] / "summary.csv").read_text()
    changed = write(tmp_path, GRID.replace("par = [1, 2]", "par = [1, 3]"), "changed.toml")
    assert cli.main(["sweep", str(changed), "--out", str(out), "--quiet"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert json.loads((out / "sweep.json").read_text())["complete"]


DETECTOR_ERRORS = [
    ("[grid]\ndetector.px50 = [16.0, 0.0]\n", "grid.detector.px50[1]: detector.px50 must be positive, got 0.0"),
    ("[fixed]\ndetector.max_box_h = 2.0\n", "fixed.detector.max_box_h: detector.max_box_h must be in (0, 1], got 2.0"),
    ("[fixed]\ndetector.sim_power = nan\n", "fixed.detector.sim_power: expected a finite number, got nan (a number)"),
    ("[fixed]\ndetector.sim_power = true\n",
     "fixed.detector.sim_power: expected a finite number, got True (a boolean)"),
    ("[fixed]\ndetector.xyz = 1.0\n", "fixed: unknown key 'detector.xyz'; DetectorParams fields: px50, px_scale, "
     "vis_power, sim_power, resolution, max_box_w, max_box_h"),
]


@pytest.mark.parametrize("text,message", DETECTOR_ERRORS, ids=[m.split(":")[-1] for _, m in DETECTOR_ERRORS])
def test_a_bad_detector_key_is_one_error_line_and_nothing_is_written(tmp_path, capsys, monkeypatch, text, message):
    monkeypatch.setattr(EV.Evaluator, "run_many", lambda *a, **k: pytest.fail("an invalid grid ran"))
    grid = write(tmp_path, FIXED + text if text.startswith("[grid]") else text)
    assert cli.main(["sweep", str(grid), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    captured = capsys.readouterr()
    assert captured.err == f"ttsjax: error: {grid}: invalid grid: {message}\n" and not captured.out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid.toml"]


def test_a_folder_that_is_not_a_sweep_is_refused_before_anything_is_written(tmp_path, capsys):
    grid = write(tmp_path, GRID)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    (tmp_path / "a_file").write_text("x")
    for out, message in ((mine, "notes.txt is not a sweep's"), (tmp_path / "a_file", "a_file is a file"),
                         ("/proc/ttsjax-test", "cannot write in /proc")):
        for flags in ([], ["--overwrite"]):
            assert cli.main(["sweep", str(grid), "--out", str(out), "--quiet", *flags]) == 2
            err = capsys.readouterr().err
            assert err.startswith("ttsjax: error: ") and message in err and "Traceback" not in err
    assert [p.name for p in mine.iterdir()] == ["notes.txt"] and (mine / "notes.txt").read_text() == "mine"


def test_a_configuration_folder_holding_other_files_is_refused(tmp_path, full):
    grid, result = full
    out = tmp_path / "out"
    shutil.copytree(result["out"], out)
    folder = out / "c002_par2_safety-corridor_alpha5"
    shutil.rmtree(folder)
    folder.mkdir()
    (folder / "decisions.parquet").write_text("stray")
    with pytest.raises(S.SweepMismatchError, match="decisions.parquet is not a run's file"):
        S.plan(S.load_sweep(grid), out)


@pytest.mark.parametrize("varied, name", [
    ({"surrogate.anchor": 1e6}, "c003_anchor1e06"), ({"detector.px50": 1e-6}, "c003_px501e-06"),
    ({"alpha": 2.5, "safety": "corridor"}, "c003_alpha2.5_safety-corridor")])
def test_configuration_folder_names_keep_the_sign_of_an_exponent(varied, name):
    assert S.config_name(3, varied) == name     # "1e+06" once became "1e-06" through the sanitising


def test_a_closed_standard_output_ends_the_command_quietly(tmp_path):
    """`ttsjax sweep GRID --dry-run | head`: the reader goes away before the plan is printed; no traceback."""
    import subprocess
    import sys
    from pathlib import Path
    grid = Path(__file__).resolve().parents[1] / "experiments" / "grids" / "example.toml"
    p = subprocess.Popen([sys.executable, "-m", "ttsjax.cli", "sweep", str(grid), "--dry-run", "--out",
                          str(tmp_path / "out")], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()                                   # before the child has imported anything
    err = p.stderr.read().decode()
    assert p.wait() == 1 and "Traceback" not in err and "BrokenPipe" not in err, err
