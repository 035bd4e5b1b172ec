"""The protocol's machinery: release splits, resumable fold files, parallel folds, both
decode-failure rules, scikit-learn metrics against the hand-written ones they replaced."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from sklearn.model_selection import KFold, StratifiedShuffleSplit

from insight_core.errors import InsightError
from insight_core.model_config import ModelConfig
from insight_core.research.eval_config import EvalConfig
from insight_core.research.evaluate import fold_plan, run_folds
from insight_core.research.metrics import confusion, from_confusion, pr_auc
from insight_core.research.pipeline import evaluate
from insight_core.research.records import RolloutDataset
from insight_core.research.splits import release_folds, release_validation
from insight_core.research.synthetic import synthetic_dataset
from insight_core.research.train_config import TrainConfig

TINY = TrainConfig(max_epochs=2, patience=2, model=ModelConfig(d_ff=64))

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/core/conftest.py


@pytest.fixture(scope="module")
def data() -> RolloutDataset:
    ds = synthetic_dataset(18, seed=1, steps=(4, 7), tokens=(5, 12), prefix="p")
    # every fourth step of every third episode failed to decode
    eps = [
        dataclasses.replace(
            ep,
            steps=tuple(
                dataclasses.replace(s, decode_failed=(e % 3 == 0 and i % 4 == 0))
                for i, s in enumerate(ep.steps)
            ),
        )
        for e, ep in enumerate(ds.episodes)
    ]
    return dataclasses.replace(ds, episodes=tuple(eps))


def _rows(results: dict) -> str:
    return json.dumps([results["rows"], results["other_decode_rule"], results["realtime"]], sort_keys=True)


def test_release_splits_are_scikit_learns():
    folds = release_folds(37, 10)
    ref = [np.sort(t) for _, t in KFold(10, shuffle=True, random_state=42).split(np.zeros(37))]
    assert all(np.array_equal(a, b) for a, b in zip(folds, ref, strict=True))
    outcomes = np.array([0, 1] * 15 + [0] * 7)
    tr, va = release_validation(outcomes, 3)
    sss = StratifiedShuffleSplit(n_splits=1, test_size=0.12, random_state=45)
    ref_tr, ref_va = next(sss.split(np.zeros(outcomes.size), outcomes))
    assert np.array_equal(va, np.sort(ref_va)) and np.array_equal(tr, np.sort(ref_tr))
    with pytest.raises(InsightError, match="outcomes"):
        release_validation(np.array([0, 0, 0, 1]), 0)


def test_release_plan_validation_lies_inside_training(data):
    plan = fold_plan(data, EvalConfig(folds=3, splits="release", train=TINY))
    for k, fold in enumerate(plan):
        assert set(fold["val"]) < set(fold["train"])
        assert not set(fold["train"]) & set(fold["test"])
        assert np.array_equal(fold["test"], release_folds(len(data.episodes), 3)[k])


def test_evaluate_resumes_finished_folds_and_reproduces_the_result(data, tmp_path):
    config = EvalConfig(folds=3, train=TINY, splits="release")
    first = evaluate(data, config, tmp_path / "run", progress=False)
    folds = tmp_path / "run" / "folds"
    assert sorted(p.name for p in folds.iterdir()) == [
        f"fold_{k}.{x}" for k in range(3) for x in ("json", "npz")
    ]
    (folds / "fold_1.json").unlink()  # as if interrupted during fold 1
    second = evaluate(data, config, tmp_path / "run", progress=False)
    assert _rows(second) == _rows(first)
    kept = [f["seconds"] for f in second["folds"]]
    assert kept[0] == first["folds"][0]["seconds"] and kept[2] == first["folds"][2]["seconds"]  # loaded
    assert kept[1] != first["folds"][1]["seconds"]  # trained again, same predictions
    with pytest.raises(InsightError, match=r"another config \(beta: 0.2 -> 0.1\)"):
        evaluate(data, dataclasses.replace(config, beta=0.1), tmp_path / "run", progress=False)
    wider = dataclasses.replace(TINY, model=ModelConfig(d_ff=128))
    with pytest.raises(InsightError, match=r"train\.model\.d_ff: 64 -> 128"):
        evaluate(data, dataclasses.replace(config, train=wider), tmp_path / "run", progress=False)
    fewer = dataclasses.replace(data, episodes=data.episodes[:-1])
    with pytest.raises(InsightError, match="other data"):
        evaluate(fewer, config, tmp_path / "run", progress=False)
    assert _rows(evaluate(data, config, tmp_path / "run", progress=False)) == _rows(first)  # nothing lost


def test_a_fold_killed_mid_training_resumes_from_its_last_epoch(data, tmp_path, monkeypatch):
    """A weak fold takes up to an hour on the larger settings: a rerun continues its training from the
    last written epoch (the state file beside the fold files) and reproduces the whole run."""
    import insight_core.research.train as train_mod

    config = EvalConfig(folds=3, train=dataclasses.replace(TINY, max_epochs=3), splits="release",
                        methods=("insight-weak", "cp-w-entropy"))
    whole = evaluate(data, config, tmp_path / "whole", progress=False)
    monkeypatch.setattr(train_mod, "STATE_EVERY_S", 0.0)  # a state after every epoch
    real, calls = train_mod._validation, iter(range(1, 10**6))

    def validation(*args, **kwargs):  # fault injection: killed in fold 0's second epoch
        if next(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(train_mod, "_validation", validation)
        with pytest.raises(KeyboardInterrupt):
            evaluate(data, config, tmp_path / "run", progress=False)
    folds = tmp_path / "run" / "folds"
    assert sorted(p.name for p in folds.iterdir()) == ["fold_0.insight-weak.training.safetensors"]
    again = evaluate(data, config, tmp_path / "run", progress=False)
    assert _rows(again) == _rows(whole)
    assert not list(folds.glob("*.safetensors"))


def test_parallel_folds_give_the_same_predictions(data):
    config = EvalConfig(folds=3, train=TINY)
    one = run_folds(data, config, progress=False)
    two = run_folds(data, config, progress=False, jobs=2)
    assert [p.fold for p in two] == [0, 1, 2]
    for a, b in zip(one, two, strict=True):
        assert a.thresholds == b.thresholds
        for m in config.methods:
            for (sa, fa), (sb, fb) in zip(a.outputs[m], b.outputs[m], strict=True):
                assert np.array_equal(sa, sb) and np.array_equal(fa, fb)


def test_both_decode_rules_are_reported(data, tmp_path):
    results = evaluate(data, EvalConfig(folds=3, train=TINY), tmp_path / "r", progress=False)
    other = results["other_decode_rule"]
    assert results["config"]["decode_failed_asks"] is True and other["decode_failed_asks"] is False
    for asks, without in zip(results["rows"], other["rows"], strict=True):
        assert (asks["method"], asks["test_labels"]) == (without["method"], without["test_labels"])
        # decode failures only add flags: never fewer true positives, never more misses
        assert asks["pooled"]["tp"] >= without["pooled"]["tp"]
        assert asks["pooled"]["fn"] <= without["pooled"]["fn"]
    assert any(
        a["pooled"]["tp"] + a["pooled"]["fp"] > b["pooled"]["tp"] + b["pooled"]["fp"]
        for a, b in zip(results["rows"], other["rows"])
    )
    assert "model only" in (tmp_path / "r" / "tables.md").read_text()


def _old_pr_auc(y, s):
    """The hand-written average precision that scikit-learn's replaced (ties as one block)."""
    t, s = np.asarray(y, bool), np.asarray(s, float)
    order = np.argsort(-s, kind="stable")
    s, t = s[order], t[order]
    last = np.r_[np.flatnonzero(np.diff(s)), s.size - 1]
    tp = np.cumsum(t)[last]
    return float((tp / (last + 1) * np.diff(np.r_[0, tp]) / t.sum()).sum())


def test_scikit_learn_metrics_equal_the_hand_written_ones():
    from sklearn.metrics import f1_score, precision_score, recall_score

    rng = np.random.default_rng(5)
    for _ in range(20):
        y = rng.random(50) < 0.4
        s = np.round(rng.normal(size=50) + y, 1)  # ties
        assert pr_auc(y, s) == pytest.approx(_old_pr_auc(y, s))
        pred = s > 0.3
        m = from_confusion(confusion(y, pred))
        assert m["f1"] == pytest.approx(f1_score(y, pred, zero_division=0))
        assert m["precision"] == pytest.approx(precision_score(y, pred, zero_division=0))
        assert m["recall"] == pytest.approx(recall_score(y, pred, zero_division=0))


def test_cli_evaluate_release_splits_in_parallel_then_resumes(data, tmp_path, capsys, caplog):
    from insight_cli.main import main
    from insight_core.research.datasets import write_dataset

    write_dataset(tmp_path / "ds", data)
    argv = ["evaluate", "--data", str(tmp_path / "ds"), "--out", str(tmp_path / "ev"), "--folds", "3"]
    argv += ["--splits", "release", "--jobs", "2", "--epochs", "1", "--d-ff", "64"]
    assert main(argv) == 0
    first = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert first["config"]["splits"] == "release" and first["jobs"] == 2
    caplog.set_level("INFO")
    assert main(argv) == 0
    assert "resuming: folds [0, 1, 2]" in caplog.text
    second = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert _rows(second) == _rows(first)


@pytest.mark.parametrize("splits", ["release", "project"])
def test_saved_fold_models_serve_another_test_set_without_training(data, tmp_path, splits):
    """Combined and transfer (like in_distribution and shift) train the same fold models: a
    --save-models run's models score a second test set and give what training again would."""
    insight = ("insight-strong", "insight-weak")
    saved = EvalConfig(folds=3, train=TINY, splits=splits, methods=insight, save_models=True)
    run_folds(data, saved, out=tmp_path / "cv", progress=False)
    other = synthetic_dataset(5, seed=9, steps=(4, 7), tokens=(5, 12), prefix="o")
    base = EvalConfig(folds=3, train=TINY, splits=splits, methods=insight)
    trained = run_folds(data, base, test=other, progress=False)
    reused = run_folds(data, dataclasses.replace(base, models_from=str(tmp_path / "cv")), test=other,
                       progress=False)
    for a, b in zip(trained, reused, strict=True):
        assert a.thresholds == b.thresholds
        for m in insight:
            record = json.loads((tmp_path / "cv" / "models" / f"fold_{a.fold}" / f"{m}.json").read_text())
            assert b.training[m] == record["training"]  # the run that trained it
            assert b.training[m]["epochs"] == a.training[m]["epochs"]
            for (sa, fa), (sb, fb) in zip(a.outputs[m], b.outputs[m], strict=True):
                np.testing.assert_allclose(sb, sa, rtol=0, atol=1e-6)
                assert np.array_equal(fa, fb)
    # the threshold is chosen anew: best validation F1 from the same models
    best_f1 = dataclasses.replace(TINY, threshold="best_f1")
    best = run_folds(data, dataclasses.replace(base, models_from=str(tmp_path / "cv"), train=best_f1),
                     test=other, progress=False)
    retrained = run_folds(data, dataclasses.replace(base, train=best_f1), test=other, progress=False)
    assert [p.thresholds for p in best] == [p.thresholds for p in retrained]
    assert [p.thresholds for p in best] != [p.thresholds for p in trained]  # not the fixed 0.5
    # another recipe's fold models are refused, naming the file
    with pytest.raises(InsightError, match="insight-strong.json"):
        run_folds(data, dataclasses.replace(base, models_from=str(tmp_path / "cv"),
                                            train=dataclasses.replace(TINY, seed=7)), test=other,
                  progress=False)
    with pytest.raises(InsightError, match="models_from"):
        run_folds(data, dataclasses.replace(base, models_from=str(tmp_path / "none")), test=other,
                  progress=False)


def test_ensemble_scores_every_fold_with_the_mean_logit_of_all_fold_models(data, tmp_path):
    """--ensemble (the release's deployment): each fold's INSIGHT scores are the sigmoid of the
    mean logit of all the saved fold models, at the fixed threshold; CP is unchanged."""
    from scipy.special import expit

    from insight_core.checkpoint import load_checkpoint
    from insight_core.research.train import step_logits

    methods = ("insight-strong", "insight-weak", "cp-s-entropy")
    saved = EvalConfig(folds=3, train=TINY, splits="release", methods=methods, save_models=True)
    run_folds(data, saved, out=tmp_path / "cv", progress=False)
    other = synthetic_dataset(5, seed=9, steps=(4, 7), tokens=(5, 12), prefix="o")
    base = EvalConfig(folds=3, train=TINY, splits="release", methods=methods)
    single = run_folds(data, dataclasses.replace(base, models_from=str(tmp_path / "cv")), test=other,
                       progress=False)
    ens_config = dataclasses.replace(base, models_from=str(tmp_path / "cv"), ensemble=True)
    ensemble = run_folds(data, ens_config, test=other, progress=False, jobs=2)
    feats = [s.features for ep in other.episodes for s in ep.steps]
    for m in ("insight-strong", "insight-weak"):
        models = [load_checkpoint(tmp_path / "cv" / "models" / f"fold_{k}" / m)[0] for k in range(3)]
        want = expit(np.mean([step_logits(model, feats) for model in models], axis=0))
        for pred in ensemble:
            got = np.concatenate([s for s, _ in pred.outputs[m]])
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
            assert np.array_equal(np.concatenate([f for _, f in pred.outputs[m]]), want >= 0.5)
            assert pred.training[m]["models"] == 3
        # not any single fold model's scores
        assert all(not np.allclose(np.concatenate([s for s, _ in p.outputs[m]]), want) for p in single)
    for a, b in zip(single, ensemble, strict=True):
        for (sa, _), (sb, _) in zip(a.outputs["cp-s-entropy"], b.outputs["cp-s-entropy"], strict=True):
            assert np.array_equal(sa, sb)
    # refused: without --models-from, with a validation-chosen threshold, without a test set
    with pytest.raises(InsightError, match="ensemble: expected a --models-from run"):
        dataclasses.replace(base, ensemble=True)
    with pytest.raises(InsightError, match="ensemble: expected the fixed threshold"):
        dataclasses.replace(ens_config, train=dataclasses.replace(TINY, threshold="best_f1"))
    with pytest.raises(InsightError, match="ensemble: expected a --test dataset"):
        run_folds(data, ens_config, progress=False)
