"""The paper's evaluation protocol: k folds over episodes, INSIGHT models against CP baselines.

In each fold the INSIGHT models are trained (`insight_core.research.train`, with its own stratified
validation split) and the CP baselines calibrated on the training episodes; all of them then
flag the test episodes step by step. Without `test` the test episodes are the fold's held-out
episodes (cross-validation); with `test` (a second dataset) every fold's models are tested on all
of it (the paper's distribution-shift and transfer settings). A strong test scores labelled steps;
a weak test scores episodes with a known outcome, flagged when any step is.
`insight_core.research.evalstats` turns the per-fold predictions into the results document.

Folds are the project's (`episode_folds`, seeded shuffle; validation by `stratified_split`) or,
with `splits="release"`, exactly the official release's (scikit-learn `KFold(10, shuffle=True,
random_state=42)`, validation `StratifiedShuffleSplit(0.12, random_state=42 + fold)`).
With an output folder each fold's predictions are written as the fold finishes and a rerun with
the same config and data loads finished folds instead of training them again and continues an
unfinished fold's training from its last written epoch (the files, and the keys that say whose
they are: `insight_core.research.fold_store`); `jobs` > 1 runs folds in parallel worker
processes (forked; each writes its fold files, the parent reads them back).
`models_from` scores an earlier `save_models` run's fold models instead of training; with
`ensemble` every fold scores the test set with all of them (their mean logit).
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from scipy.special import expit
from tqdm import tqdm

from insight_core.checkpoint import Threshold
from insight_core.errors import InsightError
from insight_core.research.batches import episode_inputs
from insight_core.research.conformal import calibrate, step_scores
from insight_core.research.eval_config import EvalConfig, train_labels
from insight_core.research.fold_store import (
    FOLDS_DIR,
    STATE_SUFFIX,
    FoldPredictions,
    read_fold,
    run_config,
    run_fingerprint,
    save_fold_model,
    trained_elsewhere,
    training_key,
    write_fold,
)
from insight_core.research.records import EpisodeRecord, RolloutDataset
from insight_core.research.splits import episode_folds, release_folds, release_validation
from insight_core.research.train import choose_threshold, split_validation, step_logits, train_model
from insight_core.research.train_config import TrainConfig

log = logging.getLogger(__name__)


def _cp_inputs(episodes: Sequence[EpisodeRecord]) -> list[tuple[list[np.ndarray], np.ndarray, int]]:
    return [([s.features for s in ep.steps], ep.labels, ep.outcome) for ep in episodes]


def _split_by_episode(values: np.ndarray, episodes: Sequence[EpisodeRecord]) -> list[np.ndarray]:
    bounds = np.cumsum([0] + [len(ep.steps) for ep in episodes])
    return [values[bounds[i] : bounds[i + 1]] for i in range(len(episodes))]


def predict_fold(
    fold: int,
    train: Sequence[EpisodeRecord],
    test: Sequence[EpisodeRecord],
    config: EvalConfig,
    contract,
    models_dir: Path | None = None,
    progress: bool = True,
    val: Sequence[EpisodeRecord] | None = None,
    all_folds: Sequence[tuple[Sequence[EpisodeRecord], Sequence[EpisodeRecord] | None]] = (),
    state_dir: Path | None = None,
) -> FoldPredictions:
    """Train/calibrate every method on `train` (INSIGHT validation: `val` when given, else split
    from `train`) and score every step of `test`. With `config.ensemble`, INSIGHT scores are the
    mean logit of the `models_from` run's fold models, one per (train, val) of `all_folds`.
    With `state_dir`, training is resumable by epoch (`STATE_DIR/fold_<k>.<method>.training.safetensors`)."""
    start = time.perf_counter()
    test_feats = [s.features for ep in test for s in ep.steps]
    # both INSIGHT models read the same inputs (the recipe's model options, context included)
    inputs = [x for ep in test for x in episode_inputs(ep, config.train.model.context)]
    outputs, thresholds, training = {}, {}, {}
    for method in config.methods:
        if method.startswith("insight-"):
            kind = method.split("-")[1]
            tc = dataclasses.replace(
                config.train, supervision=kind, model=dataclasses.replace(config.train.model, kind=kind)
            )
            fit_m, val_m = _fit_and_validation(train, val, tc)
            key = training_key(method, tc, fit_m, val_m)
            if config.ensemble:
                logits, training[method] = _ensemble_logits(Path(config.models_from), method, tc, all_folds,
                                                            test, inputs)
                threshold = Threshold(tc.threshold_value, "probability")
            elif config.models_from is not None:
                model, training[method] = trained_elsewhere(Path(config.models_from), fold, method, key)
                threshold = choose_threshold(model, val_m, tc)
            else:
                t0 = time.perf_counter()
                state = None if state_dir is None else state_dir / f"fold_{fold}.{method}.{STATE_SUFFIX}"
                result = train_model(fit_m, tc, val_episodes=val_m, progress=progress,
                                     desc=f"fold {fold} {kind}", state_file=state, state_key=key)
                model, threshold = result.model, result.threshold
                training[method] = {"epochs": len(result.history), "best_epoch": result.best_epoch,
                                    "seconds": time.perf_counter() - t0}
                if models_dir is not None:
                    save_fold_model(models_dir / f"fold_{fold}", method, result, tc, contract,
                                     {"training_key": key, "training": training[method]})
            if not config.ensemble:
                logits = step_logits(model, inputs)
            flags = threshold.decide(logits)
            score, thresholds[method] = expit(logits), threshold.value
        else:
            trigger = calibrate(config.conformal(method), _cp_inputs(train))
            score = step_scores(test_feats, trigger.config.score)
            flags, thresholds[method] = trigger.decide(score), trigger.tau
        outputs[method] = list(zip(_split_by_episode(score, test), _split_by_episode(flags, test)))
    return FoldPredictions(fold, tuple(test), outputs, thresholds, time.perf_counter() - start, training)


def _fit_and_validation(train: Sequence[EpisodeRecord], val: Sequence[EpisodeRecord] | None,
                        config: TrainConfig) -> tuple[list[EpisodeRecord], list[EpisodeRecord]]:
    """A fold's (fit, validation) episodes: `val` and the rest of `train`, or split from `train`."""
    if val is None:
        return split_validation(list(train), config)
    val_ids = {id(ep) for ep in val}
    return [ep for ep in train if id(ep) not in val_ids], list(val)


# (models_from, method, the test episode ids) -> (mean logits, record): the ensemble is the same
# in every fold, so a process scores it once.
_ENSEMBLES: dict[tuple, tuple[np.ndarray, dict[str, float]]] = {}


def _ensemble_logits(run: Path, method: str, config: TrainConfig, all_folds, test, inputs):
    """(mean over the run's fold models of their step logits on `test`, a training record:
    the number of models and their mean epochs and best epoch, their summed seconds)."""
    cache_key = (str(run), method, tuple(ep.episode_id for ep in test))
    if cache_key not in _ENSEMBLES:
        logits, records = [], []
        for j, (train_j, val_j) in enumerate(all_folds):
            key = training_key(method, config, *_fit_and_validation(train_j, val_j, config))
            model, record = trained_elsewhere(run, j, method, key)
            logits.append(step_logits(model, inputs))
            records.append(record)
        summary = {"models": float(len(records)),
                   "epochs": float(np.mean([r["epochs"] for r in records])),
                   "best_epoch": float(np.mean([r["best_epoch"] for r in records])),
                   "seconds": float(sum(r["seconds"] for r in records))}
        _ENSEMBLES[cache_key] = (np.mean(logits, axis=0), summary)
    return _ENSEMBLES[cache_key]


def fold_plan(data: RolloutDataset, config: EvalConfig, test: RolloutDataset | None = None) -> list[dict]:
    """Per fold: indices (into `data.episodes`) of its training episodes, of its INSIGHT
    validation episodes (None: split inside training) and of its held-out test episodes (None
    with a `test` dataset, whose episodes are all tested)."""
    n = len(data.episodes)
    if config.splits == "release":
        folds = release_folds(n, config.folds)
    else:
        folds = episode_folds(n, config.folds, config.seed)
    plan = []
    for k, held_out in enumerate(folds):
        keep = np.setdiff1d(np.arange(n), held_out)
        val = None
        if config.splits == "release":
            _, va = release_validation(
                np.array([data.episodes[i].outcome for i in keep]), k, config.train.val_fraction
            )
            val = keep[va]
        plan.append({"train": keep, "val": val, "test": held_out if test is None else None})
    return plan


# What forked fold workers read (set by run_folds just before the pool starts).
_JOB: dict = {}


def _fold_job(k: int) -> float:
    j = _JOB
    torch_threads(j["threads"])
    data, test, plan = j["data"], j["test"], j["plan"][k]
    train_eps = [data.episodes[i] for i in plan["train"]]
    val_eps = [data.episodes[i] for i in plan["val"]] if plan["val"] is not None else None
    test_eps = list(test.episodes) if test is not None else [data.episodes[i] for i in plan["test"]]
    all_folds = ()
    if j["config"].ensemble:
        all_folds = [([data.episodes[i] for i in p["train"]],
                      None if p["val"] is None else [data.episodes[i] for i in p["val"]]) for p in j["plan"]]
    pred = predict_fold(
        k, train_eps, test_eps, j["config"], data.contract, j["models_dir"], j["progress"], val_eps,
        all_folds, j["folder"],
    )
    write_fold(j["folder"], pred, j["fingerprint"], j["run_config"])
    return pred.seconds


def torch_threads(n: int) -> None:
    import torch

    torch.set_num_threads(n)


def run_folds(
    data: RolloutDataset,
    config: EvalConfig,
    test: RolloutDataset | None = None,
    out: Path | None = None,
    progress: bool = True,
    *,
    jobs: int = 1,
    only_folds: Sequence[int] | None = None,
) -> list[FoldPredictions]:
    """Predictions of every fold (cross-validation, or train on folds of `data` and test on `test`).

    With `out`, finished folds found in OUT/folds are loaded, the others run and are written as
    they finish. `jobs` > 1 runs folds in that many forked processes (one torch thread count as
    this process's each); results do not depend on `jobs`. `only_folds`: a subset (benchmarks).
    """
    import torch

    if test is not None:
        data.contract.check_matches(test.contract, "--data", "--test")
    elif config.ensemble:
        raise InsightError("ensemble", "a --test dataset (every fold model trained on the other folds' "
                           "test episodes)", "cross-validation without --test")
    strong = [m for m in config.methods if train_labels(m) == "strong"]
    if strong and not any(s.label >= 0 for ep in data.episodes for s in ep.steps):
        raise InsightError(
            "methods", "only weak-label methods (insight-weak, cp-w-*) for data without step labels", strong
        )
    if not isinstance(jobs, int) or jobs < 1:
        raise InsightError("jobs", "an integer >= 1", jobs)
    plan = fold_plan(data, config, test)
    wanted = list(range(len(plan))) if only_folds is None else list(only_folds)
    fingerprint, stored_config = run_fingerprint(data, config, test), run_config(config)
    scratch = tempfile.TemporaryDirectory(prefix="insight-folds-") if out is None else None
    folder = Path(scratch.name) if scratch is not None else Path(out) / FOLDS_DIR
    models_dir = out / "models" if (out is not None and config.save_models) else None

    def test_eps(k: int) -> list[EpisodeRecord]:
        return list(test.episodes) if test is not None else [data.episodes[i] for i in plan[k]["test"]]

    try:
        found = {k: read_fold(folder, k, test_eps(k), fingerprint, stored_config) for k in wanted}
        done = {k: p for k, p in found.items() if p is not None}
        if done:
            log.info("resuming: folds %s already done in %s", sorted(done), folder)
        todo = [k for k in wanted if k not in done]
        _JOB.update(
            data=data,
            test=test,
            plan=plan,
            config=config,
            models_dir=models_dir,
            folder=folder,
            fingerprint=fingerprint,
            run_config=stored_config,
            threads=torch.get_num_threads(),
            progress=progress and jobs == 1,
        )
        bar = tqdm(total=len(todo), desc="folds", disable=not progress or None)
        if jobs == 1 or len(todo) <= 1:
            for k in todo:
                log.info("fold %d done in %.1f s", k, _fold_job(k))
                bar.update()
        else:
            ctx = multiprocessing.get_context("fork")
            with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=ctx) as pool:
                for k, seconds in zip(todo, pool.map(_fold_job, todo)):
                    log.info("fold %d done in %.1f s", k, seconds)
                    bar.update()
        bar.close()
        for k in todo:
            done[k] = read_fold(folder, k, test_eps(k), fingerprint, stored_config)
        return [done[k] for k in wanted]
    finally:
        _JOB.clear()
        _ENSEMBLES.clear()
        if scratch is not None:
            scratch.cleanup()
