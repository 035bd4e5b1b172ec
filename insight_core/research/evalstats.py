"""From per-fold predictions to the results document: metric rows, Wilcoxon tests, real-time.

The row and timeline functions take the decode-failure rule (`decode_failed_asks`: a step whose action failed
to decode counts as flagged for every method, as deployed; False: the methods' own flags, as in
the paper, whose policy has no such steps).

Rows: one per method x test labels, with `per_fold` (metric -> list over folds), `mean` and
`std` (population std over folds, NaN folds skipped) and `pooled` (metrics of the summed
confusion matrix over folds). Wilcoxon: paired two-sided signed-rank test across folds between
each INSIGHT model and each baseline (CP and the trivial baselines), per test labels and metric
(p = 1 when every paired difference is 0). NaN values are written to JSON as null.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import numpy as np
from scipy.stats import wilcoxon

from insight_core.research.eval_config import BASELINES, TEST_LABELS, train_labels
from insight_core.research.fold_store import FoldPredictions
from insight_core.research.metrics import (
    CLASSIFICATION,
    RANKING,
    REALTIME,
    classification,
    from_confusion,
    realtime,
)

COUNTS = ("tp", "fp", "fn", "tn")


def test_set(
    fold: FoldPredictions, method: str, labels: str, decode_failed_asks: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(y_true, flags, scores) of one method on one fold's test set under strong or weak labels."""
    ys, preds, scores = [], [], []
    all_flags = fold.flags(method, decode_failed_asks)
    for ep, (score, _), flags in zip(fold.test, fold.outputs[method], all_flags):
        if labels == "strong":
            keep = ep.labels >= 0
            ys.append(ep.labels[keep])
            preds.append(flags[keep])
            scores.append(score[keep])
        elif ep.outcome in (0, 1):
            ys.append([ep.outcome])
            preds.append([flags.any()])
            scores.append([score.max()])

    def cat(parts: list, dt: type) -> np.ndarray:
        return np.concatenate(parts).astype(dt) if parts else np.zeros(0, dt)

    return cat(ys, np.int64), cat(preds, bool), cat(scores, np.float64)


def _summary(per_fold: dict[str, list[float]]) -> tuple[dict[str, float], dict[str, float]]:
    mean, std = {}, {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN metrics stay NaN
        for k, v in per_fold.items():
            a = np.asarray(v, dtype=np.float64)
            mean[k], std[k] = float(np.nanmean(a)), float(np.nanstd(a))
    return mean, std


def metric_rows(
    folds: Sequence[FoldPredictions], methods: Sequence[str], decode_failed_asks: bool = True
) -> list[dict]:
    rows = []
    for method in methods:
        for labels in TEST_LABELS:
            per_fold: dict[str, list[float]] = {k: [] for k in (*CLASSIFICATION, *RANKING, *COUNTS, "n")}
            for fold in folds:
                y, pred, score = test_set(fold, method, labels, decode_failed_asks)
                m = classification(y, pred, score) if y.size else {}
                for k in per_fold:
                    per_fold[k].append(float(y.size) if k == "n" else m.get(k, math.nan))
            mean, std = _summary(per_fold)
            pooled = {k: int(np.nansum(per_fold[k])) for k in COUNTS}
            rows.append(
                {
                    "method": method,
                    "train_labels": train_labels(method),
                    "test_labels": labels,
                    "per_fold": per_fold,
                    "mean": mean,
                    "std": std,
                    "pooled": {**from_confusion(pooled), **pooled},
                }
            )
    return rows


def stars(p: float) -> str:
    """The paper's marks: ** p < 0.01, * p < 0.05."""
    return "" if math.isnan(p) else "**" if p < 0.01 else "*" if p < 0.05 else ""


def paired_wilcoxon(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, int]:
    """(statistic, two-sided p, pairs used) over the folds where both values are known."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    ok = ~(np.isnan(x) | np.isnan(y))
    d = x[ok] - y[ok]
    if d.size == 0:
        return math.nan, math.nan, 0
    if np.all(d == 0):
        return 0.0, 1.0, int(d.size)
    res = wilcoxon(x[ok], y[ok], alternative="two-sided")
    return float(res.statistic), float(res.pvalue), int(d.size)


def wilcoxon_tests(rows: Sequence[dict]) -> list[dict]:
    by_key = {(r["method"], r["test_labels"]): r for r in rows}
    ours = [m for m, _ in by_key if m.startswith("insight-")]
    baselines = [m for m, _ in by_key if m.startswith("cp-") or m in BASELINES]
    tests = []
    for labels in TEST_LABELS:
        for a in dict.fromkeys(ours):
            for b in dict.fromkeys(baselines):
                for metric in (*CLASSIFICATION, *RANKING):
                    fa = by_key[(a, labels)]["per_fold"][metric]
                    fb = by_key[(b, labels)]["per_fold"][metric]
                    stat, p, n = paired_wilcoxon(fa, fb)
                    tests.append(
                        {
                            "test_labels": labels,
                            "metric": metric,
                            "method": a,
                            "baseline": b,
                            "statistic": stat,
                            "p_value": p,
                            "n_folds": n,
                            "stars": stars(p),
                        }
                    )
    return tests


def realtime_rows(
    folds: Sequence[FoldPredictions], methods: Sequence[str], decode_failed_asks: bool = True
) -> list[dict]:
    rows = []
    for method in methods:
        per_fold: dict[str, list[float]] = {k: [] for k in REALTIME}
        for fold in folds:
            flags = fold.flags(method, decode_failed_asks)
            eps = [(f, ep.outcome) for ep, f in zip(fold.test, flags)]
            m = realtime([f for f, _ in eps], [o for _, o in eps])
            for k in REALTIME:
                per_fold[k].append(m[k])
        mean, std = _summary(per_fold)
        rows.append(
            {
                "method": method,
                "train_labels": train_labels(method),
                "per_fold": per_fold,
                "mean": mean,
                "std": std,
            }
        )
    return rows


def timeline(
    folds: Sequence[FoldPredictions], episode_id: str | None, decode_failed_asks: bool = True
) -> dict | None:
    """One test episode's per-step view (default: the first failed test episode of fold 0)."""
    for fold in folds:
        for i, ep in enumerate(fold.test):
            if (episode_id is None and ep.outcome == 1) or ep.episode_id == episode_id:
                return {
                    "episode_id": ep.episode_id,
                    "fold": fold.fold,
                    "outcome": ep.outcome,
                    "step_index": [s.index for s in ep.steps],
                    "features_mean": [s.features.mean(axis=0).tolist() for s in ep.steps],
                    "labels": ep.labels.tolist(),
                    "decode_failed": [s.decode_failed for s in ep.steps],
                    "methods": {
                        m: {
                            "score": out[i][0].tolist(),
                            "flags": fold.flags(m, decode_failed_asks)[i].tolist(),
                            "threshold": fold.thresholds[m],
                        }
                        for m, out in fold.outputs.items()
                    },
                }
        if episode_id is None:  # fold 0 has no failed episode: its first episode
            return timeline(folds, fold.test[0].episode_id, decode_failed_asks) if fold.test else None
    return None


def jsonable(obj):
    """NaN/inf -> None, numpy scalars -> Python, recursively (strict JSON)."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
