"""Where the committed data lives: `scenes/` at the repository root (maps, episode splits, model checkpoints)."""

from pathlib import Path

SCENES_DIR = Path(__file__).resolve().parents[2] / "scenes"
