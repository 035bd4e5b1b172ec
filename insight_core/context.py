"""Context across steps: what a model with `context="previous"` reads besides a step's tokens.

The paper's model scores each step from its own token features only. A context model also reads,
broadcast over the step's tokens, the previous step's mean token features, the mean of all earlier
steps' means (both zeros at an episode's first step) and 1 where there is a previous step: each
token gets 3F + 1 input channels instead of F. On the default benchmark the previous step's
features carry signal that a step's own do not (docs/results/README.md, "Context across steps").
Torch-free: training, evaluation and the sidecar's episode states build the inputs here, and nowhere
else.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

CONTEXTS = ("none", "previous")


def input_width(context: str, n_features: int) -> int:
    """Input channels per token of a model: its features, plus its context's."""
    return n_features if context == "none" else 3 * n_features + 1


class StepContext:
    """The running context of one episode: `inputs(x)` is a step's model input (T, 3F + 1) from
    the steps observed so far; `observe(x)` then adds the step. The sidecar restores one from
    each step's episode state; `with_step_context` runs one over a recorded episode."""

    __slots__ = ("_prev", "_total", "_steps")

    def __init__(self, prev: np.ndarray | None = None, total: np.ndarray | None = None,
                 steps: int = 0) -> None:
        """An empty context, or one restored from `means()` of an earlier one."""
        self._prev = prev  # (F,) float64: the previous step's mean
        self._total = total  # (F,) float64: the sum of earlier steps' means
        self._steps = steps

    def means(self) -> tuple[np.ndarray | None, np.ndarray | None, int]:
        """(previous step's mean, sum of the steps' means, steps observed): what restores it."""
        return self._prev, self._total, self._steps

    def inputs(self, x: np.ndarray) -> np.ndarray:
        f = x.shape[1]
        ctx = np.zeros(2 * f + 1, dtype=np.float64)
        if self._steps:
            ctx[:f], ctx[f:2 * f], ctx[-1] = self._prev, self._total / self._steps, 1.0
        tokens = np.broadcast_to(ctx.astype(np.float32), (x.shape[0], ctx.size))
        return np.concatenate([x, tokens], axis=1)

    def observe(self, x: np.ndarray) -> None:
        self._prev = x.mean(axis=0, dtype=np.float64)
        self._total = self._prev.copy() if self._total is None else self._total + self._prev
        self._steps += 1


def model_inputs(steps: Sequence[np.ndarray], context: str) -> list[np.ndarray]:
    """What a model with `context` reads for one episode's step features [(T_i, F)] in order: the
    features themselves, or `with_step_context` of them."""
    return list(steps) if context == "none" else with_step_context(steps)


def with_step_context(steps: Sequence[np.ndarray]) -> list[np.ndarray]:
    """One episode's step features [(T_i, F)], in step order -> [(T_i, 3F + 1)] float32: each
    token's F features, then the previous step's mean, the mean of all earlier steps' means and
    the has-a-previous-step flag."""
    context, out = StepContext(), []
    for x in steps:
        out.append(context.inputs(x))
        context.observe(x)
    return out
