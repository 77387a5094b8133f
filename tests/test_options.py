"""`RunOptions` is the one source of `ttsjax run`'s flags and the sweep's grid keys; run and sweep share one
validation; the progress bar stays out of log files."""

import ast
import io
import math
from pathlib import Path

import pytest

from ttsjax import cli
from ttsjax import sweep as S
from ttsjax.cli.app import build_parser
from ttsjax.evaluation import runspec
from ttsjax.evaluation.options import OPTIONS, RunOptions
from ttsjax.evaluation.progress import Progress


def run_defaults() -> dict:
    """`ttsjax run`'s parsed defaults, {dest: value} (no argparse internals; `--detector-param`, a repeatable
    NAME=VALUE flag of the run command, is checked by tests/test_protocol.py, `--surrogate-params FILE` by
    tests/test_calibrate.py, the `--ray*` flags by tests/test_ray.py)."""
    args = vars(build_parser().parse_args(["run"]))
    # --ray* (ttsjax/cli/ray_args.py): where a run executes, not what it computes; tests/test_ray.py checks them
    return {k: v for k, v in args.items() if k not in ("command", "func", "detector_param", "surrogate_params")
            and not k.startswith("ray")}


def test_the_run_parser_and_the_grid_schema_come_from_one_source():
    parsed, grid = run_defaults(), S.run_options()
    flags = {k for k, o in OPTIONS.items() if o.cli}
    assert set(parsed) == flags
    assert set(grid) == {k for k in OPTIONS if OPTIONS[k].role != "sweep"}
    assert set(parsed) - set(grid) == set(S.SWEEP_LEVEL) == {"out", "resume", "overwrite", "quiet", "platform",
                                                             "devices"}
    assert set(grid) - set(parsed) == {"p_max", "s_max"}
    for key in set(parsed) & set(grid):
        if grid[key].repeat:    # a repeatable flag not given parses to None; its consumer takes the default
            assert parsed[key] is None and key == "base_url", key
            continue
        assert parsed[key] == grid[key].default, key
    from ttsjax.policy.vlm.factory import DEFAULT_BASE_URL, base_urls

    assert base_urls(build_parser().parse_args(["run"])) == [DEFAULT_BASE_URL] == [OPTIONS["base_url"].default]
    assert base_urls(build_parser().parse_args(["run", "--base-url", "http://a/v1", "--base-url", "http://b"])) == [
        "http://a/v1", "http://b"]
    assert base_urls(RunOptions(base_url="http://c/v1")) == ["http://c/v1"]
    # the dataclass's own defaults are the same values (a tuple where argparse gets a list)
    for key, value in vars(RunOptions()).items():
        assert (list(value) if isinstance(value, tuple) else value) == OPTIONS[key].default, key


def test_run_options_validate_as_the_run_does():
    assert runspec.value_problems(RunOptions()) == []
    assert runspec.value_problems(RunOptions(roi=0.0)) == ["--roi must be in (0, 1], got 0.0"]
    assert runspec.value_problems(RunOptions(max_speed=-1.0), cli_names=False) == [
        "max_speed must be positive, got -1.0"]
    assert runspec.value_problems(RunOptions(false_stop_prob=2.0)) == ["--false-stop-prob must be in [0, 1], got 2.0"]


@pytest.mark.parametrize("flag, text, grid_value, problem", [
    ("--alpha", "nan", "nan", "must be finite, got nan"),
    ("--max-speed", "inf", "inf", "must be finite, got inf"),
    ("--roi", "-inf", "-inf", "must be finite, got -inf"),      # given as --roi=-inf
    ("--weights", "0.5,nan,0.2", "[0.5, nan, 0.2]", "must be finite and non-negative, got [0.5, nan, 0.2]"),
])
def test_a_non_finite_value_is_rejected_by_run_and_sweep_alike(tmp_path, capsys, flag, text, grid_value, problem):
    """One check (`Option.problem`): the same message, the option named as the flag or as the grid key."""
    out = tmp_path / "run"
    assert cli.main(["run", f"{flag}={text}", "--episodes", "1", "--out", str(out), "--quiet"]) == 2
    assert f"ttsjax: error: {flag} {problem}" in capsys.readouterr().err
    assert not out.exists()
    key = flag[2:].replace("-", "_")
    grid = tmp_path / "grid.toml"
    grid.write_text(f"[fixed]\n{key} = {grid_value}\n")
    with pytest.raises(S.GridError) as e:
        S.load_sweep(grid)
    assert f"fixed.{key}: {key} {problem}" in str(e.value)


def test_vlm_with_geometric_safety_is_refused_before_anything_is_written(tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli.main(["run", "--vlm", "openai", "--model", "m", "--safety", "geometric", "--episodes", "1",
                   "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("ttsjax: error: --vlm cannot be combined with --safety geometric"), err
    assert not out.exists()
    grid = tmp_path / "grid.toml"
    grid.write_text("[fixed]\nvlm = 'openai'\nmodel = 'm'\nsafety = 'geometric'\n")
    with pytest.raises(S.GridError, match="vlm cannot be combined with safety geometric"):
        S.load_sweep(grid)


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_the_progress_bar_writes_nothing_to_a_log_file():
    for stream, enabled in ((io.StringIO(), True), (Terminal(), False)):
        bar = Progress(10, enabled, stream=stream)
        for done in range(11):
            bar(done, 3, 10 - done)
        bar(10, None, None)
        bar.close()
        assert stream.getvalue() == ""
    log = io.StringIO()
    sweep_bar = S.SweepProgress(4, 0, 2, True, stream=log)
    sweep_bar.start_group(0, 8, 2)
    sweep_bar(3, 1, 5)
    sweep_bar.close()
    assert log.getvalue() == ""


def test_the_progress_bar_shows_episodes_and_an_eta_on_a_terminal():
    tty = Terminal()
    bar = Progress(10, True, stream=tty)
    bar(4, 7, 6)
    bar.close()
    text = tty.getvalue()
    assert "4/10" in text and "decision   7, 6 flying" in text and "<" in text   # elapsed<remaining


def test_the_sweep_and_evaluation_layers_import_nothing_from_the_cli():
    root = Path(__file__).resolve().parents[1] / "ttsjax"
    for folder in ("sweep", "evaluation", "policy"):
        for path in (root / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                assert not [n for n in names if n.startswith("ttsjax.cli")], path


def test_every_option_range_is_consistent():
    for o in OPTIONS.values():
        if o.kind == "float" and o.default is not None:
            assert math.isfinite(o.default) and o.problem(o.default, o.name) is None, o.name


def test_integer_options_have_ranges_too():
    """seed is the uint32 range `jax.random.PRNGKey` keeps (2**32 drew the same episodes as 0); the VLM counts
    and the timeout are positive; decision_time is bounded (1e9 s overflowed mid-run)."""
    assert runspec.value_problems(RunOptions(seed=2**32 - 1)) == []
    assert runspec.value_problems(RunOptions(seed=2**32)) == [f"--seed must be in [0, 4294967295], got {2**32}"]
    assert runspec.value_problems(RunOptions(seed=-1), cli_names=False) == ["seed must be in [0, 4294967295], got -1"]
    assert runspec.value_problems(RunOptions(timeout=0.0)) == ["--timeout must be positive, got 0.0"]
    assert runspec.value_problems(RunOptions(max_retries=-1)) == ["--max-retries must be >= 0, got -1"]
    assert runspec.value_problems(RunOptions(decision_time=60.0)) == []
    assert runspec.value_problems(RunOptions(decision_time=61.0)) == ["--decision-time must be in (0, 60], got 61.0"]
    for o in OPTIONS.values():
        if o.kind in ("int", "posint") and o.default is not None:
            assert o.problem(o.default, o.name) is None, o.name


def test_surrogate_knob_ranges_are_field_metadata_that_the_defaults_meet():
    from ttsjax.evaluation.options import range_problem
    from ttsjax.policy import proposers as P

    ranges = P.knob_ranges()
    assert set(ranges) == set(S.surrogate_fields()) and ranges["p_correct"] == {"low": 0.0, "high": 1.0}
    defaults = P.SurrogateParams()
    for name, valid in ranges.items():
        assert range_problem(float(getattr(defaults, name)), name, **valid) is None, name
    for name, value in P.REFLECTION_NEUTRAL.items():
        assert range_problem(value, name, **ranges[name]) is None, name
    assert range_problem(5.0, "surrogate.p_correct", **ranges["p_correct"]) == (
        "surrogate.p_correct must be in [0, 1], got 5.0")
