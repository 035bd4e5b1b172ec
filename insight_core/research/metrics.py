"""Offline and real-time help-trigger metrics, positive class = help / failure.

Classification: accuracy, precision, recall, F1 from a confusion matrix (0 when undefined; the
pooled rows need them from summed counts), ROC-AUC (ties count half) and PR-AUC as average
precision from scikit-learn (`roc_auc_score`, `average_precision_score`; NaN where undefined).
Real-time (whole episodes, `flags` per step): success purity, failure detection, flags per
episode by outcome, flag rates, time to first help (1-based) in failed episodes, also divided by
the episode's length.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

CLASSIFICATION = ("accuracy", "precision", "recall", "f1")
RANKING = ("roc_auc", "pr_auc")
REALTIME = (
    "success_purity",
    "failure_detection",
    "flags_per_success",
    "flags_per_failure",
    "flag_rate_success",
    "flag_rate_failure",
    "ttfh",
    "ttfh_normalized",
)


def confusion(y_true: np.ndarray, y_pred: np.ndarray) -> dict[str, int]:
    t, p = np.asarray(y_true).astype(bool), np.asarray(y_pred).astype(bool)
    return {
        "tp": int((t & p).sum()),
        "fp": int((~t & p).sum()),
        "fn": int((t & ~p).sum()),
        "tn": int((~t & ~p).sum()),
    }


def from_confusion(c: dict[str, int]) -> dict[str, float]:
    tp, fp, fn, tn = c["tp"], c["fp"], c["fn"], c["tn"]
    n = tp + fp + fn + tn
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"accuracy": (tp + tn) / n if n else 0.0, "precision": precision, "recall": recall, "f1": f1}


def roc_auc(y_true: np.ndarray, score: np.ndarray) -> float:
    """Area under the ROC curve; NaN when only one class is present."""
    from sklearn.metrics import roc_auc_score

    t = np.asarray(y_true).astype(bool)
    if t.all() or not t.any():
        return float("nan")
    return float(roc_auc_score(t, np.asarray(score, dtype=np.float64)))


def pr_auc(y_true: np.ndarray, score: np.ndarray) -> float:
    """Average precision (sum over recall steps of precision); NaN without positives."""
    from sklearn.metrics import average_precision_score

    t = np.asarray(y_true).astype(bool)
    if not t.any():
        return float("nan")
    return float(average_precision_score(t, np.asarray(score, dtype=np.float64)))


def classification(y_true: np.ndarray, y_pred: np.ndarray, score: np.ndarray | None) -> dict[str, float]:
    """All offline metrics of one test set, plus its confusion counts."""
    c = confusion(y_true, y_pred)
    out: dict[str, float] = {**from_confusion(c), **{k: float(v) for k, v in c.items()}}
    if score is not None:
        out["roc_auc"] = roc_auc(y_true, score)
        out["pr_auc"] = pr_auc(y_true, score)
    return out


def realtime(flags: Sequence[np.ndarray], outcomes: Sequence[int]) -> dict[str, float]:
    """Real-time metrics of whole episodes: `flags[e]` (S_e,) bool, outcome 1 failure / 0 success.

    Means over the episodes of each outcome; NaN where no episode qualifies (e.g. no failure
    was flagged, so there is no time to first help).
    """
    succ = [f for f, o in zip(flags, outcomes) if o == 0]
    fail = [f for f, o in zip(flags, outcomes) if o == 1]
    first = [(int(np.argmax(f)) + 1, f.size) for f in fail if f.any()]

    def mean(values: list[float]) -> float:
        return float(np.mean(values)) if values else float("nan")

    return {
        "success_purity": mean([float(not f.any()) for f in succ]),
        "failure_detection": mean([float(f.any()) for f in fail]),
        "flags_per_success": mean([float(f.sum()) for f in succ]),
        "flags_per_failure": mean([float(f.sum()) for f in fail]),
        "flag_rate_success": mean([float(f.mean()) for f in succ]),
        "flag_rate_failure": mean([float(f.mean()) for f in fail]),
        "ttfh": mean([float(i) for i, _ in first]),
        "ttfh_normalized": mean([i / n for i, n in first]),
    }
