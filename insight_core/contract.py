"""The feature contract: what a step's features mean, stored with every dataset and checkpoint."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from insight_core.errors import ContractMismatch, InsightError

# The official release's feature order (REFERENCE.md section 1). `logp` is the log-softmax of the
# generated token (the release stores it under the misleading key `perplexity`).
FEATURE_NAMES: tuple[str, ...] = ("au", "eu", "entropy", "logp")
ENTROPY_VOCABS = ("full", "top_k")


@dataclass(frozen=True)
class FeatureContract:
    """How raw per-token distributions become the `[T, 4]` features a model reads."""

    # Order of the 4 per-token features; fixed by the official checkpoints.
    feature_names: tuple[str, ...] = FEATURE_NAMES
    # Generated tokens dropped at the start of each step (pi0-FAST's "Action: " wrapper).
    head_trim: int = 3
    # Generated tokens dropped at the end of each step (pi0-FAST's "|" and <eos>).
    tail_trim: int = 2
    # Number of largest logits forming the Dirichlet evidence for AU / EU.
    top_k: int = 30
    # Evidence floor: alpha_k = relu(z_k) + evidence_floor (avoids NaN on negative logits).
    evidence_floor: float = 1e-6
    # Most action tokens (after trimming) one step may carry.
    max_tokens: int = 256
    # Which logits the entropy is taken over: the full vocabulary, or the renormalised top-K.
    entropy_vocab: str = "full"

    def __post_init__(self) -> None:
        if tuple(self.feature_names) != FEATURE_NAMES:
            raise InsightError("feature_names", f"{list(FEATURE_NAMES)}", list(self.feature_names))
        for name in ("head_trim", "tail_trim"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise InsightError(name, "an integer >= 0", value)
        for name in ("top_k", "max_tokens"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InsightError(name, "an integer >= 1", value)
        floor = self.evidence_floor
        if not isinstance(floor, int | float) or isinstance(floor, bool) or not 0 < floor < 1:
            raise InsightError("evidence_floor", "a number in (0, 1)", floor)
        if self.entropy_vocab not in ENTROPY_VOCABS:
            raise InsightError("entropy_vocab", f"one of {list(ENTROPY_VOCABS)}", self.entropy_vocab)

    @property
    def n_features(self) -> int:
        return len(self.feature_names)

    def replace(self, **changes: Any) -> FeatureContract:
        return dataclasses.replace(self, **changes)

    def check_matches(self, other: FeatureContract, this: str, that: str) -> None:
        """Raise ContractMismatch naming the first field where `other` differs from `self`."""
        for f in dataclasses.fields(self):
            mine, theirs = getattr(self, f.name), getattr(other, f.name)
            if mine != theirs:
                raise ContractMismatch(f"contract.{f.name}", f"{mine!r} ({this})", f"{theirs!r} ({that})")


DEFAULT_CONTRACT = FeatureContract()
