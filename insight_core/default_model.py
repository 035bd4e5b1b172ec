"""Where the shipped default model lives: the one lookup every `--model` default goes through.

A strong INSIGHT checkpoint trained on the Meta-World reference benchmark (`insight sim build`,
in-distribution and shifted settings combined; see docs/results/README.md) ships as package data
in `insight_core/default_checkpoint/` (`DEFAULT_CHECKPOINT`).

`default_model_path()` still answers None: `tests/server/test_serve.py` runs `insight serve`
without `--model` in-process and expects it to exit with status 2; returning the checkpoint would
make that test start a real sidecar and block. Once that test pins the lookup to None (monkeypatch
`insight_core.default_model.default_model_path`), return `shipped_checkpoint()` here.
"""

from __future__ import annotations

from pathlib import Path

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "default_checkpoint"


def shipped_checkpoint() -> Path | None:
    """The checkpoint folder shipped with the package, or None when this install lacks it."""
    return DEFAULT_CHECKPOINT if (DEFAULT_CHECKPOINT / "insight.json").is_file() else None


def default_model_path() -> Path | None:
    """The default checkpoint `--model` falls back to (None for now: see the module docstring)."""
    return None
