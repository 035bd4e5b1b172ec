"""What the evaluation protocol keeps of a fold on disk, and the keys that say whose it is.

A fold's predictions (`FoldPredictions`) are written as the fold finishes, to
`OUT/folds/fold_<k>.npz` (per method: scores, flags over the test steps; no pickle) and then
`fold_<k>.json` (written last: a fold without it is unfinished), and read back by a rerun of the
same run (`run_fingerprint`: the config and both datasets' episode ids and step counts); another
run's fold files are refused with the config fields that differ. An unfinished fold's training
state lies beside them (`fold_<k>.<method>.` + `STATE_SUFFIX`, `insight_core.research.train`).
With `save_models` each fold's INSIGHT checkpoints are kept under `OUT/models/fold_<k>/<method>/`
with their `training_key` (the method, the recipe, the fit and validation episodes), which a
`models_from` run must match to score them instead of training.

The protocol itself (folds, training, scoring, the worker pool) is `insight_core.research.evaluate`.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from insight_core.checkpoint import CheckpointMeta, Provenance, load_checkpoint, model_doc, save_checkpoint
from insight_core.config_io import config_changes, to_dict
from insight_core.errors import InsightError
from insight_core.research.eval_config import EvalConfig
from insight_core.research.records import EpisodeRecord, RolloutDataset
from insight_core.research.train_config import TrainConfig

FOLDS_DIR = "folds"
STATE_SUFFIX = "training.safetensors"  # an unfinished fold's training state, beside its fold files


@dataclass(frozen=True)
class FoldPredictions:
    """What every method said about every test step of one fold."""

    fold: int
    test: tuple[EpisodeRecord, ...]
    # method -> per test episode: (scores (S,) float64, the method's own flags (S,) bool, before
    # the decode-failure rule; `flags` applies it).
    outputs: dict[str, list[tuple[np.ndarray, np.ndarray]]]
    # method -> its decision threshold (probability for INSIGHT, tau on the score for CP).
    thresholds: dict[str, float]
    seconds: float
    # INSIGHT method -> {"epochs", "best_epoch", "seconds"} of its training.
    training: dict[str, dict[str, float]] = field(default_factory=dict)

    def flags(self, method: str, decode_failed_asks: bool) -> list[np.ndarray]:
        """Per test episode, the method's flags, OR its decode failures when they ask for help."""
        out = [f for _, f in self.outputs[method]]
        if not decode_failed_asks:
            return out
        return [f | np.array([s.decode_failed for s in ep.steps], bool) for f, ep in zip(out, self.test)]


def training_key(method: str, config: TrainConfig, fit: Sequence[EpisodeRecord],
                 val: Sequence[EpisodeRecord]) -> str:
    """Hash of what determines a fold's trained weights: the method, the training recipe (less
    the threshold, which is chosen after training) and the fit and validation episodes."""
    recipe = {k: v for k, v in to_dict(config).items() if k not in ("threshold", "threshold_value")}
    recipe["model"] = model_doc(config.model)  # as insight.json: a later option at its default is left out
    doc = {
        "method": method,
        "train": recipe,
        "fit": [(ep.episode_id, len(ep.steps)) for ep in fit],
        "val": [(ep.episode_id, len(ep.steps)) for ep in val],
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def save_fold_model(folder: Path, method: str, result, config: TrainConfig, contract, record: dict) -> None:
    """FOLDER/<method>/ (the checkpoint) and FOLDER/<method>.json (its training key and record)."""
    provenance = Provenance(source=f"evaluate {folder.name}", seed=config.seed,
                            token_range=result.token_range)
    meta = CheckpointMeta(config.model, contract, result.threshold, provenance)
    save_checkpoint(folder / method, result.model, meta)
    (folder / f"{method}.json").write_text(json.dumps(record, indent=1) + "\n")


def trained_elsewhere(run: Path, fold: int, method: str, key: str):
    """(model, training record) of `method` in fold `fold` of an earlier `--save-models` run,
    refused unless it was trained on the same episodes with the same recipe."""
    record_path = run / "models" / f"fold_{fold}" / f"{method}.json"
    if not record_path.is_file():
        raise InsightError("models_from", f"a --save-models run folder holding {record_path}", "no such file")
    try:
        record = json.loads(record_path.read_text())
    except json.JSONDecodeError as exc:
        raise InsightError(str(record_path), "a JSON training record", f"invalid JSON ({exc.msg})") from None
    if not isinstance(record, dict) or record.get("training_key") != key:
        raise InsightError(
            str(record_path),
            "a model trained on this fold's episodes with this recipe (same data, splits, folds, seed)",
            "one trained on other episodes or with another recipe",
        )
    model, _ = load_checkpoint(run / "models" / f"fold_{fold}" / method)
    return model, record["training"]


def run_config(config: EvalConfig) -> dict:
    """The config as a run's fold files record it: all of it but `save_models` and `baselines`
    (neither changes a fold file), JSON-ready."""
    doc = {k: v for k, v in to_dict(config).items() if k not in ("save_models", "baselines")}
    return json.loads(json.dumps(doc, default=str))


def run_fingerprint(data: RolloutDataset, config: EvalConfig, test: RolloutDataset | None) -> str:
    """Hash of `run_config` and both datasets' episode ids and step counts: fold files are reused
    only by a rerun of the same run."""
    doc = {
        "config": run_config(config),
        "data": [(ep.episode_id, len(ep.steps)) for ep in data.episodes],
        "test": [(ep.episode_id, len(ep.steps)) for ep in test.episodes] if test is not None else None,
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def episode_ids_digest(episode_ids: Sequence[str]) -> str:
    """Hash of a fold's test episode ids, in order: results.json records it per fold, so that two
    runs can be checked to share their test folds without their fold files."""
    return hashlib.sha256(json.dumps(list(episode_ids)).encode()).hexdigest()


def write_fold(folder: Path, pred: FoldPredictions, fingerprint: str, config: dict) -> None:
    """OUT/folds/fold_<k>.npz (per method: scores, flags over the test steps) then fold_<k>.json
    (written last: a fold without it is unfinished)."""
    folder.mkdir(parents=True, exist_ok=True)
    arrays = {}
    for method, per_ep in pred.outputs.items():
        arrays[f"{method}/scores"] = np.concatenate([s for s, _ in per_ep]).astype(np.float64)
        arrays[f"{method}/flags"] = np.concatenate([f for _, f in per_ep]).astype(bool)
    stem = folder / f"fold_{pred.fold}"
    with open(f"{stem}.npz.tmp", "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(f"{stem}.npz.tmp", f"{stem}.npz")
    meta = {
        "fingerprint": fingerprint,
        "config": config,
        "fold": pred.fold,
        "test_episode_ids": [ep.episode_id for ep in pred.test],
        "thresholds": pred.thresholds,
        "seconds": pred.seconds,
        "training": pred.training,
    }
    Path(f"{stem}.json.tmp").write_text(json.dumps(meta, indent=1) + "\n")
    os.replace(f"{stem}.json.tmp", f"{stem}.json")


def read_fold(
    folder: Path, k: int, test: Sequence[EpisodeRecord], fingerprint: str, config: dict
) -> FoldPredictions | None:
    """A finished fold of this run, or None when there is none (another run's fold is an error
    that names the config fields that differ, when the fold file records its config)."""
    stem = folder / f"fold_{k}"
    if not Path(f"{stem}.json").is_file():
        return None
    meta = json.loads(Path(f"{stem}.json").read_text())
    if meta.get("fingerprint") != fingerprint:
        if "config" not in meta:
            why = "the files of a different run (config or data)"
        elif changes := config_changes(meta["config"], config):
            why = "the files of a run with another config (" + "; ".join(changes) + ")"
        else:
            why = "the files of a run on other data (episode ids or step counts differ)"
        raise InsightError(f"{stem}.json", "fold files of this same run to resume, or a new --out folder",
                           why)
    if meta["test_episode_ids"] != [ep.episode_id for ep in test]:
        raise InsightError(f"{stem}.json.test_episode_ids", "this fold's test episodes", "others")
    bounds = np.cumsum([0] + [len(ep.steps) for ep in test])
    outputs = {}
    with np.load(f"{stem}.npz", allow_pickle=False) as z:
        for method in sorted({name.split("/")[0] for name in z.files}):
            scores, flags = z[f"{method}/scores"], z[f"{method}/flags"]
            if scores.size != bounds[-1] or flags.size != bounds[-1]:
                raise InsightError(f"{stem}.npz.{method}", f"{bounds[-1]} test steps", scores.size)
            outputs[method] = [
                (scores[bounds[i] : bounds[i + 1]], flags[bounds[i] : bounds[i + 1]])
                for i in range(len(test))
            ]
    return FoldPredictions(k, tuple(test), outputs, meta["thresholds"], meta["seconds"], meta["training"])
