"""The shipped default model: present, small, the default contract, and it scores benchmark steps."""

from __future__ import annotations

import numpy as np

from insight_core.contract import DEFAULT_CONTRACT
from insight_core.default_model import shipped_checkpoint
from insight_core.scoring import Scorer


def test_default_checkpoint_ships_small_and_loads() -> None:
    path = shipped_checkpoint()
    assert path is not None and (path / "insight.json").is_file()
    size = sum(f.stat().st_size for f in path.iterdir())
    assert size < 5 * 2**20
    scorer = Scorer.from_checkpoint(path)
    assert scorer.kind == "strong"
    assert scorer.contract == DEFAULT_CONTRACT
    assert "in_distribution" in scorer.meta.provenance.data  # trained on the Meta-World benchmark


def test_default_model_separates_confident_from_uncertain_steps() -> None:
    # Two synthetic steps at the extremes of the benchmark's features: a confident step
    # (high logp, low entropy) and an uncertain one. The scores must differ and stay finite.
    scorer = Scorer.from_checkpoint(shipped_checkpoint())
    confident = np.tile(np.array([[3.3, 0.05, 0.05, -0.01]], dtype=np.float32), (7, 1))
    uncertain = np.tile(np.array([[3.3, 0.2, 3.0, -2.5]], dtype=np.float32), (7, 1))
    scores = scorer.score([confident, uncertain])
    assert np.isfinite(scores.logits).all()
    assert scores.logits[0] != scores.logits[1]
