"""numpy arrays -> insight.v1 request messages (little-endian float32 with explicit shapes).

The three payload forms: `features_request` (precomputed features [T, 4], already trimmed),
`top_k_request` (top-K logits [T_raw, K] descending + per-token log-normaliser and entropy, exact)
and `top_k_only_request` (top-K logits only, approximate). Raw forms cover ALL generated tokens;
the server applies the feature contract's trim. `TopKPayload` is what the logits builders
(`insight_client.logits`, `insight_client.logits_torch`) return: form 2 for one step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_core.errors import InsightError


@dataclass(frozen=True)
class TopKPayload:
    """One step's exact top-K payload, host-side float32 arrays."""

    logits: np.ndarray  # (T, K) the K largest logits of each generated token, descending
    log_normalizer: np.ndarray  # (T,) logsumexp over the full vocabulary
    entropy: np.ndarray  # (T,) Shannon entropy (nats) over the full vocabulary
    chosen_logit: np.ndarray | None = None  # (T,) logit of the sampled token; None: greedy (the top one)

    def __post_init__(self) -> None:
        if self.logits.ndim != 2:
            raise InsightError("logits", "shape (T, K)", f"shape {self.logits.shape}")
        t = self.logits.shape[0]
        for name in ("log_normalizer", "entropy", "chosen_logit"):
            a = getattr(self, name)
            if a is not None and a.shape != (t,):
                raise InsightError(name, f"shape ({t},)", f"shape {a.shape}")

    @property
    def n_tokens(self) -> int:
        return self.logits.shape[0]

    def request(self, robot_id: str, episode_id: str, step_index: int, task: str = "",
                decode_failed: bool = False) -> pb.StepRequest:
        return top_k_request(self.logits, self.log_normalizer, self.entropy, robot_id, episode_id,
                             step_index, chosen_logit=self.chosen_logit, task=task,
                             decode_failed=decode_failed)


def float_array(values: object) -> pb.FloatArray:
    a = np.ascontiguousarray(np.asarray(values, dtype="<f4"))
    return pb.FloatArray(shape=list(a.shape), dtype=pb.DTYPE_FLOAT32, data=a.tobytes())


def _step(robot_id: str, episode_id: str, step_index: int, task: str,
          decode_failed: bool) -> pb.StepRequest:
    return pb.StepRequest(robot_id=robot_id, episode_id=episode_id, step_index=step_index,
                          task=task, decode_failed=decode_failed)


def features_request(features: object, robot_id: str, episode_id: str, step_index: int,
                     task: str = "", decode_failed: bool = False) -> pb.StepRequest:
    """Form 1: trimmed features [T, 4]."""
    req = _step(robot_id, episode_id, step_index, task, decode_failed)
    req.features.values.CopyFrom(float_array(features))
    return req


def top_k_request(logits: object, log_normalizer: object, entropy: object, robot_id: str,
                  episode_id: str, step_index: int, chosen_logit: object | None = None,
                  task: str = "", decode_failed: bool = False) -> pb.StepRequest:
    """Form 2 (exact): top-K logits [T_raw, K], log-normaliser [T_raw], entropy [T_raw]."""
    req = _step(robot_id, episode_id, step_index, task, decode_failed)
    req.top_k.logits.CopyFrom(float_array(logits))
    req.top_k.log_normalizer.CopyFrom(float_array(log_normalizer))
    req.top_k.entropy.CopyFrom(float_array(entropy))
    if chosen_logit is not None:
        req.top_k.chosen_logit.CopyFrom(float_array(chosen_logit))
    return req


def top_k_only_request(logits: object, robot_id: str, episode_id: str, step_index: int,
                       chosen_logit: object | None = None, task: str = "",
                       decode_failed: bool = False) -> pb.StepRequest:
    """Form 3 (approximate): top-K logits [T_raw, K] only."""
    req = _step(robot_id, episode_id, step_index, task, decode_failed)
    req.top_k_only.logits.CopyFrom(float_array(logits))
    if chosen_logit is not None:
        req.top_k_only.chosen_logit.CopyFrom(float_array(chosen_logit))
    return req
