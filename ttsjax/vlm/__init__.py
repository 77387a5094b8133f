"""Real VLMs in the loop: an OpenAI-compatible client, prompts, tolerant parsing, record and replay.

  ttsjax.vlm.client    ChatClient, Call, Completion, WAYPOINT_SCHEMA
  ttsjax.vlm.prompts   first_messages, refine_messages, body_to_world, world_to_body
  ttsjax.vlm.parse     parse_waypoint, Counters, CAP, REASONS
  ttsjax.vlm.store     RecordWriter, read_records, request_key, ReplayMissing
  ttsjax.vlm.proposer  OpenAIProposer, ReplayProposer, estimate_cost
  ttsjax.vlm.cli_args  add_vlm_arguments, host_proposer_from_args
See docs/vlm.md.
"""
