"""Conformal help-trigger baselines (pure numpy): CP-S on step labels, CP-W on episode outcomes.

Non-conformity scores of one step's trimmed features `(T, 4)`: `entropy` = 90th percentile of
the token entropies; `perplexity` = `exp(-mean(logp))`. An episode's score is the max over its
steps. A step asks for help iff its score > tau.

Missed-help control at level beta calibrates tau on the scores of help cases (CP-S: steps labelled
help; CP-W: failed episodes' episode scores). With the n calibration scores sorted ascending,
- the finite-sample valid rule takes the floor((n+1) beta)-th smallest (tau = -inf, always ask,
  when that index is 0): for an exchangeable help case P(miss) = P(score <= tau) <= beta;
- the release's rule takes the ceil((n+1) beta)-th smallest, which misses about beta from above.
False-ask control at alpha takes the ceil((n+1)(1-alpha))-th smallest of the safe cases' scores
(tau = +inf, never ask, past n): P(ask | safe) <= alpha.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from insight_core.errors import InsightError

SCORES = ("entropy", "perplexity")
RULES = ("valid", "release")
CONTROLS = ("missed_help", "false_ask")
LEVELS = ("step", "episode")  # CP-S calibrates on steps, CP-W on episodes


def step_score(features: np.ndarray, score: str) -> float:
    """Non-conformity score of one step's features (T, 4) [AU, EU, entropy, logp]."""
    if score == "entropy":
        return float(np.percentile(features[:, 2], 90))
    if score == "perplexity":
        return float(np.exp(-np.mean(features[:, 3], dtype=np.float64)))
    raise InsightError("score", f"one of {list(SCORES)}", score)


def step_scores(steps: Sequence[np.ndarray], score: str) -> np.ndarray:
    return np.array([step_score(s, score) for s in steps], dtype=np.float64)  # (N,)


def _order_statistic(scores: np.ndarray, k: int) -> float:
    """The k-th smallest (1-based) score; -inf for k <= 0 and +inf for k > n."""
    if k <= 0:
        return -math.inf
    if k > scores.size:
        return math.inf
    return float(np.sort(scores)[k - 1])


def missed_help_threshold(help_scores: np.ndarray, beta: float, rule: str = "valid") -> float:
    """tau such that a help case (score > tau asks) is missed with probability <= beta."""
    scores = _calibration(help_scores, "help_scores")
    if not 0 < beta < 1:
        raise InsightError("beta", "a number in (0, 1)", beta)
    n = scores.size
    if rule == "valid":
        k = math.floor((n + 1) * beta)
    elif rule == "release":
        k = min(math.ceil((n + 1) * beta), n)
    else:
        raise InsightError("rule", f"one of {list(RULES)}", rule)
    return _order_statistic(scores, k)


def false_ask_threshold(safe_scores: np.ndarray, alpha: float) -> float:
    """tau such that a safe case asks (score > tau) with probability <= alpha."""
    scores = _calibration(safe_scores, "safe_scores")
    if not 0 < alpha < 1:
        raise InsightError("alpha", "a number in (0, 1)", alpha)
    return _order_statistic(scores, math.ceil((scores.size + 1) * (1 - alpha)))


def _calibration(scores: object, field: str) -> np.ndarray:
    arr = np.asarray(scores, dtype=np.float64).reshape(-1)
    if arr.size == 0:
        raise InsightError(field, "at least one calibration score", "none")
    if not np.isfinite(arr).all():
        raise InsightError(field, "finite scores", "NaN or inf")
    return arr


@dataclass(frozen=True)
class ConformalConfig:
    """One conformal baseline."""

    # "step" (CP-S, step labels) or "episode" (CP-W, episode outcomes, episode score = max).
    level: str = "step"
    # Non-conformity score: "entropy" or "perplexity".
    score: str = "entropy"
    # "missed_help" (level beta) or "false_ask" (level alpha).
    control: str = "missed_help"
    # Missed-help level.
    beta: float = 0.2
    # False-ask level.
    alpha: float = 0.1
    # Missed-help rule: "valid" (floor, finite-sample valid) or "release" (ceil, as released).
    rule: str = "valid"

    def __post_init__(self) -> None:
        for name, allowed in (("level", LEVELS), ("score", SCORES), ("control", CONTROLS), ("rule", RULES)):
            if getattr(self, name) not in allowed:
                raise InsightError(name, f"one of {list(allowed)}", getattr(self, name))
        for name in ("beta", "alpha"):
            if not 0 < getattr(self, name) < 1:
                raise InsightError(name, "a number in (0, 1)", getattr(self, name))


@dataclass(frozen=True)
class ConformalTrigger:
    """A calibrated threshold: a step asks iff its score > tau."""

    # The baseline it was calibrated as.
    config: ConformalConfig
    # Threshold on the non-conformity score (may be -inf: always ask; +inf: never ask).
    tau: float
    # Number of calibration scores.
    n_calibration: int

    def decide(self, scores: np.ndarray) -> np.ndarray:
        return np.asarray(scores, dtype=np.float64) > self.tau  # (N,) bool


def calibrate(
    config: ConformalConfig,
    episodes: Sequence[tuple[Sequence[np.ndarray], np.ndarray, int]],
) -> ConformalTrigger:
    """Calibrate on episodes given as (steps' features [(T, 4)], step labels (S,), outcome).

    CP-S uses steps labelled 1 (missed help) or 0 (false ask); CP-W uses episodes with outcome
    1 (failure) or 0 (success), scored by their max step score. Unknown labels are skipped.
    """
    positive, negative = [], []
    for steps, labels, outcome in episodes:
        scores = step_scores(steps, config.score)
        if config.level == "step":
            positive.extend(scores[labels == 1])
            negative.extend(scores[labels == 0])
        elif outcome in (0, 1):
            (positive if outcome == 1 else negative).append(scores.max())
    cal = np.array(positive if config.control == "missed_help" else negative)
    what = "help" if config.control == "missed_help" else "safe"
    if cal.size == 0:
        raise InsightError(f"calibration ({config.level} level)", f"at least one {what} case", "none")
    if config.control == "missed_help":
        tau = missed_help_threshold(cal, config.beta, config.rule)
    else:
        tau = false_ask_threshold(cal, config.alpha)
    return ConformalTrigger(config, tau, int(cal.size))
