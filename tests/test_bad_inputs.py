"""Bad input, table by table: every row is a command line (or a file in tmp_path plus a command line) that must
exit 2 with one `ttsjax: error: ...` line naming what is wrong, no traceback, and nothing written.

The CLI runs in-process (`ttsjax.cli.main`); map and episode files reach it as a user's would, through
`--episodes FILE` and `--maps DIR_OR_FILE`.
"""

import copy
import json
import math

import pytest

from ttsjax import cli
from ttsjax import sweep as S
from ttsjax.world import episodes as E
from ttsjax.world import maps


def refused(capsys, argv, fragment: str) -> str:
    """Run the CLI; assert the one-line user error containing `fragment`, exit 2, no traceback."""
    try:
        rc = cli.main(argv)
    except SystemExit as e:          # argparse's usage errors exit from parse_args
        rc = e.code
    captured = capsys.readouterr()
    err = captured.err
    assert rc == 2, (argv, rc, err)
    assert "Traceback" not in err + captured.out, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("ttsjax: error: "), err
    assert fragment in last, (fragment, last)
    return last


# ---- ttsjax run ---------------------------------------------------------------------------------------

RUN = [
    (["--max-speed", "nan"], "--max-speed must be finite, got nan"),
    (["--max-speed", "inf"], "--max-speed must be finite, got inf"),
    (["--max-speed=-1"], "--max-speed must be positive, got -1.0"),
    (["--max-speed", "0"], "--max-speed must be positive, got 0.0"),
    (["--decision-time", "nan"], "--decision-time must be finite, got nan"),
    (["--decision-time", "1e9"], "--decision-time must be in (0, 60], got 1000000000.0"),
    (["--decision-time", "0"], "--decision-time must be in (0, 60], got 0.0"),
    (["--seed", str(2**64)], f"--seed must be in [0, 4294967295], got {2**64}"),
    (["--seed", str(2**32)], f"--seed must be in [0, 4294967295], got {2**32}"),
    (["--seed=-1"], "--seed must be in [0, 4294967295], got -1"),
    (["--seed", "x"], "run: argument --seed: invalid int value: 'x'"),
    (["--weights", "nan,0.3,0.2"], "--weights must be finite and non-negative, got [nan, 0.3, 0.2]"),
    (["--weights", "inf,0,0"], "--weights must be finite and non-negative, got [inf, 0.0, 0.0]"),
    (["--weights=-1,0.3,0.2"], "--weights must be finite and non-negative, got [-1.0, 0.3, 0.2]"),
    (["--weights", "1,2"], "--weights must be 3 comma-separated numbers, got '1,2'"),
    (["--alpha", "nan"], "--alpha must be finite, got nan"),
    (["--alpha", "inf"], "--alpha must be finite, got inf"),
    (["--alpha", "0"], "--alpha must be positive, got 0.0"),
    (["--roi", "nan"], "--roi must be finite, got nan"),
    (["--roi", "0"], "--roi must be in (0, 1], got 0.0"),
    (["--roi", "1.5"], "--roi must be in (0, 1], got 1.5"),
    (["--false-stop-prob", "2"], "--false-stop-prob must be in [0, 1], got 2.0"),
    (["--split", "nope"], "unknown split 'nope'"),
    (["--split", ","], "--split is empty"),
    (["--par", "0"], "run: argument --par: expected a positive integer, got 0"),
    (["--ser", "abc"], "run: argument --ser: expected a positive integer, got 'abc'"),
    (["--episodes", "0"], "run: argument --episodes: expected a positive integer, got 0"),
    (["--safety", "bogus"], "unknown safety mode 'bogus'"),
    (["--goal-mode", "bogus"], "unknown goal_mode 'bogus'"),
    (["--assistant", "L9"], "unknown assistant level 'L9'"),
    (["--engine", "warp"], "unknown flight engine 'warp'"),
    (["--depth-backend", "gl"], "unknown depth backend 'gl'"),
    (["--resolution", "300"], "resolution must be in 1..256, got 300"),
    (["--proposer", "nope"], "unknown proposer 'nope'"),
    (["--reflection", "bogus"], "run: argument --reflection: invalid choice: 'bogus'"),
    (["--no-such-flag"], "unrecognized arguments: --no-such-flag"),
    (["--vlm", "openai", "--model", "m", "--timeout=-1"], "--timeout must be positive, got -1.0"),
    (["--vlm", "openai", "--model", "m", "--timeout", "nan"], "--timeout must be finite, got nan"),
    (["--vlm", "openai", "--model", "m", "--temperature", "5"], "--temperature must be in [0, 2], got 5.0"),
    (["--vlm", "openai", "--model", "m", "--max-retries=-1"], "--max-retries must be >= 0, got -1"),
    (["--max-concurrency", "0"], "run: argument --max-concurrency: expected a positive integer, got 0"),
    (["--max-tokens", "0"], "run: argument --max-tokens: expected a positive integer, got 0"),
    (["--image-size", "0"], "run: argument --image-size: expected a positive integer, got 0"),
    (["--vlm", "openai", "--model", "m", "--safety", "geometric"], "--vlm cannot be combined with --safety"),
    (["--vlm", "openai", "--model", "m", "--base-url", "http://127.0.0.1:9/v1", "--base-url", "http://127.0.0.1:9"],
     "--base-url http://127.0.0.1:9 is given twice (the same server)"),
    (["--vlm", "openai", "--model", "m", "--base-url", "ftp://x"], "--base-url: base_url must be http(s)://"),
    (["--devices", "999"], "--devices 999: "),        # more than the cores (or, in-process, the devices) present
    (["--devices", "0"], "--devices: expected a positive integer or 'all', got '0'"),
    (["--devices", "two"], "--devices: expected a positive integer or 'all', got 'two'"),
    (["--platform", "gpu"], "--platform gpu"),          # the tests' JAX is on the CPU (no GPU either way)
    (["--platform", "tpu"], "run: argument --platform: invalid choice: 'tpu'"),
]


@pytest.mark.parametrize("flags, fragment", RUN, ids=[" ".join(f) for f, _ in RUN])
def test_run_refuses(tmp_path, capsys, flags, fragment):
    out = tmp_path / "run"
    refused(capsys, ["run", *flags, "--episodes", "1", "--out", str(out), "--quiet"]
            if "--episodes" not in flags else ["run", *flags, "--out", str(out)], fragment)
    assert not out.exists()


# ---- run and sweep from one table (the same check, the option named as a flag or as a grid key) --------

SHARED = [
    # key, command-line text, TOML literal, problem (after the name)
    ("weights", "nan,0.3,0.2", "[nan, 0.3, 0.2]", "must be finite and non-negative, got [nan, 0.3, 0.2]"),
    ("weights", "inf,0,0", "[inf, 0, 0]", "must be finite and non-negative, got [inf, 0"),
    ("weights", "-1,0.3,0.2", "[-1, 0.3, 0.2]", "must be finite and non-negative, got [-1"),
    ("alpha", "nan", "nan", "must be finite, got nan"),
    ("alpha", "inf", "inf", "must be finite, got inf"),
    ("alpha", "-1", "-1.0", "must be positive, got -1.0"),
    ("max_speed", "inf", "inf", "must be finite, got inf"),
    ("max_speed", "nan", "nan", "must be finite, got nan"),
    ("decision_time", "1e9", "1e9", "must be in (0, 60], got 1000000000.0"),
    ("roi", "nan", "nan", "must be finite, got nan"),
    ("false_stop_prob", "1.5", "1.5", "must be in [0, 1], got 1.5"),
    ("seed", str(2**32), str(2**32), f"must be in [0, 4294967295], got {2**32}"),
    ("seed", "-1", "-1", "must be in [0, 4294967295], got -1"),
    ("timeout", "-1", "-1.0", "must be positive, got -1.0"),
    ("temperature", "5", "5.0", "must be in [0, 2], got 5.0"),
]


@pytest.mark.parametrize("key, text, literal, problem", SHARED, ids=[f"{k}={t}" for k, t, _, _ in SHARED])
def test_run_and_sweep_refuse_the_same_values_with_the_same_message(tmp_path, capsys, key, text, literal,
                                                                    problem):
    flag = "--" + key.replace("_", "-")
    host = ["--vlm", "openai", "--model", "m"] if key in ("timeout", "temperature") else []
    out = tmp_path / "run"
    refused(capsys, ["run", f"{flag}={text}", *host, "--episodes", "1", "--out", str(out), "--quiet"],
            f"{flag} {problem}")
    assert not out.exists()
    grid = tmp_path / "grid.toml"
    extra = "vlm = 'openai'\nmodel = 'm'\n" if host else ""
    grid.write_text(f"[fixed]\n{extra}{key} = {literal}\n")
    sweep_out = tmp_path / "sweep"
    refused(capsys, ["sweep", str(grid), "--out", str(sweep_out)], f"fixed.{key}: {key} {problem}")
    assert not sweep_out.exists()


# ---- ttsjax sweep: grid files ---------------------------------------------------------------------------

def big_grid() -> str:
    ten = lambda xs: "[" + ", ".join(xs) + "]"  # noqa: E731
    keys = {"seed": [str(i) for i in range(10)], "par": [str(i) for i in range(1, 11)],
            "ser": [str(i) for i in range(1, 11)], "alpha": [f"{i + 1}.0" for i in range(10)],
            "max_speed": [f"{i + 1}.0" for i in range(10)], "roi": [f"{(i + 1) / 10}" for i in range(10)]}
    return "[grid]\n" + "".join(f"{k} = {ten(v)}\n" for k, v in keys.items())


GRIDS = [
    ("g.toml", "[fixed]\nsurrogate.p_correct = 5\n", "fixed.surrogate.p_correct: surrogate.p_correct must be in "
                                                      "[0, 1], got 5.0"),
    ("g.toml", "[grid]\nsurrogate.step_median = [0.0, 8.0]\n", "surrogate.step_median must be positive, got 0.0"),
    ("g.toml", "[fixed]\nsurrogate.visibility_range = -40.0\n", "surrogate.visibility_range must be positive"),
    ("g.yaml", "fixed:\n  par: 3\n  par: 4\n", "found duplicate key 'par'"),
    ("g.yaml", "grid:\n  alpha: [1.0]\ngrid:\n  alpha: [2.0]\n", "found duplicate key 'grid'"),
    ("g.toml", "[fixed]\npar = 3\npar = 4\n", "cannot parse as TOML"),
    ("g.toml", "[fixed]\nparr = 3\n", "unknown key 'parr'; did you mean par?"),
    ("g.toml", "[grid]\npar = [0, 3]\n", "grid.par[0]: par must be an integer >= 1, got 0"),
    ("g.toml", "[fixed]\nalpha = -1\n", "fixed.alpha: alpha must be positive, got -1.0"),
    ("g.toml", "[fixed]\nseed = 4294967296\n", "fixed.seed: seed must be in [0, 4294967295]"),
    ("g.toml", "[fixed]\ndecision_time = 1e9\n", "fixed.decision_time: decision_time must be in (0, 60]"),
    ("g.toml", "[fixed]\nsplit = 'nope'\n", "unknown split 'nope'"),
    ("g.toml", big_grid(), "the grid expands to 1,000,000 configurations"),
    ("g.json", "{}", "unknown grid file type '.json'"),
    ("g.yaml", "- 1\n- 2\n", "the top level must be a table of keys"),
]


@pytest.mark.parametrize("name, text, fragment", GRIDS, ids=[f"{i}:{g[2][:30]}" for i, g in enumerate(GRIDS)])
def test_sweep_refuses(tmp_path, capsys, name, text, fragment):
    grid = tmp_path / name
    grid.write_text(text)
    out = tmp_path / "sweep"
    for flags in ([], ["--dry-run"]):
        refused(capsys, ["sweep", str(grid), "--out", str(out), *flags], fragment)
    assert not out.exists()


def test_the_size_limit_is_counted_before_expanding_and_can_be_raised(tmp_path, capsys, monkeypatch):
    grid = tmp_path / "g.toml"
    grid.write_text("[grid]\npar = [1, 2, 3]\nser = [1, 2]\n[[include]]\npar = 4\n")
    monkeypatch.setattr(S.spec.itertools, "product", lambda *a: pytest.fail("expanded an oversized grid"))
    refused(capsys, ["sweep", str(grid), "--dry-run", "--max-configurations", "6"],
            "expands to 7 configurations (3 par x 2 ser + 1 included), more than the 6 allowed")
    refused(capsys, ["sweep", str(grid), "--max-configurations", "0"], "expected a positive integer, got 0")
    monkeypatch.undo()
    assert cli.main(["sweep", str(grid), "--dry-run", "--max-configurations", "7"]) == 0
    assert "7" in capsys.readouterr().out


def test_one_problem_does_not_hide_another_with_the_same_message(tmp_path):
    """Six problems, six lines: the include's `alpha = -1` was dropped because the grid's had the same text."""
    grid = tmp_path / "g.toml"
    grid.write_text("[grid]\nalpha = [-1.0, 10.0]\npar = [0, 3]\nroi = [0.0, 0.5]\n"
                    "[[include]]\nalpha = -1.0\n[[include]]\nmax_speed = -2.0\nsafety = 'bogus'\n")
    with pytest.raises(S.GridError) as e:
        S.load_sweep(grid)
    assert len(e.value.problems) == 6, e.value.problems
    assert "include[0].alpha: alpha must be positive, got -1.0" in e.value.problems


# ---- ttsjax rescore and ttsjax scene ------------------------------------------------------------------

def test_rescore_and_scene_refuse(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{not json")
    out = tmp_path / "out.json"
    rows = [
        (["rescore", str(tmp_path / "missing")], "No such file or directory"),
        (["rescore", str(run)], "Expecting property name"),
        (["rescore", str(run), "--alpha", "nan"], "--alpha must be finite, got nan"),
        (["rescore", str(run), "--roi", "0"], "--roi must be in (0, 1], got 0.0"),
        (["rescore", str(run), "--weights", "nan,0,0"], "--weights must be finite and non-negative"),
        (["rescore", str(run), "--safety", "bogus"], "unknown safety mode 'bogus'"),
        (["rescore", str(run), "--goal-mode", "estimate"], "--goal-mode must be oracle or bearing"),
        (["scene", "list", "nope"], "unknown split 'nope'"),
        (["scene", "show", "ts/999999", "--out", str(out)], "episode index 999999 is out of range"),
        (["scene", "show", "ts", "--out", str(out)], "expected <split>/<index>"),
        (["scene", "export", "ci_ts/abc", "--out", str(out)], "'abc' is neither an index"),
        (["scene", "show", "ts/0", "--out", str(out), "--resolution", "0"], "resolution must be in 1..1024"),
        (["scene", "show", "ts/0"], "scene show: the following arguments are required: --out"),
    ]
    for argv, fragment in rows:
        refused(capsys, [*argv, "--out", str(out)] if argv[0] == "rescore" else argv, fragment)
        assert not out.exists()


# ---- map and episode files ----------------------------------------------------------------------------

@pytest.fixture
def world(tmp_path):
    """(write_map, write_episodes, flags): a bad map of your own (a copy of ci_ts's first episode's map, named
    `my_town`) with that episode on it, or a bad episode file, and the flags that read them."""
    episode = E.load_split("ci_ts")[0]
    real_map = json.loads((maps.MAPS_DIR / maps.map_info(episode.scene)["file"]).read_text())
    real_map["name"] = "my_town"
    maps_dir = tmp_path / "maps"
    maps_dir.mkdir()
    eps_file = tmp_path / "mine.jsonl"
    flags = ["--episodes", str(eps_file), "--maps", str(maps_dir)]
    (maps_dir / "my_town.json").write_text(json.dumps(real_map))
    eps_file.write_text(json.dumps({**episode.to_dict(), "scene": "my_town"}) + "\n")

    def write_map(mutate):
        d = copy.deepcopy(real_map)
        text = mutate(d)
        (maps_dir / "my_town.json").write_text(text if isinstance(text, str) else json.dumps(d))

    def write_episodes(mutate):
        d = {**episode.to_dict(), "scene": "my_town"}
        lines = mutate(d)
        eps_file.write_text(lines if isinstance(lines, str) else json.dumps(d) + "\n")

    return write_map, write_episodes, flags


def geom(d, **fields):
    d["geoms"][0].update(fields)


MAPS = [
    (lambda d: "{not json", "not valid JSON"),
    (lambda d: d.update(format="ttsjax.scene/0"), "field 'format' = 'ttsjax.scene/0'"),
    (lambda d: d.pop("geoms"), "missing field 'geoms'"),
    (lambda d: d.update(geoms={}), "field 'geoms' must be a list"),
    (lambda d: d.update(extent=[0, 0, 1]), "field 'extent' must be a list of 4 numbers"),
    (lambda d: d.update(extent=[10, 10, 0, 0]), "must have xmax > xmin"),
    (lambda d: d.update(extent=[-1e9, -1e9, 1e9, 1e9]), "field 'extent' = [-1000000000.0"),
    (lambda d: d["geoms"].__setitem__(0, 7), "geoms[0]: must be an object"),
    (lambda d: geom(d, type="cone"), "field 'type' = 'cone' is not one of"),
    (lambda d: geom(d, category="target"), "field 'category' = 'target' (reserved for an episode's objects)"),
    (lambda d: geom(d, category="distractor"), "field 'category' = 'distractor' (reserved"),
    (lambda d: geom(d, category="bogus"), "field 'category' = 'bogus' is not one of"),
    (lambda d: geom(d, rgba=[2.0, 0, 0, 1]), "field 'rgba' = [2.0, 0.0, 0.0, 1.0] must be in 0..1"),
    (lambda d: geom(d, size=[1e308, 1, 1]), "field 'size' = [1e+308, 1.0, 1.0] exceeds 100000 m"),
    (lambda d: geom(d, pos=[1e308, 0, 0]), "field 'pos' = [1e+308, 0.0, 0.0] exceeds 100000 m"),
    (lambda d: geom(d, size=[-1, 1, 1]), "must be positive for a"),
    (lambda d: geom(d, quat=[2, 0, 0, 0]), "field 'quat' has norm 2.0000"),
    (lambda d: geom(d, pos=[0, 0]), "field 'pos' must be a list of 3 numbers"),
]


@pytest.mark.parametrize("mutate, fragment", MAPS, ids=[m[1][:40] for m in MAPS])
def test_a_bad_map_file_is_refused_before_anything_is_written(tmp_path, capsys, world, mutate, fragment):
    write_map, _, flags = world
    write_map(mutate)
    out = tmp_path / "run"
    last = refused(capsys, ["run", *flags, "--out", str(out), "--quiet"], fragment)
    assert "my_town.json" in last     # the message names the file
    assert not out.exists()
    refused(capsys, ["scene", "export", "0", *flags, "--out", str(tmp_path / "x.xml")], fragment)
    assert not (tmp_path / "x.xml").exists()


def repeat(d):
    return (json.dumps(d) + "\n") * 2


EPISODES = [
    (lambda d: "", "holds no episodes"),
    (lambda d: "\n\n", "holds no episodes"),
    (lambda d: "{not json\n", "line 1: not valid JSON"),
    (lambda d: d.pop("target"), "missing field 'target'"),
    (lambda d: d.update(format="ttsjax.episode/9"), "field 'format' = 'ttsjax.episode/9'"),
    (lambda d: d.update(start_pos=[0, 0]), "field 'start_pos' must be a list of 3 numbers"),
    (lambda d: d.update(start_pos=[math.nan, 0, 10]), "field 'start_pos' is not finite"),
    (lambda d: d.update(start_yaw="north"), "field 'start_yaw' must be a number, got 'north'"),
    (lambda d: d["target"].update(type="unicorn"), "field 'target.type' = 'unicorn' is not an object type"),
    (lambda d: d.update(scene="atlantis"), "field 'scene' = 'atlantis' is not a known map"),
    (lambda d: d.update(split="all"), "field 'split' = 'all' is reserved"),
    (lambda d: d.update(split="a/b"), "field 'split' = 'a/b' is reserved"),
    (lambda d: d.update(distractors=[d["target"]] * 5), "field 'distractors' has 5 objects; at most 4"),
    (lambda d: d.update(reference_length=d["reference_length"] + 10), "does not match the path's length"),
    (lambda d: d.update(difficulty="medium"), "field 'difficulty' = 'medium' is inconsistent"),
    (lambda d: d.update(reference_path=d["reference_path"][:1]), "must be a list of at least 2 points"),
    (lambda d: d.update(instruction=""), "field 'instruction' must be a non-empty string"),
    (repeat, "repeats line 1"),
]


@pytest.mark.parametrize("mutate, fragment", EPISODES, ids=[m[1][:40] for m in EPISODES])
def test_a_bad_episode_file_is_refused_before_anything_is_written(tmp_path, capsys, world, mutate, fragment):
    _, write_episodes, flags = world
    write_episodes(mutate)
    out = tmp_path / "run"
    last = refused(capsys, ["run", *flags, "--out", str(out), "--quiet"], fragment)
    assert "mine.jsonl" in last
    assert not out.exists()
    refused(capsys, ["scene", "list", *flags], fragment)
    refused(capsys, ["scene", "show", "0", *flags, "--out", str(tmp_path / "x.png")], fragment)


# ---- one error path: an unknown split says how to run your own file, an unknown map how to add one -------

def test_an_unknown_split_says_how_to_run_your_own_file_from_every_command(tmp_path, capsys):
    grid = tmp_path / "g.toml"
    grid.write_text("[fixed]\nsplit = 'mine.jsonl'\n")
    out = tmp_path / "out"
    for argv in (["run", "--split", "mine.jsonl", "--out", str(out)], ["sweep", str(grid), "--out", str(out)],
                 ["scene", "list", "mine.jsonl"], ["scene", "show", "mine/0", "--out", str(out)],
                 ["scene", "export", "mine/0", "--out", str(out)]):
        last = refused(capsys, argv, "unknown split 'mine")
        assert "valid splits: ts, uo, um" in last and "--episodes FILE.jsonl[.gz]" in last, last
    assert not out.exists()


def test_an_unknown_map_says_how_to_add_one_from_every_command(tmp_path, capsys, world):
    _, write_episodes, flags = world
    out = tmp_path / "out"
    no_maps = flags[:2]                                           # the episode file without its --maps
    grid = tmp_path / "g.toml"
    grid.write_text(f"[fixed]\nepisodes_file = '{flags[1]}'\n")
    for argv in (["run", *no_maps, "--out", str(out)], ["sweep", str(grid), "--out", str(out)],
                 ["scene", "list", *no_maps], ["scene", "show", "0", *no_maps, "--out", str(out)],
                 ["scene", "export", "0", *no_maps, "--out", str(out)],
                 ["episodes", "generate", "--map", "my_town", "--n", "1", "--split-name", "x", "--seed", "0",
                  "--out", str(tmp_path / "x.jsonl")]):
        last = refused(capsys, argv, "my_town")
        assert "is not a known map" in last or "unknown map" in last, last
        assert "--maps DIR_OR_FILE" in last and "Bring your own world" in last, last
    assert not out.exists() and not (tmp_path / "x.jsonl").exists()
    assert cli.main(["scene", "validate", flags[1]]) == 2                                  # validate lists it
    printed = capsys.readouterr()
    assert "'my_town' is not a known map" in printed.out and "1 problem in 1 of 1 files" in printed.err
    with pytest.raises(KeyError, match="--maps DIR_OR_FILE"):
        maps.load_map("my_town")


@pytest.mark.parametrize("argv, fragment", [
    (["run", "--maps", "somewhere"], "--maps gives the maps of an episode file of your own"),
    (["run", "--episodes", "nope.jsonl"], "nope.jsonl: no such episode file"),
    (["run", "--episodes", "{eps}", "--maps", "{tmp}/none"], "none: no such map folder or file"),
    (["run", "--episodes", "{eps}", "--maps", "{maps}", "--split", "ts"],
     "holds no episode of split 'ts'; its splits (the episodes' field 'split'): ci_ts"),
    (["scene", "list", "--maps", "{maps}"], "--maps gives the maps of an episode file of your own"),
    (["scene", "show", "3", "--episodes", "{eps}", "--maps", "{maps}", "--out", "{tmp}/x.png"],
     "episode index 3 is out of range"),
    (["scene", "export", "zz", "--episodes", "{eps}", "--maps", "{maps}", "--out", "{tmp}/x.xml"],
     "'zz' is neither an index (0..0) nor an episode id"),
    (["episodes", "generate", "--map", "park_0", "--n", "1", "--split-name", "all", "--seed", "0", "--out",
      "{tmp}/x.jsonl"], "--split-name 'all'"),
    (["episodes", "generate", "--map", "park_0", "--n", "1", "--split-name", "x", "--seed", "0", "--out",
      "{tmp}/x.txt"], "an episode file ends in .jsonl or .jsonl.gz"),
    (["episodes", "generate", "--map", "park_0", "--n", "1", "--split-name", "x", "--seed", "-1", "--out",
      "{tmp}/x.jsonl"], "--seed must be in [0, 4294967295]"),
    (["episodes", "generate", "--map", "{tmp}/maps/my_town.json", "--maps", "{maps}", "--n", "1",
      "--split-name", "x", "--seed", "0", "--out", "{tmp}/x.jsonl"], "--map names a file: leave --maps out"),
    (["episodes", "generate", "--map", "park_0", "--n", "0", "--split-name", "x", "--seed", "0", "--out",
      "{tmp}/x.jsonl"], "argument --n: expected a positive integer, got 0"),
])
def test_own_files_refused(tmp_path, capsys, world, argv, fragment):
    _, _, flags = world
    subs = {"{eps}": flags[1], "{maps}": flags[3], "{tmp}": str(tmp_path)}
    for k, v in subs.items():
        argv = [a.replace(k, v) for a in argv]
    refused(capsys, argv, fragment)
    assert not (tmp_path / "x.jsonl").exists() and not (tmp_path / "x.png").exists()


def test_a_user_map_may_not_take_a_committed_maps_name(tmp_path, capsys, world):
    write_map, _, flags = world
    write_map(lambda d: d.update(name="park_0"))
    last = refused(capsys, ["scene", "list", *flags], "map 'park_0' has the name of a committed map")
    assert "my_town.json" in last and "give yours another name" in last
