"""`EvalConfig`: one evaluation run's settings, the paper's protocol by default (torch-free, so
the CLI can build its options without importing torch). The protocol itself is
`insight_core.research.evaluate`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from insight_core.errors import InsightError
from insight_core.research.conformal import ConformalConfig
from insight_core.research.train_config import TrainConfig

METHODS = (
    "insight-strong",
    "insight-weak",
    "cp-s-entropy",
    "cp-s-perplexity",
    "cp-w-entropy",
    "cp-w-perplexity",
)
# The trivial baselines every run adds beside INSIGHT and CP (`insight_core.research.baseline_runs`):
# asking always, and per supervision (-s: step labels, -w: episode outcomes) the task prior, the
# step length, logistic regression on a step's mean features and the windowed-entropy detector.
BASELINES = ("ask-always", *(f"{m}-{s}" for m in ("task-prior", "step-length", "logistic", "windowed-entropy")
                             for s in ("s", "w")))
TEST_LABELS = ("strong", "weak")
SPLITS = ("project", "release")


def train_labels(method: str) -> str:
    """Which labels a method learns from: strong (step labels), weak (episode outcomes) or none."""
    if method == "ask-always":
        return "none"
    if method in BASELINES:
        return "strong" if method.endswith("-s") else "weak"
    return "strong" if method in ("insight-strong", "cp-s-entropy", "cp-s-perplexity") else "weak"


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation run; defaults are the paper's protocol."""

    # Folds over episodes.
    folds: int = 10
    # Seed of the fold shuffle (training seeds come from `train`); "project" splits only.
    seed: int = 1337
    # "project" (seeded shuffle, `stratified_split` validation) or "release" (the official
    # release's scikit-learn splits, seeds 42 and 42 + fold).
    splits: str = "project"
    # Methods to compare (see METHODS).
    methods: tuple[str, ...] = METHODS
    # Training recipe of both INSIGHT models (`supervision` is set per model).
    train: TrainConfig = field(default_factory=TrainConfig)
    # CP missed-help level, rule ("valid" or "release"), control ("missed_help" or "false_ask").
    beta: float = 0.2
    cp_rule: str = "valid"
    cp_control: str = "missed_help"
    # CP false-ask level (with cp_control "false_ask").
    alpha: float = 0.1
    # A step whose action failed to decode asks for help whatever the method says (as deployed).
    # The headline rows follow this; the results also hold every row under the other rule.
    decode_failed_asks: bool = True
    # Write each fold's INSIGHT checkpoints under OUT/models/fold_<k>/<method>.
    save_models: bool = False
    # An earlier save_models run's folder: its fold models are scored instead of training again
    # (refused unless trained on the same episodes with the same recipe); thresholds are chosen
    # anew per `train.threshold`. One training then serves several test sets (combined and
    # transfer train the same fold models; so do in_distribution and shift).
    models_from: str | None = None
    # With models_from and a test dataset: every fold scores the test set with the mean logit of
    # all of the run's fold models (the release deploys its 10 fold checkpoints so), at the fixed
    # threshold. Each fold's result is the same ensemble, so a paired test against the single
    # fold models asks whether deploying all of them beats deploying one.
    ensemble: bool = False
    # Trivial baselines fitted on each fold's training episodes beside the methods (`BASELINES`);
    # they are not stored in the fold files, so they leave a run's fold fingerprint unchanged.
    baselines: tuple[str, ...] = BASELINES

    def __post_init__(self) -> None:
        if self.splits not in SPLITS:
            raise InsightError("splits", f"one of {list(SPLITS)}", self.splits)
        if self.ensemble and self.models_from is None:
            raise InsightError("ensemble", "a --models-from run whose fold models to average",
                               "no --models-from")
        if self.ensemble and self.train.threshold != "fixed":
            raise InsightError(
                "ensemble",
                "the fixed threshold (a fold's validation episodes trained the other folds' models)",
                f"threshold {self.train.threshold!r}",
            )
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown or not self.methods:
            raise InsightError("methods", f"a non-empty subset of {list(METHODS)}", list(self.methods))
        bad = [b for b in self.baselines if b not in BASELINES]
        if bad or len(set(self.baselines)) != len(self.baselines):
            raise InsightError("baselines", f"distinct names from {list(BASELINES)}", list(self.baselines))
        object.__setattr__(self, "baselines", tuple(self.baselines))
        ConformalConfig(beta=self.beta, alpha=self.alpha, rule=self.cp_rule, control=self.cp_control)

    def conformal(self, method: str) -> ConformalConfig:
        _, level, score = method.split("-")
        return ConformalConfig(
            level="step" if level == "s" else "episode",
            score=score,
            control=self.cp_control,
            beta=self.beta,
            alpha=self.alpha,
            rule=self.cp_rule,
        )


def default_jobs() -> int:
    """The machine's cores available to this process."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
