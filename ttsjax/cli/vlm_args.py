"""Command-line options of a real VLM for `ttsjax run` (wired in `ttsjax/cli.py`)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_vlm_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("real VLM (docs/vlm.md)")
    g.add_argument("--vlm", choices=["openai", "replay"], default=None,
                   help="answer with a real VLM: an OpenAI-compatible server, or a replay of a record")
    g.add_argument("--base-url", default="http://127.0.0.1:8000/v1", help="server URL, e.g. http://host:8000/v1")
    g.add_argument("--model", default=None, help="model name as the server knows it")
    g.add_argument("--api-key-env", default="OPENAI_API_KEY", help="environment variable holding the API key")
    g.add_argument("--max-concurrency", type=int, default=8, help="HTTP requests in flight at most")
    g.add_argument("--timeout", type=float, default=60.0, help="socket timeout per request, seconds")
    g.add_argument("--max-retries", type=int, default=4, help="retries on 429/5xx/timeouts/connection errors")
    g.add_argument("--temperature", type=float, default=0.7)
    g.add_argument("--max-tokens", type=int, default=256, help="completion tokens per reply at most")
    g.add_argument("--image-source", choices=["auto", "rgb", "depth"], default="auto",
                   help="rgb (MuJoCo renderer, needs GL), depth (grayscale depth views), auto")
    g.add_argument("--image-size", type=int, default=256, help="rendered view size, pixels (square)")
    g.add_argument("--record", default=None,
                   help="append every call and reply to this JSONL(.gz) (default with --vlm openai: "
                        "<run folder>/vlm_calls.jsonl.gz)")
    g.add_argument("--replay", default=None, help="record to answer from (--vlm replay)")
    g.add_argument("--replay-match", choices=["request", "call"], default="request",
                   help="request: rebuild requests bit-for-bit; call: match by episode/step/round (no GL)")


def host_proposer_from_args(args, run_dir=None):
    """The `HostProposer` the options ask for, or None (no --vlm: the JAX-native proposer runs).
    `run_dir`: the run's results folder, where the record goes by default."""
    from ttsjax.policy.vlm.proposer import OpenAIProposer, ReplayProposer

    kind = getattr(args, "vlm", None)
    if kind is None:
        return None
    notice = not getattr(args, "no_safety_notice", False)
    seed = getattr(args, "seed", 0)
    if kind == "replay":
        if not args.replay:
            raise SystemExit("--vlm replay needs --replay PATH (a record written with --record)")
        return ReplayProposer(args.replay, match=args.replay_match)
    if not args.model:
        raise SystemExit("--vlm openai needs --model (the model name the server serves)")
    record = args.record
    if record is None and run_dir is not None:
        record = Path(run_dir) / "vlm_calls.jsonl.gz"
    return OpenAIProposer(args.base_url, args.model, api_key_env=args.api_key_env,
                          max_concurrency=args.max_concurrency, timeout=args.timeout, max_retries=args.max_retries,
                          temperature=args.temperature, max_tokens=args.max_tokens, record=record,
                          image_source=args.image_source, image_size=args.image_size, safety_notice=notice,
                          seed=seed)
