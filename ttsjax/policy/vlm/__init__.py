"""Real VLMs in the loop: an OpenAI-compatible client, prompts, tolerant parsing, record and replay.

  ttsjax.policy.vlm.client    ChatClient, Call, Completion, WAYPOINT_SCHEMA
  ttsjax.policy.vlm.prompts   first_messages, refine_messages (frames: ttsjax.sim.frames)
  ttsjax.policy.vlm.parse     parse_waypoint, Counters, CAP, REASONS
  ttsjax.policy.vlm.store     RecordWriter, read_records, request_key, ReplayMissing
  ttsjax.policy.vlm.proposer  OpenAIProposer, ReplayProposer, estimate_cost
  ttsjax.policy.vlm.factory   host_proposer (the options -> OpenAIProposer / ReplayProposer)
See docs/vlm.md.
"""
