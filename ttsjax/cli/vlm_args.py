"""The real-VLM flags of `ttsjax run` (`--vlm`, `--model`, ...), generated from the `group="vlm"` fields of
`RunOptions`; the host proposer they ask for is built by `ttsjax.policy.vlm.factory.host_proposer`."""

from __future__ import annotations

import argparse

from ttsjax.cli.common import add_option_arguments
from ttsjax.evaluation.options import OPTIONS


def add_vlm_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("real VLM (docs/vlm.md)")
    add_option_arguments(group, [o for o in OPTIONS.values() if o.cli and o.group == "vlm"])
