"""Training: a planted temporal pattern, determinism, early stopping, bags, thresholds, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from insight_cli.main import main
from insight_core.checkpoint import read_meta
from insight_core.errors import InsightError
from insight_core.models import ModelConfig
from insight_core.research.batches import augmented_bags, pad_bags
from insight_core.research.conformal import ConformalConfig, calibrate, step_scores
from insight_core.research.datasets import write_dataset
from insight_core.research.metrics import confusion, from_confusion
from insight_core.research.records import EpisodeRecord, StepRecord
from insight_core.research.splits import stratified_split
from insight_core.research.synthetic import synthetic_dataset, synthetic_features
from insight_core.research.train import best_f1_threshold, step_logits, train_model
from insight_core.research.train_config import TrainConfig
from insight_core.scoring import Scorer

SMALL = ModelConfig(d_ff=128)  # a narrower feed-forward keeps CI fast; same architecture


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # two threads on a busy 2-core machine run many times slower
    yield
    torch.set_num_threads(before)


def planted_episodes(rng: np.random.Generator, n: int, prefix: str) -> list[EpisodeRecord]:
    """FIXTURE: a help step holds the same i.i.d. tokens as any other, ordered by rising entropy;
    a no-help step orders them by falling entropy. Every per-step aggregate (percentiles, means)
    has the same law in both classes: only the order within the step tells them apart."""
    eps = []
    for e in range(n):
        steps = []
        for i in range(15):
            x = synthetic_features(rng, 16, 0.5)
            help_ = bool(rng.random() < 0.3)
            order = np.argsort(x[:, 2])
            steps.append(StepRecord(i, x[order if help_ else order[::-1]], int(help_)))
        outcome = int(any(s.label for s in steps))
        eps.append(EpisodeRecord(f"{prefix}{e}", "r", "t", "fixture", outcome, "p", tuple(steps)))
    return eps


def test_planted_temporal_pattern_transformer_beats_cp():
    rng = np.random.default_rng(0)
    train, test = planted_episodes(rng, 30, "train-"), planted_episodes(rng, 10, "test-")
    config = TrainConfig(lr=1e-3, max_epochs=15, patience=5, model=SMALL)
    result = train_model(train, config, progress=False)
    feats = [s.features for ep in test for s in ep.steps]
    y = np.array([s.label for ep in test for s in ep.steps])
    f1 = {
        "insight": from_confusion(confusion(y, result.threshold.decide(step_logits(result.model, feats))))[
            "f1"
        ]
    }
    cal = [([s.features for s in ep.steps], ep.labels, ep.outcome) for ep in train]
    for score in ("entropy", "perplexity"):
        trig = calibrate(ConformalConfig(level="step", score=score, beta=0.2), cal)
        f1[score] = from_confusion(confusion(y, trig.decide(step_scores(feats, score))))["f1"]
    assert f1["insight"] > max(f1["entropy"], f1["perplexity"]), f1


def _tiny():
    return synthetic_dataset(12, seed=4, steps=(4, 8), tokens=(6, 12))


@pytest.mark.parametrize("supervision", ["strong", "weak"])
def test_training_is_deterministic_under_a_seed(supervision):
    eps = list(_tiny().episodes)
    cfg = TrainConfig(supervision=supervision, max_epochs=2, model=SMALL)
    a, b = train_model(eps, cfg, progress=False), train_model(eps, cfg, progress=False)
    c = train_model(
        eps, TrainConfig(supervision=supervision, max_epochs=2, model=SMALL, seed=1), progress=False
    )
    assert a.history == b.history
    sa, sb, sc = a.model.state_dict(), b.model.state_dict(), c.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    assert a.model.config.kind == supervision


class Interrupted(Exception):
    """Stands in for a killed process in the resume tests."""


def _interrupt_at_validation(monkeypatch, call: int) -> None:
    """Fault injection: the `call`-th validation pass raises, as if the run were killed there
    (after the previous epoch's state was written)."""
    import insight_core.research.train as train_mod

    monkeypatch.setattr(train_mod, "STATE_EVERY_S", 0.0)  # a state after every epoch
    real, calls = train_mod._validation, iter(range(1, 10**6))

    def validation(*args, **kwargs):
        if next(calls) == call:
            raise Interrupted
        return real(*args, **kwargs)

    monkeypatch.setattr(train_mod, "_validation", validation)


@pytest.mark.parametrize("supervision", ["strong", "weak"])
def test_interrupted_training_resumes_from_its_last_epoch_bit_identically(supervision, tmp_path, monkeypatch):
    eps = list(_tiny().episodes)
    cfg = TrainConfig(supervision=supervision, max_epochs=4, model=SMALL)
    whole = train_model(eps, cfg, progress=False)
    state = tmp_path / "fold_0.training.safetensors"
    with monkeypatch.context() as m:
        _interrupt_at_validation(m, call=3)  # killed during epoch 3
        with pytest.raises(Interrupted):
            train_model(eps, cfg, progress=False, state_file=state, state_key="k")
    assert state.is_file()
    resumed = train_model(eps, cfg, progress=False, state_file=state, state_key="k")
    assert not state.exists()  # removed once training ended
    assert resumed.history == whole.history and resumed.best_epoch == whole.best_epoch
    sa, sb = whole.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert resumed.threshold == whole.threshold


def test_a_run_killed_after_early_stopping_does_not_train_on(tmp_path, monkeypatch):
    import insight_core.research.train as train_mod

    eps = list(_tiny().episodes)
    cfg = TrainConfig(lr=3e-3, max_epochs=30, patience=1, model=SMALL)
    whole = train_model(eps, cfg, progress=False)
    assert len(whole.history) < cfg.max_epochs  # it did stop early
    state = tmp_path / "s.safetensors"

    def killed(*args, **kwargs):
        raise Interrupted

    monkeypatch.setattr(train_mod, "STATE_EVERY_S", 0.0)
    with monkeypatch.context() as m:
        m.setattr(train_mod, "choose_threshold", killed)  # after the last epoch's state was written
        with pytest.raises(Interrupted):
            train_model(eps, cfg, progress=False, state_file=state, state_key="k")
    resumed = train_model(eps, cfg, progress=False, state_file=state, state_key="k")
    assert resumed.history == whole.history and resumed.best_epoch == whole.best_epoch


def test_the_state_is_written_at_most_once_per_interval(tmp_path, monkeypatch):
    import insight_core.research.train as train_mod

    eps, state = list(_tiny().episodes), tmp_path / "s.safetensors"
    monkeypatch.setattr(train_mod, "STATE_EVERY_S", 3600.0)
    writes = []
    monkeypatch.setattr(train_mod, "_save_state", lambda *a: writes.append(len(a[-1])))  # history length
    train_model(eps, TrainConfig(max_epochs=3, model=SMALL), progress=False, state_file=state, state_key="k")
    assert writes == []  # three short epochs inside one interval
    monkeypatch.setattr(train_mod, "STATE_EVERY_S", 0.0)
    train_model(eps, TrainConfig(max_epochs=3, model=SMALL), progress=False, state_file=state, state_key="k")
    assert writes == [1, 2, 3]  # after each epoch


def test_a_training_state_of_another_recipe_or_a_corrupt_one_is_refused(tmp_path, monkeypatch):
    eps = list(_tiny().episodes)
    cfg = TrainConfig(max_epochs=3, model=SMALL)
    state = tmp_path / "s.safetensors"
    with monkeypatch.context() as m:
        _interrupt_at_validation(m, call=2)
        with pytest.raises(Interrupted):
            train_model(eps, cfg, progress=False, state_file=state, state_key="recipe-a")
    with pytest.raises(InsightError, match="another recipe or other episodes"):
        train_model(eps, cfg, progress=False, state_file=state, state_key="recipe-b")
    assert state.is_file()  # kept: the operator decides
    state.write_bytes(b"not a safetensors file")
    with pytest.raises(InsightError, match="a training state written by insight evaluate"):
        train_model(eps, cfg, progress=False, state_file=state, state_key="recipe-a")


def test_early_stopping_keeps_the_best_epoch():
    eps = list(_tiny().episodes)
    # A large learning rate overfits the tiny training split quickly; validation loss then rises.
    r = train_model(eps, TrainConfig(lr=3e-3, max_epochs=60, patience=3, model=SMALL), progress=False)
    losses = [h["val_loss"] for h in r.history]
    assert r.best_epoch == int(np.argmin(losses)) + 1
    assert len(r.history) == min(60, r.best_epoch + 3)
    tr, va = stratified_split(np.array([ep.outcome for ep in eps]), 0.12, 1337)
    feats = [s.features for i in va for s in eps[i].steps]
    y = np.array([s.label for i in va for s in eps[i].steps], dtype=float)
    logits = step_logits(r.model, feats)
    bce = float(np.mean(np.logaddexp(0, logits) - y * logits))
    assert bce == pytest.approx(min(losses), rel=1e-4)  # the restored weights are the best epoch's


def test_bags_keep_the_anchor_and_pad():
    eps = list(_tiny().episodes)
    bags = augmented_bags(eps, 3, np.random.default_rng(0))
    assert len(bags) == 4 * len(eps)
    for ep, idx in bags:
        assert np.array_equal(idx, np.arange(idx[0], idx[-1] + 1)) and idx.size >= len(ep.steps) // 2
        if ep.outcome == 1:
            anchor = int(np.argmax([s.features[:, 2].mean() for s in ep.steps]))
            assert anchor in idx
    x, tm, sm, y = pad_bags(bags[:4])
    assert x.shape[:2] == sm.shape and tm.shape == x.shape[:3]
    assert int(sm.sum()) == sum(idx.size for _, idx in bags[:4])
    assert y.tolist() == [float(ep.outcome) for ep, _ in bags[:4]]


def test_best_f1_threshold():
    prob = np.array([0.1, 0.2, 0.35, 0.4, 0.9])
    y = np.array([0, 0, 1, 1, 1])
    assert best_f1_threshold(prob, y) == pytest.approx(0.35)


def test_stratified_split_keeps_both_outcomes():
    outcomes = np.array([0] * 20 + [1] * 5)
    tr, va = stratified_split(outcomes, 0.12, 0)
    assert sorted(np.r_[tr, va].tolist()) == list(range(25))
    assert set(outcomes[va]) == {0, 1} and len(va) == 3


def test_cli_train_writes_a_checkpoint(tmp_path, capsys):
    write_dataset(tmp_path / "ds", _tiny())
    ckpt = tmp_path / "ckpt"
    argv = [
        "train",
        "--supervision",
        "weak",
        "--data",
        str(tmp_path / "ds"),
        "--out",
        str(ckpt),
        "--epochs",
        "2",
        "--d-ff",
        "64",
        "--threshold",
        "best_f1",
    ]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    meta, _ = read_meta(ckpt)
    assert meta.model.kind == "weak" and meta.model.d_ff == 64
    assert meta.threshold.value == pytest.approx(summary["threshold"])
    assert meta.provenance.source == "train" and meta.provenance.seed == 1337
    lengths = [len(s.features) for ep in _tiny().episodes for s in ep.steps]
    lo, hi = meta.provenance.token_range  # the fit steps' range (validation episodes are held out)
    assert min(lengths) <= lo <= hi <= max(lengths)
    scorer = Scorer.from_checkpoint(ckpt)
    assert scorer.score([_tiny().episodes[0].steps[0].features]).logits.shape == (1,)
    assert (
        main(["train", "--supervision", "strong", "--data", str(tmp_path / "missing"), "--out", str(ckpt)])
        == 2
    )


def test_balanced_class_weight_matches_torch_and_moves_the_scores_toward_the_rare_class():
    from insight_core.research.train import _bce, positive_weight

    y = np.array([1.0, 0, 0, 0, 1, 0])
    assert positive_weight(y, "none") == 1.0 and positive_weight(y, "balanced") == 2.0
    assert positive_weight(np.zeros(4), "balanced") == 1.0  # one class only: no weighting
    logits = np.array([0.3, -1.2, 2.0, 0.1, -0.4, 5.0])
    weighted = torch.nn.BCEWithLogitsLoss(pos_weight=torch.tensor(2.0))
    torch_loss = weighted(torch.tensor(logits), torch.tensor(y))
    assert _bce(logits, y, 2.0) == pytest.approx(float(torch_loss), rel=1e-12)

    eps = list(_tiny().episodes)
    labels = np.array([s.label for ep in eps for s in ep.steps])
    assert 0 < labels.mean() < 0.2  # help is the rare class here: balanced weighs it up ~9x
    held_out = synthetic_dataset(12, seed=5, steps=(4, 8), tokens=(6, 12)).episodes
    feats = [s.features for ep in held_out for s in ep.steps]
    probs = {}
    for mode in ("none", "balanced"):
        cfg = TrainConfig(lr=1e-3, max_epochs=3, val_fraction=0.0, class_weight=mode, model=SMALL)
        probs[mode] = 1 / (1 + np.exp(-step_logits(train_model(eps, cfg, progress=False).model, feats)))
    # Same seed, same batches: only the loss weighting differs. Early in training, before the model
    # separates the classes, the unweighted optimum is the base rate (~0.1) and the balanced one
    # multiplies its odds by n_neg / n_pos (~0.5): a large rise on held-out steps.
    assert probs["balanced"].mean() > probs["none"].mean() + 0.1, {k: v.mean() for k, v in probs.items()}
    with pytest.raises(Exception, match="class_weight"):
        TrainConfig(class_weight="inverse")
