"""The `ttsjax` command line (argparse only): `run`, `sweep`, `rescore`, `scene ...`."""

from ttsjax.cli.app import CliError, main

__all__ = ["CliError", "main"]
