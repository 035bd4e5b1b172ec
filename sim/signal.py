"""Is the uncertainty signal in the benchmark real? Per setting, how help steps' features differ.

For every step the token features are averaged over its action tokens (AU, EU, entropy, logp;
the trimmed `[T, 4]` array the models read). Per setting and feature this reports the mean over
help-labelled and over other steps, and the AUROC of that single feature for telling them apart
(the Mann-Whitney U statistic divided by n_help * n_other; 0.5 means no signal, and an AUROC
below 0.5 means the feature is lower on help steps). Decode-failed steps are counted separately
and left out of the comparison, since their label follows from the failure itself.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import mannwhitneyu

from insight_core.research.records import RolloutDataset


def step_means(ds: RolloutDataset) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 4) mean features per step, (N,) labels, (N,) decode-failed flags."""
    feats, labels, failed = [], [], []
    for ep in ds.episodes:
        for s in ep.steps:
            feats.append(s.features.mean(axis=0))
            labels.append(s.label)
            failed.append(s.decode_failed)
    return np.asarray(feats), np.asarray(labels), np.asarray(failed, dtype=bool)


def signal_table(ds: RolloutDataset) -> dict:
    """Feature means by label and single-feature AUROC (help vs not) of one dataset."""
    x, y, failed = step_means(ds)
    keep = (~failed) & (y >= 0)
    x, y = x[keep], y[keep]
    out: dict = {"steps_compared": int(keep.sum()), "decode_failed_steps": int(failed.sum()),
                 "help_steps": int((y == 1).sum()), "features": {}}
    for j, name in enumerate(ds.contract.feature_names):
        help_, other = x[y == 1, j], x[y == 0, j]
        row = {"mean_help": float(help_.mean()) if help_.size else None,
               "mean_other": float(other.mean()) if other.size else None,
               "auroc": None, "p_value": None}
        if help_.size and other.size:
            test = mannwhitneyu(help_, other, alternative="two-sided")
            row["auroc"] = float(test.statistic / (help_.size * other.size))
            row["p_value"] = float(test.pvalue)
        out["features"][name] = row
    return out


def setting_figures(ds: RolloutDataset) -> dict:
    """What a build records per setting beside its success rates: FAST tokens per step, decode
    failures and the single-feature signal (`signal_table`).

    A step's token count is its trimmed feature rows (the FAST tokens the models read), over all
    steps and over the steps that decoded.
    """
    lengths = np.asarray([s.features.shape[0] for ep in ds.episodes for s in ep.steps])
    failed = np.asarray([s.decode_failed for ep in ds.episodes for s in ep.steps], dtype=bool)

    def spread(v: np.ndarray) -> dict:
        if not v.size:
            return {"steps": 0, **dict.fromkeys(("median", "p10", "p90", "mean", "min", "max"))}
        return {"steps": int(v.size), "median": float(np.median(v)), "p10": float(np.percentile(v, 10)),
                "p90": float(np.percentile(v, 90)), "mean": float(v.mean()), "min": int(v.min()),
                "max": int(v.max())}

    return {
        "fast_tokens_per_step": spread(lengths),
        "fast_tokens_per_decoded_step": spread(lengths[~failed]),
        "decode_failed_share": float(failed.mean()) if failed.size else None,
        "signal": signal_table(ds),
    }
