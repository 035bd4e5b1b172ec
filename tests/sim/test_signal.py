"""The feature-signal table: means by label and single-feature AUROC against scipy's U statistic."""

from __future__ import annotations

import numpy as np

from insight_core.contract import DEFAULT_CONTRACT
from insight_core.research.records import EpisodeRecord, RolloutDataset, StepRecord
from insight_sim.signal import signal_table


def dataset(entropies: list[float], labels: list[int], failed: list[bool]) -> RolloutDataset:
    steps = []
    for i, (h, y, f) in enumerate(zip(entropies, labels, failed)):
        feats = np.tile(np.array([[0.1, 0.5, h, -0.2]], dtype=np.float32), (3, 1))
        steps.append(StepRecord(index=i, features=feats, label=y, decode_failed=f))
    ep = EpisodeRecord(episode_id="e0", robot_id="r", task="t", split="s", outcome=1, policy_id="p",
                       steps=tuple(steps))
    return RolloutDataset(DEFAULT_CONTRACT, (ep,), {})


def test_perfectly_separating_feature_has_auroc_one_and_constant_ones_one_half() -> None:
    table = signal_table(dataset([3.0, 2.5, 0.5, 0.2], [1, 1, 0, 0], [False] * 4))
    assert table["features"]["entropy"]["auroc"] == 1.0
    assert table["features"]["entropy"]["mean_help"] == 2.75
    assert table["features"]["au"]["auroc"] == 0.5  # identical everywhere: ties only


def test_lower_on_help_steps_gives_auroc_below_one_half_and_failures_are_left_out() -> None:
    # The decode-failed step would otherwise break the perfect ordering.
    table = signal_table(dataset([0.1, 0.2, 2.0, 3.0, 9.0], [1, 1, 0, 0, 1], [False] * 4 + [True]))
    assert table["features"]["entropy"]["auroc"] == 0.0
    assert table["steps_compared"] == 4 and table["decode_failed_steps"] == 1
