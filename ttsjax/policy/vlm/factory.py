"""The host proposer that a run's options ask for (`--vlm openai` / `--vlm replay`), shared by `ttsjax run` and
`ttsjax sweep`. Missing settings raise ValueError (the evaluation layer's SettingsError is a ValueError too; this
layer sits below it)."""

from __future__ import annotations

from pathlib import Path

DEFAULT_BASE_URL = "http://127.0.0.1:8000/v1"   # RunOptions.base_url's default (one place each layer reads)


def base_urls(options) -> list[str]:
    """The server URLs of `options.base_url`: a list (`--base-url` given N times), one string (a grid's value,
    a `RunOptions`), or None (not given: the default)."""
    urls = getattr(options, "base_url", None)
    if urls is None:
        return [DEFAULT_BASE_URL]
    return [urls] if isinstance(urls, str) else [str(u) for u in urls]


def host_proposer(options, run_dir=None, episodes=None):
    """The `HostProposer` that `options` (anything with the `RunOptions` attributes: an argparse namespace,
    a `RunOptions`) asks for, or None (no vlm: the JAX-native proposer runs). `run_dir`: the run's results
    folder, where the record goes by default; `episodes`: the run's episodes (those of a file of your own are
    not found by their id's split)."""
    from ttsjax.policy.vlm.proposer import OpenAIProposer, ReplayProposer

    kind = getattr(options, "vlm", None)
    if kind is None:
        return None
    notice = not getattr(options, "no_safety_notice", False)
    seed = getattr(options, "seed", 0)
    if kind == "replay":
        if not options.replay:
            raise ValueError("--vlm replay needs --replay PATH (a record written with --record)")
        return ReplayProposer(options.replay, match=options.replay_match, episodes=episodes)
    if not options.model:
        raise ValueError("--vlm openai needs --model (the model name the server serves)")
    record, fresh = options.record, False
    if record is None and run_dir is not None:
        # the run's own record: --overwrite replaces the run, so its record too (an explicit --record is kept)
        record, fresh = Path(run_dir) / "vlm_calls.jsonl.gz", bool(getattr(options, "overwrite", False))
    return OpenAIProposer(base_urls(options), options.model, api_key_env=options.api_key_env,
                          max_concurrency=options.max_concurrency, timeout=options.timeout,
                          max_retries=options.max_retries, temperature=options.temperature,
                          max_tokens=options.max_tokens, record=record,
                          fresh_record=fresh, image_source=options.image_source,
                          image_size=options.image_size, safety_notice=notice, seed=seed, episodes=episodes)
