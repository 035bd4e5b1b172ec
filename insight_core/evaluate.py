"""The paper's evaluation protocol: k folds over episodes, INSIGHT models against CP baselines.

In each fold the INSIGHT models are trained (`insight_core.train`, with its own stratified
validation split) and the CP baselines calibrated on the training episodes; all of them then
flag the test episodes step by step. Without `test` the test episodes are the fold's held-out
episodes (cross-validation); with `test` (a second dataset) every fold's models are tested on all
of it (the paper's distribution-shift and transfer settings). A strong test scores labelled steps;
a weak test scores episodes with a known outcome, flagged when any step is.
`insight_core.evalstats` turns the per-fold predictions into the results document.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.special import expit
from tqdm import tqdm

from insight_core.checkpoint import CheckpointMeta, Provenance, save_checkpoint
from insight_core.conformal import ConformalConfig, calibrate, step_scores
from insight_core.errors import InsightError
from insight_core.records import EpisodeRecord, RolloutDataset
from insight_core.splits import episode_folds
from insight_core.train import step_logits, train_model
from insight_core.train_config import TrainConfig

log = logging.getLogger(__name__)
METHODS = (
    "insight-strong",
    "insight-weak",
    "cp-s-entropy",
    "cp-s-perplexity",
    "cp-w-entropy",
    "cp-w-perplexity",
)
TEST_LABELS = ("strong", "weak")


def train_labels(method: str) -> str:
    """Which labels a method learns from: strong (step labels) or weak (episode outcomes)."""
    return "strong" if method in ("insight-strong", "cp-s-entropy", "cp-s-perplexity") else "weak"


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation run; defaults are the paper's protocol."""

    # Folds over episodes.
    folds: int = 10
    # Seed of the fold shuffle (training seeds come from `train`).
    seed: int = 1337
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
    decode_failed_asks: bool = True
    # Write each fold's INSIGHT checkpoints under OUT/models/fold_<k>/<method>.
    save_models: bool = False

    def __post_init__(self) -> None:
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown or not self.methods:
            raise InsightError("methods", f"a non-empty subset of {list(METHODS)}", list(self.methods))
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


@dataclass(frozen=True)
class FoldPredictions:
    """What every method said about every test step of one fold."""

    fold: int
    test: tuple[EpisodeRecord, ...]
    # method -> per test episode: (scores (S,) float64, flags (S,) bool).
    outputs: dict[str, list[tuple[np.ndarray, np.ndarray]]]
    # method -> its decision threshold (probability for INSIGHT, tau on the score for CP).
    thresholds: dict[str, float]
    seconds: float
    # INSIGHT method -> {"epochs", "best_epoch", "seconds"} of its training.
    training: dict[str, dict[str, float]] = field(default_factory=dict)


def _episode_inputs(episodes: Sequence[EpisodeRecord]) -> list[tuple[list[np.ndarray], np.ndarray, int]]:
    return [([s.features for s in ep.steps], ep.labels, ep.outcome) for ep in episodes]


def _split_by_episode(values: np.ndarray, episodes: Sequence[EpisodeRecord]) -> list[np.ndarray]:
    bounds = np.cumsum([0] + [len(ep.steps) for ep in episodes])
    return [values[bounds[i] : bounds[i + 1]] for i in range(len(episodes))]


def predict_fold(
    fold: int,
    train: Sequence[EpisodeRecord],
    test: Sequence[EpisodeRecord],
    config: EvalConfig,
    contract,
    models_dir: Path | None = None,
    progress: bool = True,
) -> FoldPredictions:
    start = time.perf_counter()
    test_feats = [s.features for ep in test for s in ep.steps]
    failed = np.array([s.decode_failed for ep in test for s in ep.steps]) & config.decode_failed_asks
    outputs, thresholds, training = {}, {}, {}
    for method in config.methods:
        if method.startswith("insight-"):
            kind = method.split("-")[1]
            tc = dataclasses.replace(
                config.train, supervision=kind, model=dataclasses.replace(config.train.model, kind=kind)
            )
            t0 = time.perf_counter()
            result = train_model(list(train), tc, progress=progress, desc=f"fold {fold} {kind}")
            training[method] = {
                "epochs": len(result.history),
                "best_epoch": result.best_epoch,
                "seconds": time.perf_counter() - t0,
            }
            logits = step_logits(result.model, test_feats)
            flags = result.threshold.decide(logits)
            score, thresholds[method] = expit(logits), result.threshold.value
            if models_dir is not None:
                meta = CheckpointMeta(
                    tc.model,
                    contract,
                    result.threshold,
                    Provenance(source=f"evaluate fold {fold}", seed=tc.seed),
                )
                save_checkpoint(models_dir / f"fold_{fold}" / method, result.model, meta)
        else:
            trigger = calibrate(config.conformal(method), _episode_inputs(train))
            score = step_scores(test_feats, trigger.config.score)
            flags, thresholds[method] = trigger.decide(score), trigger.tau
        flags = flags | failed
        outputs[method] = list(zip(_split_by_episode(score, test), _split_by_episode(flags, test)))
    return FoldPredictions(fold, tuple(test), outputs, thresholds, time.perf_counter() - start, training)


def run_folds(
    data: RolloutDataset,
    config: EvalConfig,
    test: RolloutDataset | None = None,
    out: Path | None = None,
    progress: bool = True,
) -> list[FoldPredictions]:
    """Predictions of every fold (cross-validation, or train on folds of `data` and test on `test`)."""
    if test is not None:
        data.contract.check_matches(test.contract, "--data", "--test")
    strong = [m for m in config.methods if train_labels(m) == "strong"]
    if strong and not any(s.label >= 0 for ep in data.episodes for s in ep.steps):
        raise InsightError(
            "methods", "only weak-label methods (insight-weak, cp-w-*) for data without step labels", strong
        )
    folds = episode_folds(len(data.episodes), config.folds, config.seed)
    models_dir = out / "models" if (out is not None and config.save_models) else None
    preds = []
    for k, held_out in enumerate(tqdm(folds, desc="folds", disable=not progress or None)):
        keep = np.setdiff1d(np.arange(len(data.episodes)), held_out)
        train_eps = [data.episodes[i] for i in keep]
        test_eps = list(test.episodes) if test is not None else [data.episodes[i] for i in held_out]
        preds.append(predict_fold(k, train_eps, test_eps, config, data.contract, models_dir, progress))
        log.info("fold %d done in %.1f s", k, preds[-1].seconds)
    return preds
