"""ttsjax: a JAX-accelerated batch evaluator for test-time-scaled vision-language navigation of UAVs.

Public surface (import the modules; names inside them are stable):
  ttsjax.scoring    score, select, ScoreTerms, Selection, SAFETY_MODES, GOAL_MODES, noisy_goal
  ttsjax.pipeline   explore_refine_select, PipelineConfig, ScoreParams, DecisionRecord
  ttsjax.proposers  SurrogateVLM, SurrogateParams, RandomProposer, FixedActionProposer, StraightToGoal,
                    HostProposer, Observation, EpisodeInfo, make_proposer
  ttsjax.evaluate   evaluate, Evaluator, EvalConfig, EvalParams
  ttsjax.metrics    compute_metrics, METRICS, EpisodeRecord
  ttsjax.results    RunWriter, read_run
  ttsjax.episodes   load_split, Episode, SPLITS;  ttsjax.maps  load_map, list_maps
  ttsjax.depth      make_depth_fn, camera_frames, VIEW_NAMES;  ttsjax.collision  first_collision
  ttsjax.flight     make_flight, UAVState;  ttsjax.quadrotor  QuadParams, ControllerGains
"""

__version__ = "0.1.0"
