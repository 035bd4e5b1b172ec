"""Strong and weak training with the release's recipe (REFERENCE.md section 1).

Defaults: BCE with logits, Adam lr 1e-4, batch 16 steps (strong) or 4 episode bags (weak, with
bag augmentation, see `insight_core.research.batches`), up to 100 epochs, early stop with patience 10 on
validation loss (the best epoch's weights are kept), gradient clip 1.0, seed 1337, a 12%
validation split of episodes stratified by outcome. The decision threshold is probability 0.5,
or the best validation F1 (strong: steps; weak: episodes, flagged when any step is).

Speed without touching the recipe (bench/train_speed.py measures it against the release's loop):
a fold's steps are padded into tensors once (`insight_core.research.batches`), the encoder layers
run on the real tokens only (`packed_step_logits`, beside the model in `insight_core.models`:
projections, the 64 x 2048 feed-forward that dominates and the norms on real tokens packed back to
back, attention in groups of steps of similar length, so padding costs little), every dropout
mask is drawn from one numpy stream seeded by the training seed (`MaskDropout`: cheaper than
torch's CPU Bernoulli, which was the largest single cost of a step), Adam is the fused kernel,
validation scores all steps in large length-sorted no-grad chunks, and `precision="bf16"`
(opt-in) runs the feed-forward blocks under bfloat16 autocast (only worth it on a CPU with native
bf16, AMX or AVX512-BF16: elsewhere it is emulated and much slower, and training logs a warning).

Resumable within a run: with `state_file`, everything the next epoch depends on (weights, Adam's
moments, the best epoch so far, the history, and the three random streams: batch order, the
dropouts' numpy stream, torch's generator) is written there after an epoch, at most
once per `STATE_EVERY_S` seconds (safetensors + JSON metadata, no pickle; a write is about 7 MB
and 80 ms for the default model, 8 % of a short epoch if written every time); a later call with
the same file and `state_key` continues from the last written epoch and gives bit-identical
results; the file is removed when training ends.
"""

from __future__ import annotations

import copy
import json
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from scipy.special import expit
from tqdm import tqdm

from insight_core.checkpoint import Threshold
from insight_core.errors import InsightError
from insight_core.models import (
    EpisodeScorer,
    MaskDropout,
    StepScorer,
    build_model,
    packed_step_logits,
    pad_steps,
    pool_episode,
)
from insight_core.research.batches import (
    BagTable,
    StepTable,
    bag_batches,
    bag_indices,
    chunked_logits,
    episode_inputs,
    labelled_steps,
    step_batches,
)
from insight_core.research.metrics import confusion, from_confusion
from insight_core.research.records import EpisodeRecord
from insight_core.research.splits import stratified_split
from insight_core.research.train_config import TrainConfig
from insight_core.runtime import has_bf16

log = logging.getLogger(__name__)

STATE_EVERY_S = 60.0  # the most training a kill can lose when a state file is kept


@dataclass(frozen=True)
class TrainResult:
    """A trained model (eval mode, best epoch's weights) and how it got there."""

    model: StepScorer | EpisodeScorer
    threshold: Threshold
    # One dict per epoch: epoch, loss, val_loss, val_f1.
    history: tuple[dict[str, float], ...]
    best_epoch: int
    # Fewest and most scored tokens per step among the training steps (the checkpoint card's range).
    token_range: tuple[int, int]


def _bce(logits: np.ndarray, y: np.ndarray, pos_weight: float = 1.0) -> float:
    """Mean BCE with logits, positives weighted by `pos_weight` (as torch's `pos_weight`)."""
    extra = (pos_weight - 1.0) * y * np.logaddexp(0.0, -logits)  # exactly 0 unweighted
    return float(np.mean(np.logaddexp(0.0, logits) - y * logits + extra))


def positive_weight(y: np.ndarray, mode: str) -> float:
    """The loss weight of help examples: 1 ("none"), or n_negative / n_positive ("balanced";
    1 when either class is missing)."""
    pos = float(np.sum(y == 1))
    neg = float(np.sum(y == 0))
    return neg / pos if mode == "balanced" and pos > 0 and neg > 0 else 1.0


def step_logits(model: StepScorer | EpisodeScorer, steps: Sequence[np.ndarray]) -> np.ndarray:
    """Step logits (N,) in eval mode (restores the previous mode)."""
    was_training = model.training
    model.eval()
    with torch.inference_mode():
        width = model.config.input_width
        out = chunked_logits(lambda s: model.step_logits(*pad_steps(s, width)).double().numpy(), steps)
    model.train(was_training)
    return out


def episode_logits(model: EpisodeScorer, episodes: Sequence[EpisodeRecord]) -> tuple[np.ndarray, np.ndarray]:
    """(episode logits (E,), max step logit (E,)) of whole episodes, from one chunked pass over
    their steps (eval mode)."""
    logits = step_logits(model, [x for ep in episodes for x in episode_inputs(ep, model.config.context)])
    sizes = np.array([len(ep.steps) for ep in episodes])
    step_mask = np.arange(sizes.max())[None, :] < sizes[:, None]  # (E, S)
    padded = np.zeros(step_mask.shape)
    padded[step_mask] = logits
    pooled = pool_episode(torch.from_numpy(padded), torch.from_numpy(step_mask), model.config).numpy()
    return pooled, np.where(step_mask, padded, -np.inf).max(axis=1)


def _validation(model, episodes: Sequence[EpisodeRecord], kind: str,
                pos_weight: float = 1.0) -> tuple[float, np.ndarray, np.ndarray]:
    """(loss, probabilities, labels) on validation: steps (strong) or whole episodes (weak)."""
    if kind == "strong":
        feats, y = labelled_steps(episodes, model.config.context)
        logits = step_logits(model, feats)
        return _bce(logits, y, pos_weight), expit(logits), y
    eps = [ep for ep in episodes if ep.outcome in (0, 1)]
    ep_logit, max_step = episode_logits(model, eps)
    y = np.array([float(ep.outcome) for ep in eps])
    return _bce(ep_logit, y, pos_weight), expit(max_step), y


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
    state_file: Path | None = None,
    state_key: str = "",
) -> TrainResult:
    """Train on `episodes` (validation split from them unless `val_episodes` is given).

    With `state_file`, resumable at epoch boundaries (module docstring); `state_key` names what
    the training depends on (recipe and episodes), and a state file of another key is refused."""
    kind = config.supervision
    if val_episodes is None:
        episodes, val_episodes = split_validation(episodes, config)
    lengths = [len(s.features) for ep in episodes for s in ep.steps]
    token_range = (min(lengths), max(lengths)) if lengths else (0, 0)
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    model = build_model(config.model).train()
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, fused=True)
    params = list(model.parameters())
    if kind == "strong":
        feats, labels = labelled_steps(episodes, config.model.context)
        if not feats:
            raise InsightError("data", "training steps with a known strong label (0 or 1)", "none")
        table = StepTable(feats)
        targets = labels
    else:
        if not any(ep.outcome in (0, 1) for ep in episodes):
            raise InsightError("data", "training episodes with a known outcome (0 or 1)", "none")
        bag_table = BagTable(episodes, config.model.context)
        targets = np.array([ep.outcome for ep in episodes])
    pos_weight = positive_weight(targets, config.class_weight)
    loss_fn = torch.nn.BCEWithLogitsLoss(pos_weight=torch.tensor(pos_weight) if pos_weight != 1.0 else None)
    has_val = has_labels(val_episodes, kind)
    bf16 = config.precision == "bf16"
    if bf16 and not has_bf16():
        log.warning("%s: precision bf16 on a CPU without AMX or AVX512-BF16 is emulated; it measured "
                    "10x slower than fp32 on an AVX2 EPYC (bench/train_speed.py --bf16)", desc)
    dropout = MaskDropout(config.seed)
    best = (float("inf"), 0, copy.deepcopy(model.state_dict()))
    history: list[dict[str, float]] = []
    streams = {"batches": rng, "dropout": dropout.rng}
    if state_file is not None and Path(state_file).is_file():
        best, history = _load_state(Path(state_file), state_key, model, opt, streams)
        log.info("%s: resuming after epoch %d from %s", desc, len(history), state_file)
    first = len(history) + 1
    done = bool(has_val and history) and first - 1 - best[1] >= config.patience  # stopped early
    epochs = range(first, config.max_epochs + 1) if not done else range(0)
    bar = tqdm(epochs, desc=desc, disable=not progress or None, leave=False)
    saved = time.monotonic()
    for epoch in bar:
        if kind == "strong":
            batches = step_batches(table, labels, config.batch_steps, rng)
        else:
            bags = bag_indices(episodes, config.augment, rng)
            batches = bag_batches(bag_table, bags, config.batch_episodes, rng)
        total, n = torch.zeros((), dtype=torch.float64), 0
        for batch in batches:
            if kind == "strong":
                x, mask, y = batch
                out = packed_step_logits(model, x, mask, dropout, bf16)
            else:
                x, mask, step_mask, y = batch
                steps = packed_step_logits(model, x, mask, dropout, bf16)
                padded = torch.zeros(step_mask.shape).masked_scatter(step_mask, steps)  # (B, S)
                out = pool_episode(padded, step_mask, model.config)
            loss = loss_fn(out, y)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, config.clip, foreach=True)
            opt.step()
            total += loss.detach() * len(y)
            n += len(y)
        row = {"epoch": epoch, "loss": float(total) / max(n, 1)}
        if has_val:
            val_loss, prob, y_val = _validation(model, val_episodes, kind, pos_weight)
            row |= {"val_loss": val_loss, "val_f1": from_confusion(confusion(y_val, prob >= 0.5))["f1"]}
            if val_loss < best[0]:
                best = (val_loss, epoch, copy.deepcopy(model.state_dict()))
        history.append(row)
        bar.set_postfix({k: f"{v:.3f}" for k, v in row.items() if k != "epoch"})
        log.debug("%s epoch %d: %s", desc, epoch, row)
        if state_file is not None and time.monotonic() - saved >= STATE_EVERY_S:
            _save_state(Path(state_file), state_key, model, opt, streams, best, history)
            saved = time.monotonic()
        if has_val and epoch - best[1] >= config.patience:
            break
    if has_val:
        model.load_state_dict(best[2])
    best_epoch = best[1] if has_val else len(history)
    threshold = choose_threshold(model, val_episodes, config)
    if state_file is not None:
        Path(state_file).unlink(missing_ok=True)
    return TrainResult(model.eval(), threshold, tuple(history), best_epoch, token_range)


_STATE_META = "insight_training_state"


def _save_state(path: Path, key: str, model, opt, streams: dict, best: tuple, history: list) -> None:
    """Write the state after an epoch to `path` (atomically: a temporary file, then a rename)."""
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
    tensors |= {f"best.{k}": v for k, v in best[2].items()}
    for i, state in opt.state_dict()["state"].items():
        tensors |= {f"adam.{i}.{name}": v for name, v in state.items()}
    tensors["torch_rng"] = torch.get_rng_state()
    doc = {"key": key, "best_loss": best[0], "best_epoch": best[1], "history": history,
           "streams": {name: g.bit_generator.state for name, g in streams.items()}}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.detach().contiguous() for k, v in tensors.items()}, str(tmp),
              metadata={_STATE_META: json.dumps(doc)})
    os.replace(tmp, path)


def _load_state(path: Path, key: str, model, opt, streams: dict) -> tuple[tuple, list]:
    """Restore `model`, `opt` and `streams` from `path`; (best, history) as the loop keeps them."""
    try:
        with safe_open(str(path), "pt") as f:
            doc = json.loads((f.metadata() or {})[_STATE_META])
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (not iterable)
    except Exception as e:  # safetensors raises its own error types on a corrupt file
        raise InsightError(str(path), "a training state written by insight evaluate", str(e)) from None
    if doc.get("key") != key:
        raise InsightError(str(path), "the training state of this fold's recipe and episodes",
                           "one of another recipe or other episodes (delete it to train the fold anew)")

    def group(prefix: str) -> dict[str, torch.Tensor]:
        return {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}

    model.load_state_dict(group("model."))
    state: dict[int, dict[str, torch.Tensor]] = {}
    for k, v in group("adam.").items():
        i, name = k.split(".", 1)
        state.setdefault(int(i), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": opt.state_dict()["param_groups"]})
    torch.set_rng_state(tensors["torch_rng"])
    for name, g in streams.items():
        g.bit_generator.state = doc["streams"][name]
    best = (float(doc["best_loss"]), int(doc["best_epoch"]), group("best."))
    return best, [dict(row) for row in doc["history"]]


def has_labels(episodes: Sequence[EpisodeRecord], kind: str) -> bool:
    """Whether `episodes` hold a label `kind` training can use: a step label (strong) or a known
    outcome (weak)."""
    if kind == "strong":
        return bool(labelled_steps(episodes)[0])
    return any(ep.outcome in (0, 1) for ep in episodes)


def split_validation(
    episodes: Sequence[EpisodeRecord], config: TrainConfig
) -> tuple[list[EpisodeRecord], list[EpisodeRecord]]:
    """(fit, validation) episodes: a `val_fraction` share stratified by outcome, seeded."""
    outcomes = np.array([ep.outcome for ep in episodes])
    tr, va = stratified_split(outcomes, config.val_fraction, config.seed)
    return [episodes[i] for i in tr], [episodes[i] for i in va]


def choose_threshold(
    model: StepScorer | EpisodeScorer, val_episodes: Sequence[EpisodeRecord], config: TrainConfig
) -> Threshold:
    """The decision threshold of a trained model: `threshold_value`, or ("best_f1") the best F1
    on the validation episodes (the fixed value when there are none)."""
    value = config.threshold_value
    if config.threshold == "best_f1" and has_labels(val_episodes, config.supervision):
        _, prob, y_val = _validation(model, val_episodes, config.supervision)
        value = best_f1_threshold(prob, y_val)
    return Threshold(value, "probability")
