"""A decoded step, transport-independent: identity, payload form and its arrays -> features.

The transports decode their wire messages into `StepInput` (shapes already checked); everything
after that (features, batching, episode states) is shared. Feature math is `insight_core.features`.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from insight_core.contract import FeatureContract
from insight_core.errors import InsightError
from insight_core.features import (
    Features,
    TopK,
    features_from_topk,
    features_from_topk_many,
    validate_features,
)

# The payload forms of ARCHITECTURE.md, with the arrays each may carry (required, optional).
FORMS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "features": (("values",), ()),
    "top_k": (("logits", "log_normalizer", "entropy"), ("chosen_logit",)),
    "top_k_only": (("logits",), ("chosen_logit",)),
}
# Robot ids become Zenoh key segments: no '/', '*', '$', '?', '#'.
_ID = re.compile(r"^[A-Za-z0-9_.:-]{1,128}$")


# Longest task instruction, in UTF-8 bytes (a session keeps it while the episode is open).
MAX_TASK_BYTES = 4096


def check_id(value: str, field: str) -> str:
    if not _ID.match(value):
        raise InsightError(field, "1-128 characters of [A-Za-z0-9_.:-]", repr(value[:140]))
    return value


def check_task(value: str) -> str:
    n = len(value.encode("utf-8", "surrogatepass"))
    if n > MAX_TASK_BYTES:
        raise InsightError("task", f"at most {MAX_TASK_BYTES} bytes of UTF-8", f"{n} bytes")
    return value


@dataclass(frozen=True)
class StepInput:
    """One step as the core sees it."""

    robot_id: str  # who sends it (a Zenoh key segment)
    episode_id: str  # the robot's episode
    step_index: int  # 0-based, increasing within the episode
    task: str  # free-text instruction (not scored)
    decode_failed: bool  # the action tokens failed to decode: help regardless of the model
    form: str  # one of FORMS
    arrays: Mapping[str, np.ndarray]  # the form's arrays by name, float32, shapes as sent
    episode_state: bytes = b""  # the previous reply's sealed state (empty at step 0)
    # the robot's own fail-safe / refused decisions since its last accepted step: ((cause, n), ...),
    # causes already bounded to CLIENT_FAIL_SAFE_CAUSES (wire.client_fail_safes_from_proto)
    client_fail_safes: tuple[tuple[str, int], ...] = ()

    def __post_init__(self) -> None:
        check_id(self.robot_id, "robot_id")
        check_id(self.episode_id, "episode_id")
        check_task(self.task)
        if self.form not in FORMS:
            raise InsightError("payload", f"one of {list(FORMS)}", self.form)
        required, optional = FORMS[self.form]
        missing = [n for n in required if n not in self.arrays]
        if missing:
            raise InsightError(f"{self.form}.{missing[0]}", "an array (required by this payload form)",
                               "nothing")
        extra = sorted(set(self.arrays) - set(required) - set(optional))
        if extra:
            raise InsightError(self.form, f"only the arrays {list(required + optional)}", extra)

    @property
    def tokens(self) -> int:
        """Tokens sent (before the contract's trim): what the batcher buckets steps by."""
        return len(self.arrays["values" if self.form == "features" else "logits"])

    def digest(self) -> bytes:
        """Identity of the payload (recordings tell an idempotent retry from a conflicting repeat by it)."""
        h = hashlib.blake2b(digest_size=16)
        h.update(f"{self.form}|{self.decode_failed}".encode())
        for name in sorted(self.arrays):
            a = self.arrays[name]
            h.update(f"|{name}{a.shape}".encode())
            h.update(np.ascontiguousarray(a).tobytes())
        return h.digest()


def step_features(step: StepInput, contract: FeatureContract) -> Features:
    """The step's trimmed features `(T, 4)` under `contract` (raises InsightError on bad input)."""
    if step.form == "features":
        values = validate_features(step.arrays["values"], contract, "features.values")
        return Features(values, approximate=False)
    logits, *rest = _top_k(step)
    return features_from_topk(logits, contract, *rest)


def steps_features(steps: list[StepInput], contract: FeatureContract) -> list[Features | InsightError]:
    """`step_features` of each step, in order, the top-K payloads' rows in one numpy pass
    (`features_from_topk_many`, bit for bit the same); a refused step gets its InsightError in
    its place, the others their features."""
    out: list[Features | InsightError | None] = [None] * len(steps)
    top_k = [i for i, s in enumerate(steps) if s.form != "features"]
    for i, f in zip(top_k, features_from_topk_many([_top_k(steps[i]) for i in top_k], contract), strict=True):
        out[i] = f
    for i, s in enumerate(steps):
        if s.form == "features":
            try:
                out[i] = step_features(s, contract)
            except InsightError as e:
                out[i] = e
    return out  # type: ignore[return-value] - every entry is set above


def _top_k(step: StepInput) -> TopK:
    """A top_k or top_k_only step's arrays (top_k_only: no normaliser and entropy)."""
    a = step.arrays
    return a["logits"], a.get("log_normalizer"), a.get("entropy"), a.get("chosen_logit")
