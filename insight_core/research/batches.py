"""Training batches: labelled steps for the strong model, episode bags for the weak model.

Tensors are built once per fold (`StepTable`: every step padded once, sliced per batch to that
batch's longest step), so a batch costs an index and a slice, not a Python loop over steps.
Batch composition is the release's: a permutation of the steps (strong) or bags (weak) under the
training seed, cut into batches of 16 steps or 4 bags.

Weak-model bag augmentation (the release's idea, our parameters): each epoch every training
episode gives its whole bag plus `augment` extra bags, each a random contiguous sub-sequence of
at least half its steps. A success's sub-sequence is still a success. A failure's sub-sequence
always keeps its anchor step, the step with the highest mean token entropy, so the bag keeps
the evidence that makes it a failure. A test bag is always one whole episode.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import torch

from insight_core.context import model_inputs
from insight_core.errors import InsightError
from insight_core.models import pad_steps
from insight_core.research.records import EpisodeRecord

Bag = tuple[EpisodeRecord, np.ndarray]  # an episode and the indices of the steps in the bag


class StepTable:
    """Steps [(T_i, F)] padded once: x (N, T_max, F) float32, lengths (N,), mask (N, T_max)."""

    def __init__(self, steps: Sequence[np.ndarray]):
        if not steps:
            raise InsightError("steps", "at least one step", "none")
        self.lengths = np.array([s.shape[0] for s in steps], dtype=np.int64)
        self.x, self.mask = pad_steps(steps, steps[0].shape[1])

    def __len__(self) -> int:
        return self.lengths.size

    def take(self, idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, T, F) and mask (B, T) of steps `idx`, T their longest."""
        t = int(self.lengths[idx].max())
        ti = torch.from_numpy(np.ascontiguousarray(idx, dtype=np.int64))
        return self.x[ti, :t], self.mask[ti, :t]


def episode_inputs(ep: EpisodeRecord, context: str = "none") -> list[np.ndarray]:
    """A model's inputs for each step of `ep`: its features [(T, F)], with a context model's
    channels appended (`insight_core.context`, from the episode's earlier steps)."""
    return model_inputs([s.features for s in ep.steps], context)


def labelled_steps(
    episodes: Sequence[EpisodeRecord], context: str = "none"
) -> tuple[list[np.ndarray], np.ndarray]:
    """Model inputs (`episode_inputs`) of the steps with a known strong label, and those labels (N,)
    float32."""
    feats, labels = [], []
    for ep in episodes:
        for s, x in zip(ep.steps, episode_inputs(ep, context)):
            if s.label in (0, 1):
                feats.append(x)
                labels.append(s.label)
    return feats, np.array(labels, dtype=np.float32)


def step_batches(
    table: StepTable, labels: np.ndarray, batch: int, rng: np.random.Generator | None
) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """(x (B, T, 4), mask (B, T), y (B,)) batches, shuffled when `rng` is given."""
    order = rng.permutation(len(table)) if rng is not None else np.arange(len(table))
    y_all = torch.from_numpy(labels)
    for i in range(0, len(order), batch):
        idx = order[i : i + batch]
        x, mask = table.take(idx)
        yield x, mask, y_all[torch.from_numpy(idx)]


def _anchor(ep: EpisodeRecord) -> int:
    return int(np.argmax([s.features[:, 2].mean() for s in ep.steps]))


def bag_indices(
    episodes: Sequence[EpisodeRecord], augment: int, rng: np.random.Generator
) -> list[tuple[int, np.ndarray]]:
    """(episode position, step indices) of the whole bag of every episode with a known outcome,
    plus `augment` sub-sequence bags each."""
    bags: list[tuple[int, np.ndarray]] = []
    for e, ep in enumerate(episodes):
        if ep.outcome not in (0, 1):
            continue
        n = len(ep.steps)
        bags.append((e, np.arange(n)))
        for _ in range(augment if n > 1 else 0):
            length = int(rng.integers(max(1, n // 2), n + 1))
            if ep.outcome == 1:
                a = _anchor(ep)
                start = int(rng.integers(max(0, a - length + 1), min(a, n - length) + 1))
            else:
                start = int(rng.integers(0, n - length + 1))
            bags.append((e, np.arange(start, start + length)))
    return bags


def augmented_bags(episodes: Sequence[EpisodeRecord], augment: int, rng: np.random.Generator) -> list[Bag]:
    """`bag_indices` with the episodes themselves."""
    return [(episodes[e], idx) for e, idx in bag_indices(episodes, augment, rng)]


class BagTable:
    """The steps of a fold's episodes in one `StepTable`, and the episodes' outcomes."""

    def __init__(self, episodes: Sequence[EpisodeRecord], context: str = "none"):
        self.steps = StepTable([x for ep in episodes for x in episode_inputs(ep, context)])
        self.offsets = np.cumsum([0] + [len(ep.steps) for ep in episodes])
        self.outcomes = np.array([float(ep.outcome) for ep in episodes], dtype=np.float32)

    def take(
        self, bags: Sequence[tuple[int, np.ndarray]]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """x (N, T, F) and mask (N, T) of the bags' steps, bag after bag; step_mask (B, S) with
        N True cells (row-major, so `logits[step_mask] = step logits` fills bag by bag); y (B,)."""
        flat = np.concatenate([self.offsets[e] + idx for e, idx in bags])
        sizes = np.array([idx.size for _, idx in bags])
        step_mask = torch.from_numpy(np.arange(sizes.max())[None, :] < sizes[:, None])
        x, mask = self.steps.take(flat)
        y = torch.from_numpy(self.outcomes[[e for e, _ in bags]])
        return x, mask, step_mask, y


def bag_batches(
    table: BagTable, bags: Sequence[tuple[int, np.ndarray]], batch: int, rng: np.random.Generator | None
) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]:
    """`BagTable.take` batches of `batch` bags, shuffled when `rng` is given."""
    order = rng.permutation(len(bags)) if rng is not None else np.arange(len(bags))
    for i in range(0, len(order), batch):
        yield table.take([bags[j] for j in order[i : i + batch]])


def pad_bags(bags: Sequence[Bag]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """x (B, S, T, 4), token_mask (B, S, T), step_mask (B, S), episode labels y (B,) float
    (the weak model's `forward` layout)."""
    s_max = max(idx.size for _, idx in bags)
    t_max = max(ep.steps[i].n_tokens for ep, idx in bags for i in idx)
    x = np.zeros((len(bags), s_max, t_max, 4), dtype=np.float32)
    token_mask = np.zeros((len(bags), s_max, t_max), dtype=bool)
    step_mask = np.zeros((len(bags), s_max), dtype=bool)
    for b, (ep, idx) in enumerate(bags):
        for j, i in enumerate(idx):
            f = ep.steps[i].features
            x[b, j, : f.shape[0]] = f
            token_mask[b, j, : f.shape[0]] = True
            step_mask[b, j] = True
    y = torch.tensor([float(ep.outcome) for ep, _ in bags])
    return torch.from_numpy(x), torch.from_numpy(token_mask), torch.from_numpy(step_mask), y


def chunked_logits(score_fn, steps: Sequence[np.ndarray], chunk: int = 512) -> np.ndarray:
    """Logits (N,) of `steps` via `score_fn(list of (T, 4)) -> (n,)`, length-sorted in chunks.

    Sorting by token count keeps padding small; results come back in input order.
    """
    order = np.argsort([s.shape[0] for s in steps], kind="stable")
    out = np.empty(len(steps), dtype=np.float64)
    for i in range(0, len(order), chunk):
        idx = order[i : i + chunk]
        out[idx] = np.asarray(score_fn([steps[j] for j in idx]), dtype=np.float64)
    return out
