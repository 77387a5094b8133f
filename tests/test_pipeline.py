"""Explore-Refine-Select: traced Par/Ser, token accounting, the surrogate's knobs, host proposers."""

import chex
import jax
import jax.numpy as jnp
import numpy as np

from ttsjax.policy import pipeline, proposers
from ttsjax.policy.proposers import EpisodeInfo, Observation, SurrogateParams, SurrogateVLM
from ttsjax.sim import depth as depth_lib


def make_obs(position=(0.0, 0.0, 10.0), yaw=0.0, depth_value=100.0, hint=proposers.HINT_NONE, step=0,
             res=16):
    cam_pos, cam_mat = depth_lib.camera_frames(jnp.asarray(position, jnp.float32), jnp.float32(yaw))
    depth = jnp.full((5, res, res), depth_value, jnp.float32)
    return Observation(position=jnp.asarray(position, jnp.float32), yaw=jnp.float32(yaw), depth=depth,
                       cam_pos=cam_pos, cam_mat=cam_mat, fovy=jnp.float32(90.0), step=jnp.int32(step),
                       hint=jnp.int32(hint), bearing=jnp.array([1.0, 0, 0], jnp.float32))


def make_info(target=(30.0, 0.0, 10.0), distractors=((30.0, 8.0, 10.0),)):
    d = jnp.asarray(distractors, jnp.float32)
    return EpisodeInfo(target=jnp.asarray(target, jnp.float32), distractors=d,
                       distractor_valid=jnp.ones(d.shape[0], bool))


CONFIG = pipeline.PipelineConfig(p_max=4, s_max=3)
SURROGATE = SurrogateVLM(perception="range")   # the pipeline, not perception, is under test


@jax.jit
@chex.assert_max_traces(n=1)
def decide(key, obs, info, params, score_params, par, ser):
    return pipeline.explore_refine_select(key, obs, info, info.target, SURROGATE, params, score_params, par, ser,
                                          CONFIG)


def test_par_and_ser_are_traced_and_tokens_count_only_active_calls():
    obs, info, params = make_obs(), make_info(), SurrogateParams()
    sp = pipeline.ScoreParams()
    key = jax.random.PRNGKey(0)
    first = int((params.prompt_text_tokens + 5 * params.image_tokens + params.completion_tokens))
    refine = first + int(params.quote_tokens)
    for par, ser in [(1, 1), (3, 2), (4, 3), (2, 1)]:
        rec = decide(key, obs, info, params, sp, jnp.int32(par), jnp.int32(ser))
        assert int(rec.tokens) == par * first + par * (ser - 1) * refine
        assert int(rec.calls) == par * ser
        assert 0 <= int(rec.chosen) < par
        assert rec.candidates.shape == (3, 4, 3)
        np.testing.assert_array_equal(rec.valid, np.arange(4) < par)
        # Rounds at or beyond Ser repeat the last active round.
        for r in range(ser, 3):
            np.testing.assert_array_equal(rec.candidates[r], rec.candidates[ser - 1])
        np.testing.assert_allclose(rec.waypoint, rec.candidates[-1, int(rec.chosen)])


def test_reflection_neutral_with_full_anchor_repeats_the_plan():
    obs, info = make_obs(), make_info()
    params = SurrogateParams(**proposers.REFLECTION_NEUTRAL, anchor=1.0)
    rec = decide(jax.random.PRNGKey(3), obs, info, params, pipeline.ScoreParams(), jnp.int32(4), jnp.int32(3))
    np.testing.assert_allclose(rec.candidates[1], rec.candidates[0], atol=1e-5)
    np.testing.assert_allclose(rec.candidates[2], rec.candidates[0], atol=1e-5)


def _refine_many(params, n=400, target=(500.0, 0, 10.0)):
    """Round 0 and round 1 candidates of n decisions (blind flight: the target is out of sight), (n, 4, 3) each."""
    obs, info = make_obs(), make_info(target=target)
    keys = jax.random.split(jax.random.PRNGKey(5), n)
    rec = jax.vmap(lambda k: decide(k, obs, info, params, pipeline.ScoreParams(), jnp.int32(4), jnp.int32(2)))(keys)
    return np.asarray(rec.candidates[:, 0]), np.asarray(rec.candidates[:, 1]), np.asarray(obs.position)


def test_noop_reflection_returns_the_plan_exactly_while_neutral_shortens_steps():
    first, refined, pos = _refine_many(SurrogateParams(**proposers.REFLECTION_NOOP))
    np.testing.assert_array_equal(refined, first)                      # to the bit, every candidate
    first_n, refined_n, _ = _refine_many(SurrogateParams(**proposers.REFLECTION_NEUTRAL))
    np.testing.assert_array_equal(first_n, first)                      # the same Explore draws
    step0 = np.linalg.norm(first_n - pos, axis=-1)
    step1 = np.linalg.norm(refined_n - pos, axis=-1)
    # the anchored mean of the plan and a fresh draw (anchor 0.5) is shorter than either, on average
    # (measured: 7.83 m against 8.38 m over these 1,600 calls; the standard error of the means is ~0.1 m)
    assert step1.mean() < 0.97 * step0.mean(), (step0.mean(), step1.mean())
    assert not np.allclose(refined_n, first_n)


def test_candidate_correlation_repeats_the_first_call():
    base, _, _ = _refine_many(SurrogateParams())
    zero, _, _ = _refine_many(SurrogateParams(candidate_correlation=0.0))
    np.testing.assert_array_equal(zero, base)                          # 0: the old, independent calls
    full, _, _ = _refine_many(SurrogateParams(candidate_correlation=1.0))
    np.testing.assert_array_equal(full[:, :1], base[:, :1])            # call 0 never depends on the knob
    np.testing.assert_array_equal(full, np.repeat(full[:, :1], 4, axis=1))
    half, _, _ = _refine_many(SurrogateParams(candidate_correlation=0.5))
    copies = np.all(half[:, 1:] == half[:, :1], axis=-1)               # (n, 3): call i repeats call 0
    # a copy with probability 0.5 (an independent draw never lands on call 0's answer exactly); 1,200 calls
    assert abs(copies.mean() - 0.5) < 0.06, copies.mean()
    assert np.all(half[:, 1:][~copies] != np.broadcast_to(half[:, :1], half[:, 1:].shape)[~copies])


def test_noise_free_correction_aims_at_the_visible_target():
    obs, info = make_obs(), make_info(distractors=((0.0, -50.0, 10.0),))
    params = SurrogateParams(p_correct=1.0, refine_noise_scale=0.0, down_bias=0.0, p_confuse=0.0,
                             bearing_noise=2.0)
    rec = decide(jax.random.PRNGKey(1), obs, info, params, pipeline.ScoreParams(), jnp.int32(4), jnp.int32(2))
    step = np.asarray(rec.candidates[1]) - np.asarray(obs.position)
    direction = step / np.linalg.norm(step, axis=-1, keepdims=True)
    np.testing.assert_allclose(direction, np.tile([1.0, 0, 0], (4, 1)), atol=1e-4)
    # Explore (noise 2 rad) scatters; the corrected round does not.
    assert np.ptp(np.asarray(rec.candidates[0])[:, 1]) > 1.0


def test_downward_bias_and_the_safety_notice():
    obs, info = make_obs(), make_info(target=(500.0, 0, 10.0))   # target out of sight: blind flight
    keys = jax.random.split(jax.random.PRNGKey(2), 2000)
    params = SurrogateParams(down_bias=2.0, notice_factor=0.25)

    def mean_drop(vlm):
        cands, _ = jax.vmap(lambda k: vlm.propose(k, obs, info, params))(keys)
        return float(obs.position[2] - jnp.mean(cands[:, 2]))

    np.testing.assert_allclose(mean_drop(SurrogateVLM(safety_notice=False, perception="range")), 2.0, rtol=0.1)
    np.testing.assert_allclose(mean_drop(SurrogateVLM(safety_notice=True, perception="range")), 0.5, rtol=0.1)


def test_confusion_probability_with_a_visible_lookalike():
    obs = make_obs()
    info = make_info(target=(20.0, 0, 10.0), distractors=((0.0, 20.0, 10.0),))
    params = SurrogateParams(p_confuse=0.3, bearing_noise=0.0, down_bias=0.0)
    keys = jax.random.split(jax.random.PRNGKey(4), 4000)
    cands, _ = jax.vmap(lambda k: SURROGATE.propose(k, obs, info, params))(keys)
    toward_distractor = np.asarray(cands[:, 1] > 1.0).mean()
    np.testing.assert_allclose(toward_distractor, 0.3, atol=0.03)


def test_blind_surrogate_follows_the_hint():
    obs = make_obs(hint=proposers.HINT_LEFT, yaw=0.0)
    info = make_info(target=(500.0, 0, 10.0), distractors=((500.0, 9.0, 10.0),))
    params = SurrogateParams(p_follow_hint=1.0, down_bias=0.0)
    cand, _ = SURROGATE.propose(jax.random.PRNGKey(0), obs, info, params)
    step = np.asarray(cand - obs.position)
    assert step[1] > 0 and abs(step[0]) < 1e-4          # left of a UAV heading +x is +y


def test_baselines():
    obs, info = make_obs(), make_info(target=(100.0, 0, 10.0))
    bp = proposers.BaselineParams()
    cand, _ = proposers.StraightToGoal().propose(jax.random.PRNGKey(0), obs, info, bp)
    np.testing.assert_allclose(cand, [15.0, 0, 10.0], atol=1e-5)
    cand, _ = proposers.FixedActionProposer().propose(jax.random.PRNGKey(0), obs.replace(step=jnp.int32(3)),
                                                      info, bp)
    np.testing.assert_allclose(cand, [5.0, 0, 10.0], atol=1e-5)          # no hint: cruise 5 m ahead
    cand, _ = proposers.FixedActionProposer().propose(
        jax.random.PRNGKey(0), obs.replace(step=jnp.int32(3), hint=jnp.int32(proposers.HINT_TAKEOFF)), info, bp)
    np.testing.assert_allclose(cand, [0.0, 0, 15.0], atol=1e-5)
    cands, _ = jax.vmap(lambda k: proposers.RandomProposer().propose(k, obs, info, bp))(
        jax.random.split(jax.random.PRNGKey(0), 500))
    lengths = np.linalg.norm(np.asarray(cands - obs.position), axis=-1)
    assert lengths.max() <= 15.0 + 1e-4 and np.ptp(np.asarray(cands)[:, 2]) > 10


class ScriptedHost:
    """A host proposer returning fixed answers; records how many episodes each call saw."""

    name, jax_native = "scripted", False

    def __init__(self):
        self.batch_sizes = []

    def propose_batch(self, obs, n):
        self.batch_sizes.append(len(obs["position"]))
        b = len(obs["position"])
        offsets = np.stack([np.array([5.0 * (i + 1), 0, 0]) for i in range(n)])
        return obs["position"][:, None, :] + offsets[None], np.full((b, n), 100)

    def refine_batch(self, obs, candidates, round_index):
        self.batch_sizes.append(len(candidates))
        return candidates + np.array([0.0, 1.0, 0.0]), np.full(candidates.shape[:2], 50)


def test_host_proposer_sees_the_whole_batch_and_is_scored_like_jax():
    b = 6
    obs = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), make_obs())
    host = ScriptedHost()
    obs_host = {
        k: np.asarray(getattr(obs, k)) for k in ("position", "yaw", "depth", "step", "hint", "bearing")}
    goal = jnp.tile(jnp.array([100.0, 0, 10.0]), (b, 1))
    config = pipeline.PipelineConfig(p_max=4, s_max=3)
    rec = pipeline.explore_refine_select_host(host, obs_host, obs, goal, pipeline.ScoreParams(), 3, 2, config,
                                              pipeline.make_select(config))
    assert host.batch_sizes == [b, b]
    np.testing.assert_array_equal(rec.tokens, np.full(b, 3 * 100 + 3 * 50))
    assert rec.candidates.shape == (b, 3, 4, 3)
    np.testing.assert_array_equal(rec.chosen, np.full(b, 2))   # the longest step wins under the paper's score
    np.testing.assert_allclose(rec.waypoint[0], [15.0, 1.0, 10.0])
