"""Episode-level splits of the protocol: shuffled folds, and validation stratified by outcome;
the project's own (numpy, seeded) and the official release's (scikit-learn, seeds 42 / 42 + fold).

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


# The official release's splits: scikit-learn KFold over episodes, then a stratified 12% validation.
RELEASE_SEED = 42


def release_folds(n_episodes: int, n_folds: int = 10) -> list[np.ndarray]:
    """The release's test folds: `KFold(n_folds, shuffle=True, random_state=42)` over episodes."""
    from sklearn.model_selection import KFold

    if not isinstance(n_folds, int) or n_folds < 2:
        raise InsightError("folds", "an integer >= 2", n_folds)
    if n_episodes < n_folds:
        raise InsightError("folds", f"at most the number of episodes ({n_episodes})", n_folds)
    kf = KFold(n_splits=n_folds, shuffle=True, random_state=RELEASE_SEED)
    return [np.sort(test) for _, test in kf.split(np.zeros(n_episodes))]


def release_validation(
    outcomes: np.ndarray, fold: int, fraction: float = 0.12
) -> tuple[np.ndarray, np.ndarray]:
    """(train, validation) indices of fold `fold`'s training episodes as the release draws them:
    `StratifiedShuffleSplit(test_size=fraction, random_state=42 + fold)` by episode outcome."""
    from sklearn.model_selection import StratifiedShuffleSplit

    values, counts = np.unique(outcomes, return_counts=True)
    if values.size < 2 or counts.min() < 2:
        raise InsightError(
            "outcomes",
            "at least two training episodes of each outcome (the release's stratified validation split)",
            dict(zip(values.tolist(), counts.tolist())),
        )
    sss = StratifiedShuffleSplit(n_splits=1, test_size=fraction, random_state=RELEASE_SEED + fold)
    train, val = next(sss.split(np.zeros(outcomes.size), outcomes))
    return np.sort(train), np.sort(val)
