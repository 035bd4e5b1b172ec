"""Candidate vs baseline on the same held-out recorded episodes: the promotion gate.

Both checkpoints score every step of every episode of the data (whole episodes: nothing is split
inside one) and decide with their own thresholds. The comparison:
- step level, over steps with a strong label (1/0): precision, recall, F1, false-ask rate
  (flagged share of no-help steps);
- episode level, over episodes with a known outcome (the weak label: an episode "asks" when any
  step does): precision, recall, F1, false-ask rate (flagged share of successful episodes), and
  the mean time to first help in failed episodes (1-based step).
The gate uses the step level where the data has strong labels of both kinds, else the episode
level: the candidate is refused when its F1 is lower than the baseline's by more than
`tolerance`, or its false-ask rate higher by more than `tolerance`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from insight_core.research.batches import chunked_logits, episode_inputs
from insight_core.research.metrics import classification, realtime
from insight_core.research.records import RolloutDataset
from insight_core.scoring import Scorer


def _rates(y: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    m = classification(y, pred, None)
    negatives = y == 0
    far = float(pred[negatives].mean()) if negatives.any() else math.nan
    return {"precision": m["precision"], "recall": m["recall"], "f1": m["f1"], "false_ask_rate": far,
            "n": int(y.size)}


def evaluate_checkpoint(scorer: Scorer, ds: RolloutDataset) -> dict[str, dict[str, float]]:
    """Step-level and episode-level figures of one checkpoint on `ds` (see the module docstring)."""
    scorer.contract.check_matches(ds.contract, "checkpoint", "dataset")
    steps = [x for ep in ds.episodes for x in episode_inputs(ep, scorer.meta.model.context)]
    logits = chunked_logits(scorer.step_logits, steps)
    decided = scorer.meta.threshold.decide(logits)
    decode = np.array([s.decode_failed for ep in ds.episodes for s in ep.steps], dtype=bool)
    flags_all = decided | decode  # as the sidecar decides
    labels = np.concatenate([ep.labels for ep in ds.episodes])
    known = labels != -1
    flags, at = [], 0
    for ep in ds.episodes:
        flags.append(flags_all[at:at + len(ep.steps)])
        at += len(ep.steps)
    outcomes = np.array([ep.outcome for ep in ds.episodes])
    has_outcome = outcomes != -1
    ep_pred = np.array([f.any() for f in flags], dtype=np.int64)
    rt = realtime([f for f, k in zip(flags, has_outcome, strict=True) if k], outcomes[has_outcome].tolist())
    return {
        "step": _rates(labels[known], flags_all[known].astype(np.int64)),
        "episode": {**_rates(outcomes[has_outcome], ep_pred[has_outcome]), "ttfh": rt["ttfh"]},
    }


@dataclass(frozen=True)
class Verdict:
    level: str  # "step" or "episode": what the gate compared
    promote: bool
    reasons: tuple[str, ...]  # why it was refused (empty when promoted)


def gate(candidate: dict, baseline: dict, labels: np.ndarray, tolerance: float) -> Verdict:
    """Promote unless the candidate's F1 drops or its false-ask rate rises by more than `tolerance`."""
    level = "step" if {0, 1} <= set(np.unique(labels).tolist()) else "episode"
    c, b = candidate[level], baseline[level]
    reasons = []
    if c["f1"] < b["f1"] - tolerance:
        reasons.append(f"{level} F1 {c['f1']:.3f} < baseline {b['f1']:.3f} - tolerance {tolerance}")
    if not math.isnan(c["false_ask_rate"]) and not math.isnan(b["false_ask_rate"]) \
            and c["false_ask_rate"] > b["false_ask_rate"] + tolerance:
        reasons.append(f"{level} false-ask rate {c['false_ask_rate']:.3f} > baseline "
                       f"{b['false_ask_rate']:.3f} + tolerance {tolerance}")
    return Verdict(level, not reasons, tuple(reasons))
