"""The strong-label annotator's rule, case by case."""

from __future__ import annotations

import pytest

from insight_sim.labels import MIN_PROGRESS, ProgressAnnotator


@pytest.mark.parametrize(
    ("history", "expected"),
    [
        # (potentials of each executed chunk, solved after it) -> labels
        ([([-0.5, -0.4], False)], [0]),  # closer than ever by 10 cm: progress
        ([([-0.5, -0.5 + MIN_PROGRESS / 2], False)], [1]),  # under 1 cm: no progress
        ([([-0.6], False)], [1]),  # moved away
        ([([-0.3], False), ([-0.45], False), ([-0.31], False)], [0, 1, 1]),  # back over covered ground
        ([([-0.3], False), ([-0.3], True)], [0, 0]),  # the step that solves it is not a help step
        ([([-0.3], True), ([-0.9], False)], [0, 0]),  # after success nothing is a help step
        ([([], False)], [1]),  # nothing executed
    ],
)
def test_progress_rule(history, expected) -> None:
    annotator = ProgressAnnotator(start_potential=-0.5)
    assert [annotator.label(p, solved) for p, solved in history] == expected
