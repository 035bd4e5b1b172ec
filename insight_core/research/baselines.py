"""Trivial and simple help-trigger baselines (numpy + scikit-learn, no I/O): is INSIGHT worth asking?

Each baseline is fitted on a fold's training episodes and scores every step of a test episode;
a step asks for help iff its score > the fitted threshold (CP's rule,
`insight_core.research.conformal`). Methods (`METHODS`):

- `ask-always`: score 1 on every step, threshold 0 (every step asks; nothing is fitted).
- `task-prior`: the episode's task's help rate on the training episodes (strong: the fraction of
  its labelled steps that are help; weak: the fraction of its known-outcome episodes that
  failed) on every step; a task not seen in training gets the overall rate.
- `step-length`: the step's token count, signed so that larger means help (the sign of the
  training ROC-AUC minus 0.5; +1 when it is 0.5 or undefined).
- `logistic`: scikit-learn `LogisticRegression` (lbfgs, L2 at `c`) on the standardized mean of a
  step's features [AU, EU, entropy, logp]; the score is the help probability.
- `windowed-entropy`, in the spirit of FIPER: the running mean, within the episode, of the last
  w steps' mean token entropy (fewer at the episode's start); w from `windows`, the one with the
  best training F1 at its own threshold (ties: the smallest w).

Supervision `strong` fits on labelled steps (label 0/1; -1 skipped); `weak` on episodes of known
outcome, each step carrying its episode's outcome for the fit, and the threshold is chosen on
episode scores (the max over the episode's steps, as CP-W and the weak test score episodes).

Thresholds (`threshold`), on the training scores:
- `best_f1` (as `insight train --threshold best_f1`, on scores instead of probabilities): the
  cut with the best training F1 among -inf, the midpoints between consecutive distinct scores and
  +inf; ties: the largest cut (the one asking least).
- `missed_help`: CP's missed-help rule at `beta` (`rule` valid or release) on the help cases'
  scores (help steps; failed episodes' max).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from insight_core.errors import InsightError
from insight_core.research.conformal import RULES, missed_help_threshold
from insight_core.research.records import EpisodeRecord

METHODS = ("ask-always", "task-prior", "step-length", "logistic", "windowed-entropy")
SUPERVISION = ("strong", "weak")
THRESHOLDS = ("best_f1", "missed_help")


@dataclass(frozen=True)
class BaselineConfig:
    """One baseline and how its threshold is chosen."""

    # One of METHODS.
    method: str = "ask-always"
    # "strong" (step labels) or "weak" (episode outcomes).
    supervision: str = "strong"
    # "best_f1" (best training F1) or "missed_help" (CP's rule at `beta`).
    threshold: str = "best_f1"
    # Missed-help level and rule (threshold "missed_help").
    beta: float = 0.2
    rule: str = "valid"
    # windowed-entropy: the window lengths (steps) to choose from.
    windows: tuple[int, ...] = (1, 2, 3, 5, 8)
    # logistic: inverse L2 strength (scikit-learn's C) and iteration cap.
    c: float = 1.0
    max_iter: int = 1000

    def __post_init__(self) -> None:
        for name, allowed in (("method", METHODS), ("supervision", SUPERVISION),
                              ("threshold", THRESHOLDS), ("rule", RULES)):
            if getattr(self, name) not in allowed:
                raise InsightError(name, f"one of {list(allowed)}", getattr(self, name))
        if not isinstance(self.beta, int | float) or isinstance(self.beta, bool) or not 0 < self.beta < 1:
            raise InsightError("beta", "a number in (0, 1)", self.beta)
        windows = tuple(self.windows)
        if not windows or not all(isinstance(w, int) and not isinstance(w, bool) and w >= 1 for w in windows):
            raise InsightError("windows", "a non-empty tuple of integers >= 1", self.windows)
        object.__setattr__(self, "windows", windows)
        if not isinstance(self.c, int | float) or isinstance(self.c, bool) or not (0 < self.c < math.inf):
            raise InsightError("c", "a finite number > 0", self.c)
        if not isinstance(self.max_iter, int) or isinstance(self.max_iter, bool) or self.max_iter < 1:
            raise InsightError("max_iter", "an integer >= 1", self.max_iter)

    def fit(self, train_episodes: Sequence[EpisodeRecord]) -> FittedBaseline:
        return fit_baseline(self, train_episodes)


# ---- per-step scores of one episode, per method -------------------------------------------------


def mean_features(episode: EpisodeRecord) -> np.ndarray:
    """(S, 4) float64: each step's mean over its tokens of [AU, EU, entropy, logp]."""
    return np.stack([s.features.mean(axis=0, dtype=np.float64) for s in episode.steps])


def step_lengths(episode: EpisodeRecord) -> np.ndarray:
    """(S,) float64 token counts."""
    return np.array([s.n_tokens for s in episode.steps], dtype=np.float64)


def windowed_entropy(episode: EpisodeRecord, window: int) -> np.ndarray:
    """(S,) running mean of the last `window` steps' mean token entropy (fewer at the start)."""
    m = np.array([s.features[:, 2].mean(dtype=np.float64) for s in episode.steps])
    c = np.cumsum(np.r_[0.0, m])
    t = np.arange(1, m.size + 1)
    lo = np.maximum(t - window, 0)
    return (c[t] - c[lo]) / (t - lo)


@dataclass(frozen=True)
class _Constant:
    def __call__(self, ep: EpisodeRecord) -> np.ndarray:
        return np.ones(len(ep.steps))


@dataclass(frozen=True)
class _TaskPrior:
    rates: dict[str, float]
    overall: float

    def __call__(self, ep: EpisodeRecord) -> np.ndarray:
        return np.full(len(ep.steps), self.rates.get(ep.task, self.overall))


@dataclass(frozen=True)
class _Length:
    direction: float

    def __call__(self, ep: EpisodeRecord) -> np.ndarray:
        return self.direction * step_lengths(ep)


@dataclass(frozen=True)
class _Logistic:
    model: object = field(compare=False)  # a fitted scikit-learn Pipeline

    def __call__(self, ep: EpisodeRecord) -> np.ndarray:
        return self.model.predict_proba(mean_features(ep))[:, 1].astype(np.float64)


@dataclass(frozen=True)
class _Window:
    window: int

    def __call__(self, ep: EpisodeRecord) -> np.ndarray:
        return windowed_entropy(ep, self.window)


@dataclass(frozen=True)
class FittedBaseline:
    """A fitted baseline: `score` an episode's steps, `decide` help iff score > `threshold`."""

    config: BaselineConfig
    # help iff score > threshold (-inf: always ask, +inf: never).
    threshold: float
    # What was fitted, JSON-ready: e.g. {"window": 3}, {"direction": 1.0}, task rates.
    params: dict
    # Training cases the threshold was chosen on (labelled steps, or known-outcome episodes).
    n_train: int
    _scorer: object = field(repr=False, compare=False)

    @property
    def method(self) -> str:
        return self.config.method

    def score(self, episode: EpisodeRecord) -> np.ndarray:
        """(S,) float64 per-step scores (larger = more likely help)."""
        if not isinstance(episode, EpisodeRecord):
            raise InsightError("episode", "an EpisodeRecord", type(episode).__name__)
        return self._scorer(episode)

    def decide(self, scores: np.ndarray) -> np.ndarray:
        return np.asarray(scores, dtype=np.float64) > self.threshold  # (S,) bool

    def flags(self, episode: EpisodeRecord) -> np.ndarray:
        return self.decide(self.score(episode))


# ---- fitting -----------------------------------------------------------------------------------


def _training_cases(episodes: Sequence[EpisodeRecord], supervision: str) -> list[EpisodeRecord]:
    eps = list(episodes)
    for i, ep in enumerate(eps):
        if not isinstance(ep, EpisodeRecord):
            raise InsightError(f"train_episodes[{i}]", "an EpisodeRecord", type(ep).__name__)
    if supervision == "strong":
        kept = [ep for ep in eps if (ep.labels >= 0).any()]
        what = "episodes with labelled steps (label 0 or 1)"
    else:
        kept = [ep for ep in eps if ep.outcome in (0, 1)]
        what = "episodes with a known outcome"
    if not kept:
        raise InsightError("train_episodes", f"at least one of {what}", "none")
    return kept


def _fit_targets(episodes: Sequence[EpisodeRecord], supervision: str) -> tuple[np.ndarray, np.ndarray]:
    """(keep mask over the concatenated steps, their 0/1 targets) for fitting on steps."""
    if supervision == "strong":
        y = np.concatenate([ep.labels for ep in episodes])
    else:
        y = np.concatenate([np.full(len(ep.steps), ep.outcome) for ep in episodes])
    keep = y >= 0
    return keep, y[keep]


def _cases(scores: list[np.ndarray], episodes: Sequence[EpisodeRecord], supervision: str):
    """(case scores, case labels) the threshold is chosen on: labelled steps, or episode maxima."""
    if supervision == "strong":
        s = np.concatenate(scores)
        y = np.concatenate([ep.labels for ep in episodes])
        return s[y >= 0], y[y >= 0]
    return np.array([x.max() for x in scores]), np.array([ep.outcome for ep in episodes])


def best_f1_cut(scores: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(cut, F1): the cut (help iff score > cut) with the best F1 among -inf, the midpoints of
    consecutive distinct scores and +inf; ties: the largest cut."""
    s, y = np.asarray(scores, np.float64), np.asarray(y).astype(bool)
    u = np.unique(s)  # ascending
    cuts = np.r_[-np.inf, (u[:-1] + u[1:]) / 2, np.inf]
    # asking at cut j (j = 0..len(u)) = scores >= u[j]: counts from the top
    pos = np.bincount(np.searchsorted(u, s[y]), minlength=u.size)
    neg = np.bincount(np.searchsorted(u, s[~y]), minlength=u.size)
    tp = np.r_[np.cumsum(pos[::-1])[::-1], 0]
    fp = np.r_[np.cumsum(neg[::-1])[::-1], 0]
    fn = y.sum() - tp
    denom = 2 * tp + fp + fn
    f1 = np.where(denom > 0, 2 * tp / np.maximum(denom, 1), 0.0)
    j = int(np.flatnonzero(f1 == f1.max())[-1])
    return float(cuts[j]), float(f1[j])


def _threshold(scores: np.ndarray, y: np.ndarray, config: BaselineConfig) -> tuple[float, float]:
    """(threshold, training F1 at it)."""
    if config.threshold == "best_f1":
        return best_f1_cut(scores, y)
    help_scores = scores[y == 1]
    if help_scores.size == 0:
        raise InsightError("train_episodes", "at least one help case for the missed-help rule", "none")
    tau = missed_help_threshold(help_scores, config.beta, config.rule)
    pred, t = scores > tau, y.astype(bool)
    tp, fp, fn = int((pred & t).sum()), int((pred & ~t).sum()), int((~pred & t).sum())
    return tau, (2 * tp / (2 * tp + fp + fn) if tp else 0.0)


def fit_baseline(config: BaselineConfig, train_episodes: Sequence[EpisodeRecord]) -> FittedBaseline:
    """Fit `config.method` on the training episodes and choose its threshold on them."""
    if not isinstance(config, BaselineConfig):
        raise InsightError("config", "a BaselineConfig", type(config).__name__)
    eps = _training_cases(train_episodes, config.supervision)
    sup, method = config.supervision, config.method
    keep, y_fit = _fit_targets(eps, sup)
    params: dict = {}
    if method == "ask-always":
        scorer = _Constant()
        n = _cases([np.ones(len(ep.steps)) for ep in eps], eps, sup)[1].size
        return FittedBaseline(config, 0.0, params, n, scorer)
    if method == "task-prior":
        if sup == "strong":
            per_task = {}
            for ep in eps:
                lab = ep.labels[ep.labels >= 0]
                h, n = per_task.get(ep.task, (0, 0))
                per_task[ep.task] = (h + int((lab == 1).sum()), n + lab.size)
        else:
            per_task = {}
            for ep in eps:
                h, n = per_task.get(ep.task, (0, 0))
                per_task[ep.task] = (h + int(ep.outcome == 1), n + 1)
        rates = {t: h / n for t, (h, n) in sorted(per_task.items()) if n}
        total_h, total_n = (sum(v[i] for v in per_task.values()) for i in (0, 1))
        scorer = _TaskPrior(rates, total_h / total_n)
        params = {"rates": dict(rates), "overall": scorer.overall}
    elif method == "step-length":
        from insight_core.research.metrics import roc_auc

        auc = roc_auc(y_fit, np.concatenate([step_lengths(ep) for ep in eps])[keep])
        scorer = _Length(-1.0 if auc < 0.5 else 1.0)  # NaN compares False: +1
        params = {"direction": scorer.direction, "train_roc_auc": auc}
    elif method == "logistic":
        from sklearn.linear_model import LogisticRegression
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler

        if np.unique(y_fit).size < 2:
            raise InsightError("train_episodes", "training steps of both classes (help and no help)",
                               f"only class {int(y_fit[0])}")
        x = np.concatenate([mean_features(ep) for ep in eps])[keep]
        model = make_pipeline(StandardScaler(), LogisticRegression(C=config.c, max_iter=config.max_iter))
        model.fit(x, y_fit)
        scorer = _Logistic(model)
        lr = model[-1]
        params = {"coef": lr.coef_[0].tolist(), "intercept": float(lr.intercept_[0])}
    else:  # windowed-entropy
        best = None
        for w in sorted(config.windows):
            s, y = _cases([windowed_entropy(ep, w) for ep in eps], eps, sup)
            tau, f1 = _threshold(s, y, config)
            if best is None or f1 > best[2]:
                best = (w, tau, f1)
        scorer = _Window(best[0])
        params = {"window": best[0], "train_f1": best[2]}
        return FittedBaseline(config, best[1], params, int(y.size), scorer)
    s, y = _cases([scorer(ep) for ep in eps], eps, sup)
    tau, f1 = _threshold(s, y, config)
    params["train_f1"] = f1
    return FittedBaseline(config, tau, params, int(y.size), scorer)

