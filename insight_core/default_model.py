"""Where the shipped default model lives: the one lookup every `--model` default goes through.

A strong INSIGHT checkpoint trained on the Meta-World reference benchmark (`insight sim build`,
in-distribution and shifted settings combined; see docs/results/README.md) ships as package data
in `insight_core/default_checkpoint/` (`DEFAULT_CHECKPOINT`).

`default_model_path()` is what every `--model` option falls back to: the shipped checkpoint, or
None in an install that lacks it (then commands that need a model ask for `--model CKPT`).
"""

from __future__ import annotations

from pathlib import Path

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "default_checkpoint"


def shipped_checkpoint() -> Path | None:
    """The checkpoint folder shipped with the package, or None when this install lacks it."""
    return DEFAULT_CHECKPOINT if (DEFAULT_CHECKPOINT / "insight.json").is_file() else None


def default_model_path() -> Path | None:
    """The default checkpoint `--model` falls back to: the shipped one, if this install has it."""
    return shipped_checkpoint()
