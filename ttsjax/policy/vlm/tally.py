"""A run's VLM counts (calls, replies, fallbacks per reason, usage, tokens), computed from its call record.

Computed from the record rather than kept in memory, so they cover every session of a run (a kill, a
`--resume`) and agree with the record by construction. Which calls count: for each call identity (episode id,
step, phase, round, candidate index) the last one recorded, since an interrupted batch is rerun after a
resume and its calls are answered again; only the episodes given (those in the results: uncommitted
episodes are redone). A rerun that diverges from the killed one (temperature > 0 gives other replies) can
leave calls the final episode never made (a later step); they are counted too, a small overcount that only
a kill in the middle of a batch can cause.

`summarize(record, episode_ids) -> dict`:
  calls      logical calls;  responses  HTTP responses that answered them (a failed call has none);
  replies    candidates asked for (n per call);  fallbacks  replies that got the fallback (reason != "ok");
  reasons    {reason: replies} for every `parse.REASONS` (zeros included): "request_failed" for each of the
             n replies of a failed call, else `parse.parse_waypoint` of each reply text (the header's cap);
  phases     {"propose" | "refine": {reason: replies}};
  usage      {status: responses} for every `parse.USAGE_STATUSES`;
  tokens     {"prompt", "completion" (validated usage totals), "total" (sum of the per-candidate tokens the
             evaluator was given; equal to prompt + completion)};
  endpoints  {server URL: {"responses", "tokens": {"prompt", "completion", "total"}}}: who answered the counted
             responses (a record from before several servers: its header's base_url); they add up to
             `responses` and to `tokens` prompt and completion;
  episodes   how many episodes the calls belong to;  dropped  what the record reader skipped (a damaged tail).
"""

from __future__ import annotations

from ttsjax.policy.vlm import parse, store

PHASES = ("propose", "refine")


def _call_id(meta: dict) -> tuple:
    return (meta.get("episode_id"), meta.get("step"), meta.get("phase"), meta.get("round"), meta.get("index"))


def summarize(record: store.Record, episode_ids=None) -> dict:
    """The counts above for the calls of `episode_ids` (None: every episode in the record)."""
    cap = float((record.header or {}).get("cap", parse.CAP))
    latest = {}
    for rec in record.call_lines:
        if episode_ids is None or rec["meta"].get("episode_id") in episode_ids:
            latest[_call_id(rec["meta"])] = rec
    reasons = dict.fromkeys(parse.REASONS, 0)
    phases = {p: dict.fromkeys(parse.REASONS, 0) for p in PHASES}
    usage = dict.fromkeys(parse.USAGE_STATUSES, 0)
    responses = replies = prompt = completion = total = 0
    servers: dict = {}
    default_url = str((record.header or {}).get("base_url", "unknown"))
    for rec in latest.values():
        reply, n = rec["reply"], int(rec.get("request", {}).get("n", 1))
        phase = phases.setdefault(str(rec["meta"].get("phase")), dict.fromkeys(parse.REASONS, 0))
        texts = list(reply.get("texts") or [])
        for i in range(n):
            why = "request_failed" if reply.get("error") is not None else parse.parse_waypoint(
                texts[i] if i < len(texts) else "", cap).reason
            reasons[why] += 1
            phase[why] += 1
        replies += n
        who = list(reply.get("endpoints") or [])
        for i, resp in enumerate(reply.get("responses") or []):
            u = parse.parse_usage(resp.get("usage") if isinstance(resp, dict) else None)
            usage[u.status] += 1
            prompt, completion = prompt + u.prompt, completion + u.completion
            server = servers.setdefault(str(who[i] if i < len(who) and who[i] else default_url),
                                        {"responses": 0, "tokens": {"prompt": 0, "completion": 0, "total": 0}})
            server["responses"] += 1
            server["tokens"]["prompt"] += u.prompt
            server["tokens"]["completion"] += u.completion
            server["tokens"]["total"] += u.prompt + u.completion
        responses += len(reply.get("responses") or [])
        total += sum(t for t in reply.get("tokens") or [] if isinstance(t, int))
    return {"calls": len(latest), "responses": responses, "replies": replies,
            "fallbacks": replies - reasons["ok"], "reasons": reasons, "phases": phases, "usage": usage,
            "tokens": {"prompt": prompt, "completion": completion, "total": total}, "endpoints": servers,
            "episodes": len({k[0] for k in latest}), "dropped": list(record.dropped)}


def summarize_file(path, episode_ids=None) -> dict:
    """`summarize` of the record at `path`, with the path."""
    return {"record": str(path), **summarize(store.read_record(path), episode_ids)}
