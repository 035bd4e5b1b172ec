"""Metrics without a threshold, and at a matched operating point (pure numpy + scikit-learn).

Inputs are a test set's episodes with each method's per-step scores (or flags), one (S,) array
per episode, as `FoldPredictions.outputs` holds them. A step asks iff its score > threshold.

- `ranking`: ROC-AUC and PR-AUC (average precision, `insight_core.research.metrics`) over all
  labelled steps (level "step": label 0/1, -1 skipped) or over episodes of known outcome (level
  "episode": the episode's max step score against failure).
- `within_task_ranking`: the same within each task, and their macro mean over the tasks whose
  cases hold both classes (a task of one class is skipped with its reason; with no task left the
  means are NaN and `reason` says why). It asks whether a score ranks within a task, where a task
  prior cannot help.
- `operating_point`: the threshold chosen on the scores themselves such that at most
  `max_success_ask` (10 %) of success episodes ask even once (their max score > threshold): the
  smallest such threshold, i.e. the largest set of asking scores meeting the constraint; there,
  the recall of help steps and of failed episodes. An oracle point for comparing methods at the
  same cost to successful episodes, not a deployable threshold.
- `detection_lead`: per failed episode that is flagged, the steps from its first flagged step to
  its first labelled help step (first help position minus first flag position: > 0 early, 0 on
  time, < 0 late) and to its end (last position minus first flag position; 0 when the first flag
  is on the last step).

Undefined values are NaN (JSON null in results documents) with a `reason`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from insight_core.errors import InsightError
from insight_core.research.metrics import pr_auc, roc_auc
from insight_core.research.records import EpisodeRecord

LEVELS = ("step", "episode")
NAN = float("nan")


def _per_episode(episodes: Sequence[EpisodeRecord], values: Sequence[np.ndarray], name: str,
                 kind: str) -> tuple[list[EpisodeRecord], list[np.ndarray]]:
    eps, vals = list(episodes), list(values)
    if len(eps) != len(vals):
        raise InsightError(name, f"one array per episode ({len(eps)})", f"{len(vals)} arrays")
    out = []
    for i, (ep, v) in enumerate(zip(eps, vals)):
        if not isinstance(ep, EpisodeRecord):
            raise InsightError(f"episodes[{i}]", "an EpisodeRecord", type(ep).__name__)
        a = np.asarray(v)
        if a.shape != (len(ep.steps),):
            raise InsightError(f"{name}[{i}]", f"shape ({len(ep.steps)},), one value per step",
                               f"shape {a.shape}")
        if kind == "score":
            if a.dtype.kind not in "fiub":
                raise InsightError(f"{name}[{i}]", "real-valued scores", f"dtype {a.dtype}")
            a = a.astype(np.float64)
            if np.isnan(a).any():
                raise InsightError(f"{name}[{i}]", "scores without NaN", "NaN")
        else:
            if a.dtype.kind != "b":
                raise InsightError(f"{name}[{i}]", "bool flags", f"dtype {a.dtype}")
        out.append(a)
    return eps, out


def _cases(eps: list[EpisodeRecord], scores: list[np.ndarray], level: str) -> tuple[np.ndarray, np.ndarray]:
    """(y, score) of the labelled steps or of the known-outcome episodes (max step score)."""
    if level not in LEVELS:
        raise InsightError("level", f"one of {list(LEVELS)}", level)
    if level == "step":
        ys = [ep.labels for ep in eps]
        y = np.concatenate(ys) if ys else np.zeros(0, np.int64)
        s = np.concatenate(scores) if scores else np.zeros(0)
        return y[y >= 0], s[y >= 0]
    known = [(ep.outcome, s.max()) for ep, s in zip(eps, scores) if ep.outcome in (0, 1)]
    return np.array([o for o, _ in known], np.int64), np.array([m for _, m in known], np.float64)


@dataclass(frozen=True)
class Ranking:
    """Threshold-free ranking quality of one score on one set of cases."""

    roc_auc: float
    pr_auc: float
    # Cases (labelled steps or known-outcome episodes) and those positive (help / failure).
    n: int
    n_positive: int
    # Why a value is NaN (None when both are defined).
    reason: str | None = None

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _ranking(y: np.ndarray, s: np.ndarray) -> Ranking:
    n, npos = int(y.size), int((y == 1).sum())
    if n == 0:
        return Ranking(NAN, NAN, 0, 0, "no labelled cases")
    reason = None
    if npos == 0:
        reason = "no positive cases"
    elif npos == n:
        reason = "no negative cases (ROC-AUC undefined)"
    return Ranking(roc_auc(y, s), pr_auc(y, s), n, npos, reason)


def ranking(episodes: Sequence[EpisodeRecord], scores: Sequence[np.ndarray], level: str = "step") -> Ranking:
    """ROC-AUC and PR-AUC over all labelled steps (or known-outcome episodes)."""
    eps, sc = _per_episode(episodes, scores, "scores", "score")
    return _ranking(*_cases(eps, sc, level))


@dataclass(frozen=True)
class WithinTask:
    """Per-task ranking and its macro mean over the tasks holding both classes."""

    roc_auc: float
    pr_auc: float
    # Tasks in the mean, in sorted order.
    tasks: tuple[str, ...]
    # Every task's own ranking (skipped ones included, with their reason).
    per_task: dict[str, Ranking]
    # Task -> why it is left out of the mean.
    skipped: dict[str, str]
    # Why the means are NaN (None when some task has both classes).
    reason: str | None = None

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def within_task_ranking(episodes: Sequence[EpisodeRecord], scores: Sequence[np.ndarray],
                        level: str = "step") -> WithinTask:
    eps, sc = _per_episode(episodes, scores, "scores", "score")
    by_task: dict[str, list[int]] = {}
    for i, ep in enumerate(eps):
        by_task.setdefault(ep.task, []).append(i)
    per_task, skipped, used = {}, {}, []
    for task in sorted(by_task):
        idx = by_task[task]
        r = _ranking(*_cases([eps[i] for i in idx], [sc[i] for i in idx], level))
        per_task[task] = r
        if r.n_positive == 0 or r.n_positive == r.n:
            skipped[task] = r.reason or "one class only"
        else:
            used.append(task)
    if not used:
        why = "no task has cases of both classes" if per_task else "no episodes"
        return WithinTask(NAN, NAN, (), per_task, skipped, why)
    return WithinTask(
        float(np.mean([per_task[t].roc_auc for t in used])),
        float(np.mean([per_task[t].pr_auc for t in used])),
        tuple(used), per_task, skipped,
    )


@dataclass(frozen=True)
class OperatingPoint:
    """Recall where at most `max_success_ask` of success episodes ask even once."""

    # help iff score > threshold (-inf: every step asks).
    threshold: float
    max_success_ask: float
    # Fraction of success episodes that ask at least once at the threshold (<= max_success_ask).
    success_ask_rate: float
    # Recall of labelled help steps, and of failed episodes (asked at least once).
    help_step_recall: float
    failure_recall: float
    # Fraction of labelled no-help steps that ask (the step-level cost).
    false_ask_rate: float
    n_success: int
    n_failure: int
    n_help_steps: int
    n_no_help_steps: int
    reason: str | None = None

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def operating_point(episodes: Sequence[EpisodeRecord], scores: Sequence[np.ndarray],
                    max_success_ask: float = 0.1) -> OperatingPoint:
    """The smallest threshold t (help iff score > t) at which at most `max_success_ask` of the
    success episodes have a step above t, chosen on these scores; the recalls there."""
    if (not isinstance(max_success_ask, int | float) or isinstance(max_success_ask, bool)
            or not 0 <= max_success_ask < 1):
        raise InsightError("max_success_ask", "a fraction in [0, 1)", max_success_ask)
    eps, sc = _per_episode(episodes, scores, "scores", "score")
    succ = np.array([s.max() for ep, s in zip(eps, sc) if ep.outcome == 0], np.float64)
    reasons = []
    if succ.size == 0:
        t = -math.inf
        reasons.append("no success episodes: no constraint, every step asks")
    else:
        allowed = math.floor(max_success_ask * succ.size + 1e-9)  # success episodes that may ask
        t = float(np.sort(succ)[::-1][allowed]) if allowed < succ.size else -math.inf
    asks = [s > t for s in sc]
    labels = np.concatenate([ep.labels for ep in eps]) if eps else np.zeros(0, np.int64)
    flagged = np.concatenate(asks)[labels >= 0] if eps else np.zeros(0, bool)
    y = labels[labels >= 0]
    fail = [a.any() for ep, a in zip(eps, asks) if ep.outcome == 1]
    n_help, n_no = int((y == 1).sum()), int((y == 0).sum())
    if not n_help:
        reasons.append("no labelled help steps")
    if not fail:
        reasons.append("no failed episodes")

    def rate(v: np.ndarray | list, n: int) -> float:
        return float(np.sum(v) / n) if n else NAN

    return OperatingPoint(
        threshold=t,
        max_success_ask=float(max_success_ask),
        success_ask_rate=rate((succ > t) if succ.size else [], succ.size),
        help_step_recall=rate(flagged[y == 1], n_help),
        failure_recall=rate(fail, len(fail)),
        false_ask_rate=rate(flagged[y == 0], n_no),
        n_success=int(succ.size),
        n_failure=len(fail),
        n_help_steps=n_help,
        n_no_help_steps=n_no,
        reason="; ".join(reasons) or None,
    )


@dataclass(frozen=True)
class DetectionLead:
    """How early the first flag of each failed episode comes."""

    # Means and medians over the flagged failed episodes (lead to help: those with a help label).
    mean_lead_to_help: float
    median_lead_to_help: float
    mean_lead_to_end: float
    median_lead_to_end: float
    n_failure: int
    # Failed episodes with at least one flag, and of those the ones with a labelled help step.
    n_detected: int
    n_with_help: int
    # Per flagged failed episode: episode_id, first_flag, first_help (None without a help
    # label), lead_to_help (None likewise), lead_to_end; positions 0-based.
    episodes: tuple[dict, ...]
    reason: str | None = None

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def detection_lead(episodes: Sequence[EpisodeRecord], flags: Sequence[np.ndarray]) -> DetectionLead:
    """Lead of the first flag over the first labelled help step and the end, per failed episode."""
    eps, fl = _per_episode(episodes, flags, "flags", "flag")
    rows = []
    n_failure = 0
    for ep, f in zip(eps, fl):
        if ep.outcome != 1:
            continue
        n_failure += 1
        if not f.any():
            continue
        first = int(np.argmax(f))
        helps = np.flatnonzero(ep.labels == 1)
        first_help = int(helps[0]) if helps.size else None
        rows.append({
            "episode_id": ep.episode_id,
            "first_flag": first,
            "first_help": first_help,
            "lead_to_help": None if first_help is None else first_help - first,
            "lead_to_end": len(ep.steps) - 1 - first,
        })
    to_help = [r["lead_to_help"] for r in rows if r["lead_to_help"] is not None]
    to_end = [r["lead_to_end"] for r in rows]

    def stat(f, v: list[int]) -> float:
        return float(f(v)) if v else NAN

    reason = None
    if not n_failure:
        reason = "no failed episodes"
    elif not rows:
        reason = "no failed episode is flagged"
    elif not to_help:
        reason = "no flagged failed episode has a labelled help step"
    return DetectionLead(
        stat(np.mean, to_help), stat(np.median, to_help), stat(np.mean, to_end), stat(np.median, to_end),
        n_failure, len(rows), len(to_help), tuple(rows), reason,
    )
