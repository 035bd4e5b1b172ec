"""`TrainConfig`: one training run's settings, the release's recipe by default (torch-free, so
the CLI can build its options without importing torch). The loop is `insight_core.research.train`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from insight_core.errors import InsightError
from insight_core.model_config import ModelConfig

THRESHOLD_MODES = ("fixed", "best_f1")
PRECISIONS = ("fp32", "bf16")
CLASS_WEIGHTS = ("none", "balanced")


@dataclass(frozen=True)
class TrainConfig:
    """One training run; defaults are the release's recipe."""

    # "strong" (step labels) or "weak" (episode outcomes).
    supervision: str = "strong"
    # Adam learning rate.
    lr: float = 1e-4
    # Steps per batch (strong).
    batch_steps: int = 16
    # Episode bags per batch (weak).
    batch_episodes: int = 4
    # Most epochs.
    max_epochs: int = 100
    # Epochs without a better validation loss before stopping.
    patience: int = 10
    # Gradient-norm clip.
    clip: float = 1.0
    # Seed of weights, dropout, shuffles, augmentation and the validation split.
    seed: int = 1337
    # Share of training episodes held out for validation (stratified by outcome); 0: none.
    val_fraction: float = 0.12
    # "fixed" (probability `threshold_value`) or "best_f1" (chosen on validation).
    threshold: str = "fixed"
    # The fixed probability threshold.
    threshold_value: float = 0.5
    # Weak only: extra sub-sequence bags per episode per epoch.
    augment: int = 1
    # Training forward pass: "fp32", or "bf16" CPU autocast (opt-in; see bench/train_speed.py).
    precision: str = "fp32"
    # "none" (the release's plain BCE) or "balanced": help examples (steps, or failed episodes for
    # weak) weigh n_negative / n_positive of the fit set in the training and validation loss.
    class_weight: str = "none"
    # Model hyperparameters (the kind is set from `supervision`).
    model: ModelConfig = field(default_factory=ModelConfig)

    def __post_init__(self) -> None:
        if self.supervision not in ("strong", "weak"):
            raise InsightError("supervision", "one of ['strong', 'weak']", self.supervision)
        if self.threshold not in THRESHOLD_MODES:
            raise InsightError("threshold", f"one of {list(THRESHOLD_MODES)}", self.threshold)
        if self.class_weight not in CLASS_WEIGHTS:
            raise InsightError("class_weight", f"one of {list(CLASS_WEIGHTS)}", self.class_weight)
        if self.precision not in PRECISIONS:
            raise InsightError("precision", f"one of {list(PRECISIONS)}", self.precision)
        for name in ("batch_steps", "batch_episodes", "max_epochs", "patience"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise InsightError(name, "an integer >= 1", getattr(self, name))
        if not isinstance(self.augment, int) or self.augment < 0:
            raise InsightError("augment", "an integer >= 0", self.augment)
        if not (self.lr > 0 and self.clip > 0):
            raise InsightError("lr/clip", "numbers > 0", (self.lr, self.clip))
        if not 0 < self.threshold_value < 1:
            raise InsightError("threshold_value", "a probability in (0, 1)", self.threshold_value)
        if self.model.kind != self.supervision:
            object.__setattr__(self, "model", dataclasses.replace(self.model, kind=self.supervision))
