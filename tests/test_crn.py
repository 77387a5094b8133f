"""Common random numbers (`EvalConfig.streams = "crn"`): a candidate's draws do not depend on Par or p_max, a
refinement round's not on Ser or s_max, an episode's not on its position in the list; decision t's keys are
`fold_in(episode key, t)`. The "legacy" derivation is kept, checked against a transcription of the old code."""

import functools
import json
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsjax.evaluation import loop as EV
from ttsjax.evaluation import protocol, runspec
from ttsjax.evaluation import results as R
from ttsjax.evaluation.env import Environment, episode_stream
from ttsjax.evaluation.options import OPTIONS
from ttsjax.policy import pipeline, proposers
from ttsjax.policy.proposers import EpisodeInfo, Observation, SurrogateParams, SurrogateVLM
from ttsjax.sim import depth as depth_lib
from ttsjax.sim.quadrotor import QuadParams
from ttsjax.world import episodes

SURROGATE = SurrogateVLM(perception="range")
# tests/test_evaluate.py's configuration (and test_batching's EVALUATE): same static settings and pads, so the
# compiled step is shared through the session's compilation cache
EVALUATE = dict(proposer="surrogate", p_max=2, s_max=2, engine="rigid", resolution=8, max_decisions=12,
                batch_size=4, decision_time=3.0)


def _obs():
    pos = jnp.asarray([0.0, 0.0, 10.0], jnp.float32)
    cam_pos, cam_mat = depth_lib.camera_frames(pos, jnp.float32(0.0))
    return Observation(position=pos, yaw=jnp.float32(0.0), depth=jnp.full((5, 8, 8), 100.0, jnp.float32),
                       cam_pos=cam_pos, cam_mat=cam_mat, fovy=jnp.float32(90.0), step=jnp.int32(0),
                       hint=jnp.int32(proposers.HINT_NONE), bearing=jnp.array([1.0, 0, 0], jnp.float32))


def _info():
    return EpisodeInfo(target=jnp.asarray([30.0, 0.0, 10.0], jnp.float32),
                       distractors=jnp.asarray([[30.0, 8.0, 10.0]], jnp.float32), distractor_valid=jnp.ones(1, bool))


@functools.lru_cache(maxsize=None)
def _program(p_max, s_max, streams):
    """One jitted pipeline per (p_max, s_max, streams), Par and Ser traced (jit keys on the threefry mode)."""
    config = pipeline.PipelineConfig(p_max=p_max, s_max=s_max, streams=streams)
    info = _info()
    return jax.jit(lambda k, par, ser: pipeline.explore_refine_select(
        k, _obs(), info, info.target, SURROGATE, SurrogateParams(), pipeline.ScoreParams(), par, ser,
        config).candidates)


def _decide(p_max, s_max, par, ser, streams="crn", key=jax.random.PRNGKey(5)):
    return np.asarray(_program(p_max, s_max, streams)(key, jnp.int32(par), jnp.int32(ser)))   # (s_max, p_max, 3)


@pytest.mark.parametrize("partitionable", [True, False])
def test_a_candidate_s_draws_do_not_depend_on_par_or_p_max(partitionable):
    """Also with JAX's non-partitionable threefry, where `split(k, n)[i]` changes with n (legacy then does)."""
    with jax.threefry_partitionable(partitionable):
        one = _decide(3, 1, 1, 1)                                     # Par is traced: one program for Par 1, 3
        three = _decide(3, 1, 3, 1)
        five = _decide(5, 1, 3, 1)
        np.testing.assert_array_equal(three[0, :1], one[0, :1])       # Par 3's candidate 0 is Par 1's
        np.testing.assert_array_equal(five[0, :3], three[0, :3])      # in a p_max 5 program too
        assert not np.allclose(three[0, 0], three[0, 1])              # the candidates do differ
        if not partitionable:                                         # legacy: split over p_max
            legacy_three, legacy_five = _decide(3, 1, 3, 1, "legacy"), _decide(5, 1, 3, 1, "legacy")
            assert not np.array_equal(legacy_five[0, :1], legacy_three[0, :1])


@pytest.mark.parametrize("partitionable", [True, False])
def test_a_refinement_round_s_draws_do_not_depend_on_ser_or_s_max(partitionable):
    with jax.threefry_partitionable(partitionable):
        ser2 = _decide(3, 2, 3, 2)
        ser3 = _decide(3, 3, 3, 3)
        np.testing.assert_array_equal(ser3[:2], ser2)                  # Explore and round 1 shared (s_max 2, 3)
        np.testing.assert_array_equal(_decide(3, 3, 3, 2)[:2], ser2)   # Ser 2 in the s_max 3 program
        one_round = _decide(1, 2, 1, 2)
        np.testing.assert_array_equal(ser3[:2, :1], one_round)         # and candidate 0 is Par 1's


def test_the_crn_and_legacy_keys_by_hand():
    """crn: call i of Explore is fold_in(k_explore, i), call i of round r fold_in(fold_in(k_refine, r), i);
    legacy: the old code's splits, transcribed (split over p_max, split(k_refine, s_max - 1)[r - 1])."""
    key, obs, info, params = jax.random.PRNGKey(9), _obs(), _info(), SurrogateParams()
    propose, refine = jax.jit(SURROGATE.propose), jax.jit(SURROGATE.refine, static_argnums=5)   # one call each
    k_explore, k_refine = jax.random.split(key)
    p_max, s_max = 3, 3
    for streams in ("crn", "legacy"):
        got = _decide(p_max, s_max, p_max, s_max, streams, key)
        if streams == "crn":
            explore = [jax.random.fold_in(k_explore, i) for i in range(p_max)]
            rounds = [[jax.random.fold_in(jax.random.fold_in(k_refine, r), i) for i in range(p_max)]
                      for r in range(1, s_max)]
        else:
            explore = list(jax.random.split(k_explore, p_max))
            rounds = [list(jax.random.split(k, p_max)) for k in jax.random.split(k_refine, s_max - 1)]
        cand = [np.asarray(propose(k, obs, info, params)[0]) for k in explore]
        np.testing.assert_allclose(got[0], np.stack(cand), atol=1e-5)
        for r, keys in enumerate(rounds, start=1):
            cand = [np.asarray(refine(k, obs, info, params, jnp.asarray(c), r)[0]) for k, c in zip(keys, cand)]
            np.testing.assert_allclose(got[r], np.stack(cand), atol=1e-5)


def test_streams_is_validated_with_the_valid_values():
    for bad in (lambda: pipeline.PipelineConfig(streams="paired"), lambda: EV.EvalConfig(streams="paired")):
        with pytest.raises(ValueError) as e:
            bad()
        assert all(w in str(e.value) for w in ("streams", "'paired'", "'crn'", "'legacy'")), str(e.value)
    assert EV.EvalConfig().streams == "crn" and OPTIONS["streams"].choices == pipeline.STREAMS


def test_each_protocol_names_its_streams_and_config_json_records_them():
    assert protocol.PROTOCOLS["baseline"]["config"]["streams"] == "crn"
    assert protocol.PROTOCOLS["legacy"]["config"]["streams"] == "legacy"
    import argparse

    from ttsjax.evaluation.options import RunOptions

    args = lambda **kw: argparse.Namespace(**{**vars(RunOptions()), "detector_param": [], **kw})  # noqa: E731
    assert runspec.eval_config(args(protocol="legacy"), 1).streams == "legacy"
    assert runspec.eval_config(args(protocol="legacy", streams="crn"), 1).streams == "crn"     # explicit wins
    assert runspec.eval_config(args(), 1).streams == "crn"


def test_the_episode_stream_is_the_crc32_of_its_id():
    eps = episodes.load_split("ci_ts")[:2]
    env = Environment(EV.EvalConfig(**EVALUATE), QuadParams(), SURROGATE)
    pads = env.pads(eps)
    for e in eps:
        s = episode_stream(e.episode_id)
        assert s == zlib.crc32(e.episode_id.encode()) & 0x7FFFFFFF and 0 <= s < 2**31
        assert int(env.load(e, 3, pads).stream) == s


def _states(streams, eps, seed, indices):
    env = Environment(EV.EvalConfig(**EVALUATE, streams=streams), QuadParams(), SURROGATE)
    pads = env.pads(eps)
    rows = [env.load(e, i, pads) for i, e in enumerate(eps)]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    return env, stack([env.init(r, seed, i) for r, i in zip(rows, indices)])


def test_decision_keys_are_fold_ins_of_the_episode_key():
    eps, seed = episodes.load_split("ci_ts")[:3], 7
    env, state = _states("crn", eps, seed, [5, 6, 7])
    for e, k in zip(eps, np.asarray(state.key)):        # the position (5, 6, 7) does not enter
        want = jax.random.fold_in(jax.random.PRNGKey(seed), episode_stream(e.episode_id))
        np.testing.assert_array_equal(k, want)
    for t in range(3):
        state = state.replace(step=jnp.full(3, t, jnp.int32))
        new, keys = env.split_keys(state)
        np.testing.assert_array_equal(new.key, state.key)                  # the episode key is carried as is
        for j in range(3):
            np.testing.assert_array_equal(keys[j], jax.random.split(jax.random.fold_in(state.key[j], t), 3))
    env, state = _states("legacy", eps, seed, [5, 6, 7])                   # legacy: position, chained splits
    np.testing.assert_array_equal(state.key[1], jax.random.fold_in(jax.random.PRNGKey(seed), 6))
    new, keys = env.split_keys(state)
    np.testing.assert_array_equal(keys[1], jax.random.split(state.key[1], 3))
    np.testing.assert_array_equal(new.key[1], keys[1, 0])


def _by_id(ev, eps, seed=0, pad_episodes=None):
    """{episode id: (record, that episode's rows of the decisions table as Python lists)}."""
    out = {}
    for records, table in ev.run(eps, ev.default_params(), seed, pad_episodes=pad_episodes):
        rows = table.to_pylist()
        for r in records:
            out[r.episode_id] = (r, [row for row in rows if row["episode_id"] == r.episode_id])
    return out


def _same_record(a, b):
    assert (a.termination, a.stop_index, a.decisions, a.collision, a.tokens) == (
        b.termination, b.stop_index, b.decisions, b.collision, b.tokens)
    np.testing.assert_array_equal(a.waypoints, b.waypoints)
    np.testing.assert_array_equal(a.path, b.path)
    np.testing.assert_array_equal(a.stop_position, b.stop_position)


@pytest.fixture(scope="module")
def evaluator():
    return EV.Evaluator(EV.EvalConfig(**EVALUATE))


def test_an_episode_alone_or_in_another_list_and_order_draws_the_same(evaluator):
    """Same decisions (every candidate, score and choice), same stop draws, same record: only the episode id
    keys its streams. The list spans decisions where episodes end and slots are refilled."""
    eps = episodes.load_split("ci_ts")
    listed = _by_id(evaluator, eps)
    alone = _by_id(evaluator, [eps[3]], pad_episodes=eps)      # padded as the list: the same compiled step
    shuffled = _by_id(evaluator, [eps[i] for i in np.random.default_rng(1).permutation(len(eps))])
    for other in (alone, shuffled):
        for eid, (rec, rows) in other.items():
            _same_record(rec, listed[eid][0])
            assert rows == listed[eid][1], eid
    stops = [r.stop_index for r, _ in listed.values()]
    assert any(s >= 0 for s in stops)               # stop draws happened (and matched)


def test_a_run_written_before_streams_resumes_only_as_legacy(tmp_path):
    from test_metrics import random_records

    records = random_records(4, seed=3)
    legacy = {"seed": 0, "eval": {"p_max": 3, "streams": "legacy"}}
    w = R.RunWriter(tmp_path, legacy, False, bootstrap=50)
    w.append(records)
    w.finalize()
    cfg = json.loads((tmp_path / "config.json").read_text())
    del cfg["eval"]["streams"]                                          # as written before the field existed
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    R.RunWriter(tmp_path, legacy, True, bootstrap=50).close()          # its draws were the legacy ones
    cfg = json.loads((tmp_path / "config.json").read_text())
    del cfg["eval"]["streams"]
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(R.ConfigMismatchError, match="eval.streams"):
        R.RunWriter(tmp_path, {"seed": 0, "eval": {"p_max": 3, "streams": "crn"}}, True)
