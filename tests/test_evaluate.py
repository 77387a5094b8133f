"""The closed loop on real CI episodes: metrics recomputed independently from disk, absorbing terminal
states, interruption and resume, and the CLI."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import step_programs

from ttsjax import cli
from ttsjax.evaluation import loop as EV
from ttsjax.evaluation import results as R
from ttsjax.world import episodes

CONFIG = EV.EvalConfig(proposer="surrogate", p_max=2, s_max=2, engine="rigid", resolution=8, max_decisions=12,
                       batch_size=4, decision_time=3.0)


@pytest.fixture(scope="module")
def evaluator():
    return EV.Evaluator(CONFIG)


@pytest.fixture(scope="module")
def run(tmp_path_factory, evaluator):
    out = tmp_path_factory.mktemp("run")
    eps = episodes.load_split("ci_ts")
    recs, metrics, _ = EV.evaluate(eps, CONFIG, out_dir=out, evaluator=evaluator)
    return eps, recs, metrics, out


def reference_metrics(table):
    """SR, OSR, NE, SPL from the stored rows, written plainly (the baseline's definitions)."""
    sr, osr, ne, spl = [], [], [], []
    for row in table.to_pylist():
        target = np.array(row["target"])
        path = np.array(row["path"])
        wps = np.array(row["waypoints"]).reshape(-1, 3)
        success = row["stop_index"] >= 0 and np.linalg.norm(np.array(row["stop_position"]) - target) <= 20.0 \
            and not row["collision"]
        sr.append(success)
        osr.append(success or any(np.linalg.norm(w - target) <= 20.0 for w in wps))
        ne.append(np.linalg.norm(path[-1] - np.array(row["reference_path"])[-1]))
        flown = sum(np.linalg.norm(path[i + 1] - path[i]) for i in range(len(path) - 1))
        L = row["reference_length"] - 20.0
        spl.append(max(0.0, L / max(L, flown)) if success and L > 0 else 0.0)
    return {"SR": 100 * np.mean(sr), "OSR": 100 * np.mean(osr), "NE": np.mean(ne), "SPL": 100 * np.mean(spl)}


def test_metrics_on_disk_match_an_independent_recomputation(run):
    eps, recs, metrics, out = run
    table = pq.read_table(out / "episodes.parquet")
    assert table.num_rows == len(eps) == 8
    ref = reference_metrics(table)
    stored = json.loads((out / "metrics.json").read_text())
    for key in ("SR", "OSR", "NE", "SPL"):
        assert stored["ci_ts"][key] == pytest.approx(ref[key], abs=1e-6)
    for col in ("episode_id", "split", "success", "oracle_success", "collision", "termination", "ne", "spl",
                "tokens", "target", "path", "waypoints", "reference_path"):
        assert col in table.column_names
    dec = pq.read_table(out / "decisions.parquet")
    assert dec.num_rows == sum(r.decisions for r in recs)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["eval"]["p_max"] == 2


def test_terminal_states_are_absorbing_and_reasons_consistent(run):
    eps, recs, _, _ = run
    for e, r in zip(eps, recs):
        assert r.termination in EV.TERMINATIONS
        assert len(r.path) == r.decisions + 1 and len(r.waypoints) == r.decisions
        np.testing.assert_allclose(r.path[0], e.start_pos, atol=1e-5)
        if r.termination == "max_steps":
            assert r.decisions == CONFIG.max_decisions
        else:
            assert r.decisions <= CONFIG.max_decisions
        if r.termination == "success_stop":
            assert np.linalg.norm(r.stop_position - r.target) <= 20.0 and not r.collision
        assert r.collision == (r.termination == "collision")
        assert r.tokens > 0


def test_interrupted_run_keeps_finished_batches_and_resumes(tmp_path, evaluator, run):
    _, full_recs, _, _ = run
    eps = episodes.load_split("ci_ts")
    calls = {"n": 0}

    def interrupt_after_first_batch(done, decision, active):
        if decision is None and done >= 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        EV.evaluate(eps, CONFIG, out_dir=tmp_path, evaluator=evaluator, progress=interrupt_after_first_batch)
    eps_table, _, _ = R.read_run(tmp_path)
    assert eps_table.num_rows == 4           # the finished batch survived the interrupt

    def count(done, decision, active):
        calls["n"] += decision is None

    programs = step_programs(evaluator.step)
    recs, metrics, timing = EV.evaluate(eps, CONFIG, out_dir=tmp_path, evaluator=evaluator, resume=True,
                                        progress=count)
    assert timing["episodes"] == 4 and calls["n"] == 1
    # padded to the whole run's episodes (pad_episodes), the resume runs the uninterrupted run's program
    assert step_programs(evaluator.step) == programs
    table = pq.read_table(tmp_path / "episodes.parquet")
    ids = table.column("episode_id").to_pylist()
    assert sorted(ids) == sorted(e.episode_id for e in eps) and len(set(ids)) == 8
    # Same batches, same per-episode keys: the resumed half equals the uninterrupted run.
    by_id = {r.episode_id: r for r in full_recs}
    for r in recs:
        np.testing.assert_allclose(r.path, by_id[r.episode_id].path, atol=1e-4)
    with pytest.raises(R.ConfigMismatchError, match="p_max"):
        EV.evaluate(eps, EV.EvalConfig(**{**CONFIG.__dict__, "p_max": 3}), out_dir=tmp_path, resume=True)


def test_straight_to_goal_in_the_loop_heads_for_the_target(evaluator):
    ev = EV.Evaluator(EV.EvalConfig(**{**CONFIG.__dict__, "proposer": "straight", "p_max": 1, "s_max": 1}))
    eps = episodes.load_split("ci_ts")[:4]
    recs, _ = ev.run_batch(eps, ev.default_params())
    for r in recs:
        d = np.linalg.norm(r.path - r.target, axis=-1)
        assert d[-1] < d[0] or r.collision


def test_cli_errors_are_clear(capsys):
    assert cli.main(["run", "--split", "nope"]) == 2
    assert "unknown split 'nope'" in capsys.readouterr().err
    assert cli.main(["run", "--safety", "sideways", "--episodes", "1"]) == 2
    assert "sideways" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["run", "--weights", "1,2"])


def test_cli_run_writes_a_results_folder(tmp_path, capsys):
    out = tmp_path / "r"
    rc = cli.main(["run", "--split", "ci_uo", "--episodes", "2", "--par", "2", "--ser", "1", "--engine", "rigid",
                   "--resolution", "8", "--max-decisions", "6", "--quiet", "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "CI_UO NE" in printed and "surrogate (Par 2, Ser 1)" in printed
    assert json.loads((out / "metrics.json").read_text())["ci_uo"]["n"] == 2
    assert cli.main(["run", "--split", "ci_uo", "--episodes", "2", "--out", str(out), "--quiet"]) == 2


def test_rescoring_a_run_reproduces_its_choices_and_counts_changes(run):
    from ttsjax.evaluation import rescore

    _, recs, _, out = run
    same = rescore.rescore(out, weights=(0.5, 0.3, 0.2), alpha=10.0)
    assert same["n"] == len(recs) and same["changed"] == 0     # re-rendered views + stored candidates = the run
    progress_only = rescore.rescore(out, weights=(0.0, 0.0, 1.0))
    # Pure progress picks the longest candidate: check against the stored candidates directly.
    first = rescore.first_decisions(out)
    starts = {e.episode_id: e.start_pos for e in episodes.load_split("ci_ts")}
    lengths = np.linalg.norm(first["candidates"] - np.array([starts[i] for i in first["episode_id"]])[:, None],
                             axis=-1)
    expected = int((np.argmax(lengths, -1) != first["chosen"]).sum())
    assert progress_only["changed"] == expected
    with pytest.raises(FileNotFoundError):
        rescore.rescore(out / "nope")


def test_mixed_configurations_in_one_batch_equal_separate_runs(evaluator):
    """Per-slot parameters: three configurations interleaved in 4 slots (continuous batching) give each
    configuration exactly the episodes a run of that configuration alone gives."""
    eps = episodes.load_split("ci_ts")[:5]
    base = evaluator.default_params()
    configs = [base, evaluator.default_params(par=1, ser=1),
               base.replace(score=base.score.replace(weights=np.array([0.1, 0.1, 0.8], np.float32), alpha=3.0))]
    items = [(k, c, k) for k in range(len(eps)) for c in range(len(configs))]    # episode-major: mixed slots
    mixed = {c: [] for c in range(len(configs))}
    for c, recs, _ in evaluator.run_many(eps, configs, items, flush_every=2):
        mixed[c] += recs
    programs = step_programs(evaluator.step)
    outcomes = set()
    for c, p in enumerate(configs):
        alone = [r for recs, _ in evaluator.run(eps, p) for r in recs]
        assert step_programs(evaluator.step) == programs   # 3 sets and 1 set: one program (config_bucket)
        got = {r.episode_id: r for r in mixed[c]}
        assert sorted(got) == sorted(r.episode_id for r in alone)
        for r in alone:
            g = got[r.episode_id]
            assert (g.termination, g.stop_index, g.decisions, g.tokens) == (r.termination, r.stop_index,
                                                                            r.decisions, r.tokens)
            np.testing.assert_allclose(g.path, r.path, atol=1e-4)
            outcomes.add((r.episode_id, r.decisions, round(float(r.path[-1][0]), 3)))
    assert len(outcomes) > len(eps)   # the configurations really differ


def test_run_many_rejects_bad_items(evaluator):
    eps = episodes.load_split("ci_ts")[:2]
    with pytest.raises(ValueError, match="out of range"):
        list(evaluator.run_many(eps, [evaluator.default_params()], [(0, 1, 0)]))
    with pytest.raises(ValueError, match="0 configurations"):
        list(evaluator.run_many(eps, [], [(0, 0, 0)]))


def test_stacked_parameters_are_strongly_typed_so_hand_set_ones_share_the_compiled_step():
    """A parameter set by hand (a strong float32) and the default (weak-typed Python floats) stack to the same
    avals, so one compiled step serves both (a weak-type difference is a new compile of the whole step)."""
    import jax
    import jax.numpy as jnp

    from ttsjax.evaluation.settings import stack_params

    base = EV.Evaluator(CONFIG).default_params()
    hand = base.replace(max_speed=jnp.float32(2.0), proposer=base.proposer.replace(step_median=jnp.float32(3.0)))
    avals = [jax.tree.map(lambda x: (x.shape, x.dtype, x.weak_type), stack_params([p])) for p in (base, hand)]
    assert avals[0] == avals[1]
    assert not any(w for _, _, w in jax.tree.leaves(avals[0], is_leaf=lambda x: isinstance(x, tuple)))
    both = stack_params([base, hand])
    assert float(both.max_speed[1]) == 2.0 and float(both.proposer.step_median[1]) == 3.0


def test_the_configuration_axis_is_padded_to_a_bucket_with_the_last_set():
    from ttsjax.evaluation.settings import config_bucket, stack_params

    assert [config_bucket(n) for n in (1, 2, 7, 8, 9, 16, 17, 64, 65)] == [8, 8, 8, 8, 16, 16, 32, 64, 128]
    base = EV.Evaluator(CONFIG).default_params()
    sets = [base.replace(max_speed=np.float32(v)) for v in (1.0, 2.0, 3.0)]
    assert stack_params(sets).max_speed.shape == (3,)
    padded = stack_params(sets, pad=True)
    assert padded.max_speed.tolist() == [1.0, 2.0, 3.0] + [3.0] * 5
    assert padded.proposer.step_median.shape == (8,) and padded.score.weights.shape == (8, 3)


def test_evaluators_of_one_key_share_their_programs_and_give_the_same_numbers(evaluator, run, monkeypatch):
    """A second evaluator of an equal static config reuses the first one's jitted functions (no new trace);
    one that differs in anything the programs depend on builds its own. With the stored step (the default) and
    without it (TTSJAX_STORED_STEP=0: the key then has no salt to tell configurations apart)."""
    import dataclasses

    from ttsjax.sim.quadrotor import QuadParams

    for stored in ("1", "0"):
        monkeypatch.setenv("TTSJAX_STORED_STEP", stored)
        first = evaluator if stored == "1" else EV.Evaluator(CONFIG)
        again = EV.Evaluator(EV.EvalConfig(**dataclasses.asdict(CONFIG)))       # equal, not the same object
        assert again.step is first.step and again._programs is first._programs and again.env is first.env
        others = [EV.Evaluator(dataclasses.replace(CONFIG, max_decisions=11)),
                  EV.Evaluator(CONFIG, quad=QuadParams(mass=1.6)),
                  EV.Evaluator(dataclasses.replace(CONFIG, depth_backend="mujoco"))]   # a host renderer: its own
        for ev in others:
            assert ev.step is not first.step and ev.env is not first.env, stored
        assert EV.Evaluator(dataclasses.replace(CONFIG, depth_backend="mujoco")).env is not others[2].env
        own = EV.Evaluator(CONFIG, share=False)
        assert own.env is not first.env and own.step is not first.step, stored
    monkeypatch.setenv("TTSJAX_STORED_STEP", "1")
    again = EV.Evaluator(EV.EvalConfig(**dataclasses.asdict(CONFIG)))
    eps, recs, _, _ = run
    again_recs = EV.evaluate(eps, CONFIG, evaluator=again)[0]
    assert [(r.episode_id, r.termination, r.decisions) for r in again_recs] == \
        [(r.episode_id, r.termination, r.decisions) for r in recs]
    for a, b in zip(again_recs, recs):
        np.testing.assert_array_equal(a.path, b.path)
