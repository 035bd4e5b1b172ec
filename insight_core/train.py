"""Strong and weak training with the release's recipe (REFERENCE.md section 1).

Defaults: BCE with logits, Adam lr 1e-4, batch 16 steps (strong) or 4 episode bags (weak, with
bag augmentation, see `insight_core.batches`), up to 100 epochs, early stop with patience 10 on
validation loss (the best epoch's weights are kept), gradient clip 1.0, seed 1337, a 12%
validation split of episodes stratified by outcome. The decision threshold is probability 0.5,
or the best validation F1 (strong: steps; weak: episodes, flagged when any step is).
The loop knows nothing about the architecture beyond `step_logits` and the weak `forward`.
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.special import expit
from tqdm import tqdm

from insight_core.batches import augmented_bags, bag_batches, chunked_logits, labelled_steps, step_batches
from insight_core.checkpoint import Threshold
from insight_core.errors import InsightError
from insight_core.metrics import confusion, from_confusion
from insight_core.models import EpisodeScorer, StepScorer, build_model, pad_steps
from insight_core.records import EpisodeRecord
from insight_core.splits import stratified_split
from insight_core.train_config import TrainConfig

log = logging.getLogger(__name__)
@dataclass(frozen=True)
class TrainResult:
    """A trained model (eval mode, best epoch's weights) and how it got there."""

    model: StepScorer | EpisodeScorer
    threshold: Threshold
    # One dict per epoch: epoch, loss, val_loss, val_f1.
    history: tuple[dict[str, float], ...]
    best_epoch: int


def _bce(logits: np.ndarray, y: np.ndarray) -> float:
    return float(np.mean(np.logaddexp(0.0, logits) - y * logits))


def step_logits(model: StepScorer | EpisodeScorer, steps: Sequence[np.ndarray]) -> np.ndarray:
    """Step logits (N,) in eval mode (restores the previous mode)."""
    was_training = model.training
    model.eval()
    with torch.inference_mode():
        out = chunked_logits(lambda s: model.step_logits(*pad_steps(s)).double().numpy(), steps)
    model.train(was_training)
    return out


def _validation(model, episodes: Sequence[EpisodeRecord], kind: str) -> tuple[float, np.ndarray, np.ndarray]:
    """(loss, probabilities, labels) on validation: steps (strong) or whole episodes (weak)."""
    if kind == "strong":
        feats, y = labelled_steps(episodes)
        logits = step_logits(model, feats)
        return _bce(logits, y), expit(logits), y
    eps = [ep for ep in episodes if ep.outcome in (0, 1)]
    model.eval()
    losses, scores, ys = [], [], []
    with torch.inference_mode():
        for x, tm, sm, y in bag_batches([(ep, np.arange(len(ep.steps))) for ep in eps], 4, None):
            ep_logit, steps = model(x, tm, sm)
            losses.append(
                torch.nn.functional.binary_cross_entropy_with_logits(ep_logit, y, reduction="sum").item()
            )
            scores.extend(steps.masked_fill(~sm, float("-inf")).amax(dim=1).double().numpy())
            ys.extend(y.numpy())
    model.train()
    return sum(losses) / max(len(eps), 1), expit(np.array(scores)), np.array(ys)


def best_f1_threshold(prob: np.ndarray, y: np.ndarray) -> float:
    """The probability cut (help iff prob >= cut) with the best F1; ties: the one nearest 0.5."""
    candidates = np.unique(np.clip(np.r_[prob, 0.5], 1e-6, 1 - 1e-6))
    f1 = np.array([from_confusion(confusion(y, prob >= c))["f1"] for c in candidates])
    best = candidates[f1 == f1.max()]
    return float(best[np.argmin(np.abs(best - 0.5))])


def train_model(
    episodes: Sequence[EpisodeRecord],
    config: TrainConfig,
    *,
    val_episodes: Sequence[EpisodeRecord] | None = None,
    progress: bool = True,
    desc: str = "train",
) -> TrainResult:
    """Train on `episodes` (validation split from them unless `val_episodes` is given)."""
    kind = config.supervision
    if val_episodes is None:
        outcomes = np.array([ep.outcome for ep in episodes])
        tr, va = stratified_split(outcomes, config.val_fraction, config.seed)
        val_episodes = [episodes[i] for i in va]
        episodes = [episodes[i] for i in tr]
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    model = build_model(config.model).train()
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    loss_fn = torch.nn.BCEWithLogitsLoss()
    feats, labels = labelled_steps(episodes) if kind == "strong" else ([], None)
    if kind == "strong" and not feats:
        raise InsightError("data", "training steps with a known strong label (0 or 1)", "none")
    if kind == "weak" and not any(ep.outcome in (0, 1) for ep in episodes):
        raise InsightError("data", "training episodes with a known outcome (0 or 1)", "none")
    has_val = (
        bool(labelled_steps(val_episodes)[0])
        if kind == "strong"
        else any(ep.outcome in (0, 1) for ep in val_episodes)
    )
    best = (float("inf"), 0, copy.deepcopy(model.state_dict()))
    history: list[dict[str, float]] = []
    bar = tqdm(range(1, config.max_epochs + 1), desc=desc, disable=not progress or None, leave=False)
    for epoch in bar:
        if kind == "strong":
            batches = step_batches(feats, labels, config.batch_steps, rng)
        else:
            batches = bag_batches(augmented_bags(episodes, config.augment, rng), config.batch_episodes, rng)
        total, n = 0.0, 0
        for batch in batches:
            if kind == "strong":
                x, mask, y = batch
                out = model.step_logits(x, mask)
            else:
                x, tm, sm, y = batch
                out = model(x, tm, sm)[0]
            loss = loss_fn(out, y)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.clip)
            opt.step()
            total, n = total + loss.item() * len(y), n + len(y)
        row = {"epoch": epoch, "loss": total / max(n, 1)}
        if has_val:
            val_loss, prob, y_val = _validation(model, val_episodes, kind)
            row |= {"val_loss": val_loss, "val_f1": from_confusion(confusion(y_val, prob >= 0.5))["f1"]}
            if val_loss < best[0]:
                best = (val_loss, epoch, copy.deepcopy(model.state_dict()))
        history.append(row)
        bar.set_postfix({k: f"{v:.3f}" for k, v in row.items() if k != "epoch"})
        log.debug("%s epoch %d: %s", desc, epoch, row)
        if has_val and epoch - best[1] >= config.patience:
            break
    if has_val:
        model.load_state_dict(best[2])
    best_epoch = best[1] if has_val else len(history)
    value = config.threshold_value
    if config.threshold == "best_f1" and has_val:
        _, prob, y_val = _validation(model, val_episodes, kind)
        value = best_f1_threshold(prob, y_val)
    return TrainResult(model.eval(), Threshold(value, "probability"), tuple(history), best_epoch)
