"""Real VLMs in the loop: an OpenAI-compatible client, prompts, tolerant parsing, record and replay.

  ttsjax.policy.vlm.client    ChatClient, Call, Completion, completion_of, WAYPOINT_SCHEMA
  ttsjax.policy.vlm.prompts   first_messages, refine_messages (frames: ttsjax.sim.frames)
  ttsjax.policy.vlm.parse     parse_waypoint, parse_usage, read_body, response_texts, Counters, CAP, REASONS
  ttsjax.policy.vlm.store     RecordWriter, read_record, repair, request_key, ReplayMissing
  ttsjax.policy.vlm.tally     summarize, summarize_file (a run's counts from its record)
  ttsjax.policy.vlm.proposer  OpenAIProposer, ReplayProposer, estimate_cost, cost_line
  ttsjax.policy.vlm.factory   host_proposer (the options -> OpenAIProposer / ReplayProposer)
See docs/vlm.md.
"""
