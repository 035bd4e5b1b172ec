"""`Scorer`: a loaded checkpoint that turns steps' features into help logits and decisions.

The one object the CLI, the sidecar's transports, the benchmarks and the tests all score with.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from insight_core.checkpoint import CheckpointMeta, load_checkpoint, model_version, read_meta
from insight_core.context import StepContext, model_inputs
from insight_core.contract import FeatureContract
from insight_core.features import validate_features
from insight_core.models import EpisodeScorer, StepScorer, pad_steps
from insight_core.runtime import Runtime, load_runtime


@dataclass(frozen=True)
class StepScores:
    """Scores of a batch of steps, in input order."""

    logits: np.ndarray  # (N,) float64
    probabilities: np.ndarray  # (N,) float64
    help: np.ndarray  # (N,) bool: the threshold was reached


class Scorer:
    """A model in eval mode with its contract, threshold and runtime (insight_core.runtime)."""

    def __init__(self, model: StepScorer | EpisodeScorer, meta: CheckpointMeta, version: str,
                 runtime: Runtime | None = None):
        self.model = model.eval()
        self.meta = meta
        self.version = version
        self.runtime = runtime or load_runtime(self.model, "", "eager")

    @classmethod
    def from_checkpoint(cls, path: str | Path, runtime: str = "eager",
                        cache_dir: str | Path | None = None) -> Scorer:
        """Load a checkpoint; `runtime` is one of insight_core.runtime.RUNTIMES (eager is the reference)."""
        model, meta = load_checkpoint(path)
        _, sha = read_meta(path)
        rt = load_runtime(model, sha, runtime, cache_dir)
        # reduced precision gives other logits: a version of its own (`+bf16`)
        return cls(model, meta, version=model_version(meta, sha, "" if rt.exact else rt.name), runtime=rt)

    @property
    def contract(self) -> FeatureContract:
        return self.meta.contract

    @property
    def kind(self) -> str:
        return self.meta.model.kind

    def model_input(self, features: np.ndarray, context: StepContext) -> np.ndarray:
        """What the model reads for a validated step (T, F): the features, or (a model with
        context across steps) the features and `context`, the episode's steps before it."""
        return features if self.meta.model.context == "none" else context.inputs(features)

    @torch.inference_mode()
    def step_logits(self, steps: Sequence[np.ndarray]) -> np.ndarray:
        """Logits (N,) of model inputs [(T_i, model.input_width) float32] (`model_input`), scored
        in one padded batch."""
        x, mask = pad_steps(steps, self.meta.model.input_width)
        return self.runtime.forward(x, mask).double().numpy()

    def score(self, steps: Sequence[object]) -> StepScores:
        """Validate raw feature arrays, score them, and apply the checkpoint's threshold. The
        steps are one episode's, in order: a context model reads each step's predecessors."""
        checked = [validate_features(s, self.contract, f"steps[{i}]") for i, s in enumerate(steps)]
        logits = self.step_logits(model_inputs(checked, self.meta.model.context))
        return StepScores(logits, 1.0 / (1.0 + np.exp(-logits)), self.meta.threshold.decide(logits))
