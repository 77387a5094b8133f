"""The `ttsjax` command line (argparse only): `run`, `sweep`, `rescore`, `scene ...`.

  app.py      build_parser, main          common.py   CliError, setup_jax, small argument parsers
  run.py      `ttsjax run` (flags from RunOptions)   sweep.py   `ttsjax sweep`   rescore.py   `ttsjax rescore`
  scene.py    `ttsjax scene list|show|export|validate`   episodes.py   `ttsjax episodes generate`
"""

from ttsjax.cli.app import main
from ttsjax.cli.common import CliError

__all__ = ["CliError", "main"]
