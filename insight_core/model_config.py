"""`ModelConfig`: the hyperparameters of both INSIGHT models (torch-free, so the CLI and
checkpoint metadata can use it without importing torch). The modules are in `insight_core.models`.
"""

from __future__ import annotations

from dataclasses import dataclass

from insight_core.context import CONTEXTS, input_width
from insight_core.errors import InsightError

MODEL_KINDS = ("strong", "weak")
POOLINGS = ("lse", "max", "noisy_or")


@dataclass(frozen=True)
class ModelConfig:
    """Hyperparameters of both models; defaults are the official release's."""

    # "strong" (step labels, StepScorer) or "weak" (episode outcomes, EpisodeScorer).
    kind: str = "strong"
    # Features per token ([AU, EU, entropy, logp]).
    n_features: int = 4
    # Width of the token encoder.
    d_model: int = 64
    # Attention heads of each encoder layer.
    n_heads: int = 4
    # Encoder layers.
    n_layers: int = 1
    # Feed-forward width of each encoder layer (PyTorch's default).
    d_ff: int = 2048
    # Dropout inside the encoder layers (PyTorch's default).
    dropout: float = 0.1
    # Hidden width of the additive attention pooling, score = w(tanh(v(z))).
    pool_hidden: int = 32
    # Hidden width of the head Linear(d, h) -> ReLU -> Linear(h, 1).
    head_hidden: int = 32
    # Rows of the sinusoidal positional table (bounds tokens per step).
    max_positions: int = 4096
    # Weak model only: how step logits become an episode logit.
    pooling: str = "lse"
    # Weak model only: temperature of log-sum-exp pooling, logsumexp(lambda * l) / lambda.
    lse_lambda: float = 6.0
    # "none" (the paper's: a step's own tokens) or "previous" (also the earlier steps' mean
    # features, `insight_core.context`; not the release's).
    context: str = "none"

    @property
    def input_width(self) -> int:
        """Input channels per token: the features, plus the context's."""
        return input_width(self.context, self.n_features)

    def __post_init__(self) -> None:
        if self.kind not in MODEL_KINDS:
            raise InsightError("kind", f"one of {list(MODEL_KINDS)}", self.kind)
        if self.pooling not in POOLINGS:
            raise InsightError("pooling", f"one of {list(POOLINGS)}", self.pooling)
        if self.context not in CONTEXTS:
            raise InsightError("context", f"one of {list(CONTEXTS)}", self.context)
        for name in (
            "n_features",
            "d_model",
            "n_heads",
            "n_layers",
            "d_ff",
            "pool_hidden",
            "head_hidden",
            "max_positions",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InsightError(name, "an integer >= 1", value)
        if self.d_model % self.n_heads or self.d_model % 2:
            raise InsightError("d_model", f"an even multiple of n_heads = {self.n_heads}", self.d_model)
        if not 0 <= self.dropout < 1:
            raise InsightError("dropout", "a number in [0, 1)", self.dropout)
        if not self.lse_lambda > 0:
            raise InsightError("lse_lambda", "a number > 0", self.lse_lambda)
