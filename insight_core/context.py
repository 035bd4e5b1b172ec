"""Context across steps: what a model with `context="previous"` reads besides a step's tokens.

The paper's model scores each step from its own token features only. A context model also reads,
broadcast over the step's tokens, the previous step's mean token features, the mean of all earlier
steps' means (both zeros at an episode's first step) and 1 where there is a previous step: each
token gets 3F + 1 input channels instead of F. On the default benchmark the previous step's
features carry signal that a step's own do not (docs/results/README.md, "Context across steps").
Torch-free: training, evaluation and scoring build the inputs here, and nowhere else.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

CONTEXTS = ("none", "previous")


def input_width(context: str, n_features: int) -> int:
    """Input channels per token of a model: its features, plus its context's."""
    return n_features if context == "none" else 3 * n_features + 1


def with_step_context(steps: Sequence[np.ndarray]) -> list[np.ndarray]:
    """One episode's step features [(T_i, F)], in step order -> [(T_i, 3F + 1)] float32: each
    token's F features, then the previous step's mean, the mean of all earlier steps' means and
    the has-a-previous-step flag."""
    out = []
    total, prev = None, None
    for t, x in enumerate(steps):
        f = x.shape[1]
        ctx = np.zeros(2 * f + 1, dtype=np.float64)
        if t:
            ctx[:f], ctx[f:2 * f], ctx[-1] = prev, total / t, 1.0
        tokens = np.broadcast_to(ctx.astype(np.float32), (x.shape[0], ctx.size))
        out.append(np.concatenate([x, tokens], axis=1))
        prev = x.mean(axis=0, dtype=np.float64)
        total = prev.copy() if total is None else total + prev
    return out
