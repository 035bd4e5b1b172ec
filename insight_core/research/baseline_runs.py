"""The trivial baselines on a protocol run's folds, and the threshold-free metrics of every method.

`insight evaluate` runs INSIGHT and CP fold by fold (`insight_core.research.evaluate`); this module
adds, on the same folds, the baselines of `insight_core.research.baselines` (fitted, like CP, on
each fold's training episodes, threshold `best_f1` on them) and then measures every method without
a threshold (`insight_core.research.ranking_metrics`).

Baselines are cheap (seconds for a whole run) and deterministic, so they are fitted anew on every
run and never stored in the fold files: a run's fold fingerprint, and so the resumption of an
earlier run, does not depend on them.

Method names (`BASELINES`): `ask-always`, and `<method>-s` (strong: step labels) / `<method>-w`
(weak: episode outcomes) for task-prior, step-length, logistic and windowed-entropy. A baseline
whose fit is impossible in some fold (e.g. logistic regression on one class) is left out of the
run, with the reason under `skipped`.

`threshold_free` (results.json): per method, per fold and mean/std over folds:
- `step_roc_auc`, `step_pr_auc` (labelled steps), `episode_roc_auc`, `episode_pr_auc` (known-outcome
  episodes, the max step score), and the same within task (`within_*`: macro mean over the tasks
  whose cases hold both classes);
- at the matched operating point (at most `MAX_SUCCESS_ASK` of success episodes ask even once,
  chosen on the fold's own test scores: an oracle point for comparison, not a deployable one):
  `op_help_step_recall`, `op_failure_recall`, `op_success_ask_rate`, `op_false_ask_rate`;
- detection lead of the method's own flags (decode-failure rule of the run) and at the operating
  point: `lead_to_help`, `lead_to_end`, `op_lead_to_help`, `op_lead_to_end` (mean steps over the
  flagged failed episodes of the fold).
These are computed on the methods' scores alone (a decode failure does not force a score).
`ranking_wilcoxon`: the paired two-sided Wilcoxon test across folds of each INSIGHT model against
every other method on `WILCOXON_METRICS`. `roc`: per method the ROC curve of all folds' test steps
pooled (for the figure only; at most `ROC_POINTS` points).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from insight_core.errors import InsightError
from insight_core.research.baselines import BaselineConfig
from insight_core.research.eval_config import BASELINES
from insight_core.research.fold_store import FoldPredictions
from insight_core.research.ranking_metrics import (
    detection_lead,
    operating_point,
    ranking,
    within_task_ranking,
)
from insight_core.research.records import EpisodeRecord

MAX_SUCCESS_ASK = 0.1
ROC_POINTS = 200
METRICS = (
    "step_roc_auc", "step_pr_auc", "episode_roc_auc", "episode_pr_auc",
    "within_step_roc_auc", "within_step_pr_auc", "within_episode_roc_auc", "within_episode_pr_auc",
    "op_help_step_recall", "op_failure_recall", "op_success_ask_rate", "op_false_ask_rate",
    "lead_to_help", "lead_to_end", "op_lead_to_help", "op_lead_to_end",
)
WILCOXON_METRICS = ("step_roc_auc", "within_step_roc_auc", "episode_roc_auc", "within_episode_roc_auc",
                    "op_help_step_recall", "op_failure_recall")


def baseline_config(name: str) -> BaselineConfig:
    """The `BaselineConfig` of a baseline's method name (`BASELINES`)."""
    if name not in BASELINES:
        raise InsightError("baselines", f"names from {list(BASELINES)}", name)
    if name == "ask-always":
        return BaselineConfig("ask-always")
    method, sup = name.rsplit("-", 1)
    return BaselineConfig(method, "strong" if sup == "s" else "weak", "best_f1")


def is_baseline(method: str) -> bool:
    """CP and the trivial baselines: what INSIGHT is tested against."""
    return method.startswith("cp-") or method in BASELINES


def add_baselines(
    folds: Sequence[FoldPredictions],
    train_sets: Sequence[Sequence[EpisodeRecord]],
    names: Sequence[str] = BASELINES,
) -> tuple[list[FoldPredictions], list[str], dict[str, str]]:
    """(folds with every fittable baseline's scores and flags added, the baselines added, the
    skipped ones -> why). `train_sets[k]` are fold k's training episodes (CP's)."""
    if len(train_sets) != len(folds):
        raise InsightError("train_sets", f"one per fold ({len(folds)})", len(train_sets))
    has_labels = any((ep.labels >= 0).any() for train in train_sets for ep in train)
    extra: list[dict[str, list]] = [{} for _ in folds]
    thresholds: list[dict[str, float]] = [{} for _ in folds]
    added, skipped = [], {}
    for name in names:
        config = baseline_config(name)
        if config.supervision == "strong" and name != "ask-always" and not has_labels:
            skipped[name] = "no step labels in the training data"
            continue
        try:
            fitted = [config.fit(train) for train in train_sets]
        except InsightError as exc:
            skipped[name] = str(exc)
            continue
        for k, (fold, fit) in enumerate(zip(folds, fitted)):
            outs = []
            for ep in fold.test:
                s = fit.score(ep)
                outs.append((s, fit.decide(s)))
            extra[k][name] = outs
            thresholds[k][name] = fit.threshold
        added.append(name)
    out = [
        dataclasses.replace(f, outputs={**f.outputs, **e}, thresholds={**f.thresholds, **t})
        for f, e, t in zip(folds, extra, thresholds)
    ]
    return out, added, skipped


def fold_metrics(fold: FoldPredictions, method: str, decode_failed_asks: bool = True) -> dict[str, float]:
    """Every `METRICS` value of one method on one fold (NaN where undefined)."""
    eps = list(fold.test)
    scores = [s for s, _ in fold.outputs[method]]
    m: dict[str, float] = {}
    for level in ("step", "episode"):
        r = ranking(eps, scores, level)
        w = within_task_ranking(eps, scores, level)
        m[f"{level}_roc_auc"], m[f"{level}_pr_auc"] = r.roc_auc, r.pr_auc
        m[f"within_{level}_roc_auc"], m[f"within_{level}_pr_auc"] = w.roc_auc, w.pr_auc
    op = operating_point(eps, scores, MAX_SUCCESS_ASK)
    m["op_help_step_recall"], m["op_failure_recall"] = op.help_step_recall, op.failure_recall
    m["op_success_ask_rate"], m["op_false_ask_rate"] = op.success_ask_rate, op.false_ask_rate
    own = detection_lead(eps, fold.flags(method, decode_failed_asks))
    at_op = detection_lead(eps, [s > op.threshold for s in scores])
    m["lead_to_help"], m["lead_to_end"] = own.mean_lead_to_help, own.mean_lead_to_end
    m["op_lead_to_help"], m["op_lead_to_end"] = at_op.mean_lead_to_help, at_op.mean_lead_to_end
    return m


def roc_curve_points(folds: Sequence[FoldPredictions], method: str) -> dict | None:
    """The ROC curve of all folds' labelled test steps pooled, thinned to `ROC_POINTS`; None
    without both classes."""
    from sklearn.metrics import roc_curve

    ys, ss = [], []
    for fold in folds:
        for ep, (s, _) in zip(fold.test, fold.outputs[method]):
            keep = ep.labels >= 0
            ys.append(ep.labels[keep])
            ss.append(s[keep])
    y = np.concatenate(ys) if ys else np.zeros(0)
    if y.size == 0 or np.unique(y).size < 2:
        return None
    fpr, tpr, _ = roc_curve(y, np.concatenate(ss))
    if fpr.size > ROC_POINTS:
        idx = np.unique(np.linspace(0, fpr.size - 1, ROC_POINTS).round().astype(int))
        fpr, tpr = fpr[idx], tpr[idx]
    return {"fpr": [round(float(v), 5) for v in fpr], "tpr": [round(float(v), 5) for v in tpr]}


def threshold_free(folds: Sequence[FoldPredictions], methods: Sequence[str],
                   decode_failed_asks: bool = True) -> list[dict]:
    """Per method: `per_fold` (metric -> list over folds), `mean`, `std` (NaN folds skipped)."""
    from insight_core.research.evalstats import _summary

    rows = []
    for method in methods:
        per_fold: dict[str, list[float]] = {k: [] for k in METRICS}
        for fold in folds:
            m = fold_metrics(fold, method, decode_failed_asks)
            for k in METRICS:
                per_fold[k].append(m[k])
        mean, std = _summary(per_fold)
        rows.append({"method": method, "per_fold": per_fold, "mean": mean, "std": std})
    return rows


def ranking_wilcoxon(rows: Sequence[dict]) -> list[dict]:
    """Paired Wilcoxon across folds: each INSIGHT model against every other method."""
    from insight_core.research.evalstats import paired_wilcoxon, stars

    by = {r["method"]: r for r in rows}
    tests = []
    for a in (m for m in by if m.startswith("insight-")):
        for b in (m for m in by if is_baseline(m)):
            for metric in WILCOXON_METRICS:
                fa, fb = by[a]["per_fold"][metric], by[b]["per_fold"][metric]
                stat, p, n = paired_wilcoxon(fa, fb)
                diff = [x - y for x, y in zip(fa, fb) if not (math.isnan(x) or math.isnan(y))]
                tests.append({
                    "metric": metric, "method": a, "baseline": b, "statistic": stat, "p_value": p,
                    "n_folds": n, "mean_difference": float(np.mean(diff)) if diff else math.nan,
                    "stars": stars(p),
                })
    return tests
