"""In-memory rollout records: steps, episodes and datasets, validated on construction.

A `RolloutDataset` is what the research pipeline trains and evaluates on. Its on-disk form is
`insight_core.research.datasets` (Parquet); its hand-writable interchange form is
`insight_core.research.npz_io`.
Codings (also the npz interchange's): step `label` 1 = help, 0 = no help, -1 = unknown; episode
`outcome` 1 = failure, 0 = success, -1 = unknown.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from insight_core.contract import FeatureContract
from insight_core.errors import ContractMismatch, InsightError
from insight_core.features import validate_features

LABELS = (-1, 0, 1)  # unknown, no help, help
OUTCOMES = (-1, 0, 1)  # unknown, success, failure
RAW_FIELDS = ("log_normalizer", "entropy", "chosen_logit")


def _float32(value: object, field_name: str, rank: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        raise InsightError(field_name, "a real-valued array", f"dtype {arr.dtype}")
    if arr.ndim != rank:
        raise InsightError(field_name, f"a rank-{rank} array", f"shape {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    if np.isnan(arr).any() or np.isposinf(arr).any():
        raise InsightError(field_name, "no NaN or +inf values", "NaN or +inf")
    return arr


def _int_code(value: object, allowed: tuple[int, ...], field_name: str) -> int:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | np.integer)
        or int(value) not in allowed
    ):
        raise InsightError(field_name, f"one of {list(allowed)}", value)
    return int(value)


@dataclass(frozen=True)
class StepRecord:
    """One control step of an episode."""

    # Step index within its episode (>= 0; strictly increasing along the episode).
    index: int
    # (T, 4) float32 [AU, EU, entropy, logp], already trimmed per the dataset's contract.
    features: np.ndarray
    # Strong label: 1 = help, 0 = no help, -1 = unknown.
    label: int
    # The step's action tokens failed to decode (a help reason of its own).
    decode_failed: bool = False
    # (T_raw, K) float32 top-K logits, descending, of ALL generated tokens (untrimmed), or None.
    top_k_logits: np.ndarray | None = None
    # (T_raw,) full-vocabulary logsumexp per generated token, or None.
    log_normalizer: np.ndarray | None = None
    # (T_raw,) full-vocabulary entropy (nats) per generated token, or None.
    entropy: np.ndarray | None = None
    # (T_raw,) logit of the generated token, or None (then: the largest logit).
    chosen_logit: np.ndarray | None = None

    def __post_init__(self) -> None:
        if (
            isinstance(self.index, bool)
            or not isinstance(self.index, int | np.integer)
            or self.index < 0
        ):
            raise InsightError("index", "an integer >= 0", self.index)
        object.__setattr__(self, "index", int(self.index))
        x = _float32(self.features, "features", 2)
        if x.shape[0] < 1 or x.shape[1] != 4:
            raise InsightError("features", "shape (T, 4) with T >= 1", f"shape {x.shape}")
        object.__setattr__(self, "features", x)
        object.__setattr__(self, "label", _int_code(self.label, LABELS, "label"))
        if not isinstance(self.decode_failed, bool | np.bool_):
            raise InsightError("decode_failed", "a bool", self.decode_failed)
        object.__setattr__(self, "decode_failed", bool(self.decode_failed))
        if self.top_k_logits is None:
            extra = [n for n in RAW_FIELDS if getattr(self, n) is not None]
            if extra:
                raise InsightError(extra[0], "None unless top_k_logits is given", "an array")
            return
        topk = _float32(self.top_k_logits, "top_k_logits", 2)
        if topk.shape[0] < 1 or topk.shape[1] < 1:
            raise InsightError(
                "top_k_logits", "a non-empty (T_raw, K) array", f"shape {topk.shape}"
            )
        object.__setattr__(self, "top_k_logits", topk)
        for name in RAW_FIELDS:
            value = getattr(self, name)
            if value is not None:
                arr = _float32(value, name, 1)
                if arr.shape != (topk.shape[0],):
                    raise InsightError(
                        name, f"shape ({topk.shape[0]},) like top_k_logits", f"shape {arr.shape}"
                    )
                object.__setattr__(self, name, arr)

    @property
    def n_tokens(self) -> int:
        return int(self.features.shape[0])


@dataclass(frozen=True)
class EpisodeRecord:
    """One rollout: its provenance, outcome and steps."""

    # Unique id within a dataset (non-empty).
    episode_id: str
    # The robot that ran it.
    robot_id: str
    # Task name (e.g. "pick-place").
    task: str
    # Setting tag: "in_distribution", "shift", "ood", ...
    split: str
    # 1 = failure, 0 = success, -1 = unknown.
    outcome: int
    # The policy (checkpoint) that produced the rollout.
    policy_id: str
    # Steps in order of strictly increasing index; at least one.
    steps: tuple[StepRecord, ...]

    def __post_init__(self) -> None:
        for name in ("episode_id", "robot_id", "task", "split", "policy_id"):
            value = getattr(self, name)
            if not isinstance(value, str) or (name in ("episode_id", "split") and not value):
                raise InsightError(
                    name,
                    "a non-empty string" if name in ("episode_id", "split") else "a string",
                    value,
                )
        object.__setattr__(self, "outcome", _int_code(self.outcome, OUTCOMES, "outcome"))
        steps = tuple(self.steps)
        if not steps:
            raise InsightError("steps", "at least one step", "none")
        for i, s in enumerate(steps):
            if not isinstance(s, StepRecord):
                raise InsightError(f"steps[{i}]", "a StepRecord", type(s).__name__)
            if i and s.index <= steps[i - 1].index:
                raise InsightError(
                    f"steps[{i}].index", f"> {steps[i - 1].index} (strictly increasing)", s.index
                )
        object.__setattr__(self, "steps", steps)

    @property
    def labels(self) -> np.ndarray:
        return np.array([s.label for s in self.steps], dtype=np.int64)  # (S,)


def check_step(step: StepRecord, contract: FeatureContract, where: str) -> None:
    """Raise InsightError (naming `where`) when a step does not fit the contract."""
    validate_features(step.features, contract, f"{where}.features")
    if step.top_k_logits is None:
        return
    t_raw, k = step.top_k_logits.shape
    if k < contract.top_k:
        raise ContractMismatch(
            f"{where}.top_k_logits", f">= contract.top_k = {contract.top_k} logits", k
        )
    expected = t_raw - contract.head_trim - contract.tail_trim
    if expected != step.n_tokens:
        raise InsightError(
            f"{where}.features",
            f"{expected} tokens (T_raw {t_raw} minus the contract's "
            f"head/tail trim {contract.head_trim}/{contract.tail_trim})",
            step.n_tokens,
        )


def check_episode(episode: EpisodeRecord, contract: FeatureContract) -> None:
    for s in episode.steps:
        check_step(s, contract, f"episodes[{episode.episode_id}].steps[{s.index}]")


@dataclass(frozen=True)
class RolloutDataset:
    """Episodes under one feature contract, with free-form provenance."""

    # The contract every step's features were computed under.
    contract: FeatureContract
    # Episodes with unique ids.
    episodes: tuple[EpisodeRecord, ...]
    # Provenance (seeds, versions, source): string keys and values.
    metadata: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.contract, FeatureContract):
            raise InsightError("contract", "a FeatureContract", type(self.contract).__name__)
        episodes = tuple(self.episodes)
        seen: set[str] = set()
        for i, ep in enumerate(episodes):
            if not isinstance(ep, EpisodeRecord):
                raise InsightError(f"episodes[{i}]", "an EpisodeRecord", type(ep).__name__)
            if ep.episode_id in seen:
                raise InsightError(
                    f"episodes[{i}].episode_id",
                    "unique episode ids",
                    f"duplicate {ep.episode_id!r}",
                )
            seen.add(ep.episode_id)
            check_episode(ep, self.contract)
        object.__setattr__(self, "episodes", episodes)
        if not isinstance(self.metadata, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in self.metadata.items()
        ):
            raise InsightError("metadata", "a dict of strings to strings", self.metadata)

    @property
    def n_steps(self) -> int:
        return sum(len(ep.steps) for ep in self.episodes)

    def subset(self, indices: Iterable[int]) -> RolloutDataset:
        """The episodes at `indices` (in that order), same contract and metadata."""
        return RolloutDataset(
            self.contract, tuple(self.episodes[i] for i in indices), dict(self.metadata)
        )


def merge_datasets(datasets: Iterable[RolloutDataset]) -> RolloutDataset:
    """Concatenate datasets sharing one contract; episode ids must stay unique.

    Metadata keys of dataset i become "i.<key>" (a single dataset keeps its own).
    """
    parts = list(datasets)
    if not parts:
        raise InsightError("datasets", "at least one dataset", "none")
    for i, d in enumerate(parts[1:], start=1):
        parts[0].contract.check_matches(d.contract, "dataset 0", f"dataset {i}")
    metadata = {f"{i}.{k}": v for i, d in enumerate(parts) for k, v in d.metadata.items()}
    if len(parts) == 1:
        metadata = dict(parts[0].metadata)
    return RolloutDataset(
        parts[0].contract, tuple(ep for d in parts for ep in d.episodes), metadata
    )


def summarize(dataset: RolloutDataset) -> dict[str, dict[str, int]]:
    """Counts by split: episodes, steps, step labels (help/no_help/unknown), outcomes."""
    out: dict[str, dict[str, int]] = {}
    names = {
        "label": {1: "help", 0: "no_help", -1: "unknown"},
        "outcome": {1: "failure", 0: "success", -1: "unknown"},
    }
    for ep in dataset.episodes:
        row = out.setdefault(
            ep.split,
            {
                "episodes": 0,
                "steps": 0,
                "steps_help": 0,
                "steps_no_help": 0,
                "steps_unknown": 0,
                "decode_failed": 0,
                "failure": 0,
                "success": 0,
                "outcome_unknown": 0,
            },
        )
        row["episodes"] += 1
        row["steps"] += len(ep.steps)
        for s in ep.steps:
            row[f"steps_{names['label'][s.label]}"] += 1
            row["decode_failed"] += s.decode_failed
        outcome = names["outcome"][ep.outcome]
        row["outcome_unknown" if outcome == "unknown" else outcome] += 1
    return out
