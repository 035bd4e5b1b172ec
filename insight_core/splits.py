"""Episode-level splits of the protocol: shuffled folds, and validation stratified by outcome.

Steps of one episode never cross a split: everything here indexes episodes.
"""

from __future__ import annotations

import numpy as np

from insight_core.errors import InsightError


def episode_folds(n_episodes: int, n_folds: int, seed: int) -> list[np.ndarray]:
    """`n_folds` disjoint test index arrays covering 0..n-1, from one shuffle under `seed`."""
    if not isinstance(n_folds, int) or n_folds < 2:
        raise InsightError("folds", "an integer >= 2", n_folds)
    if n_episodes < n_folds:
        raise InsightError("folds", f"at most the number of episodes ({n_episodes})", n_folds)
    order = np.random.default_rng(seed).permutation(n_episodes)
    return [np.sort(part) for part in np.array_split(order, n_folds)]


def stratified_split(outcomes: np.ndarray, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, validation) indices; each outcome stratum gives round(fraction * size) episodes.

    With `fraction` > 0 every stratum of at least two episodes gives at least one, so the
    validation split holds both outcomes whenever the data does.
    """
    if not 0 <= fraction < 1:
        raise InsightError("val_fraction", "a number in [0, 1)", fraction)
    rng = np.random.default_rng(seed)
    val: list[int] = []
    for value in np.unique(outcomes):
        members = rng.permutation(np.flatnonzero(outcomes == value))
        k = int(round(fraction * members.size))
        if fraction > 0 and members.size >= 2:
            k = max(k, 1)
        val.extend(members[:k].tolist())
    val_idx = np.sort(np.array(val, dtype=np.int64))
    train_idx = np.setdiff1d(np.arange(outcomes.size), val_idx)
    return train_idx, val_idx
