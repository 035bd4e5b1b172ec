"""Where the shipped default model lives: the one lookup every `--model` default goes through.

Until a default model ships (the reference-benchmark issue), there is none and commands that need
a model ask for `--model CKPT`.
"""

from __future__ import annotations

from pathlib import Path


def default_model_path() -> Path | None:
    """The shipped default checkpoint folder, or None while no default model ships."""
    return None
