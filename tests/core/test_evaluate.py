"""`insight evaluate` end to end on small FIXTURES, plus folds, metrics and Wilcoxon oracles."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
import torch
from scipy.stats import wilcoxon

from insight_cli.main import main
from insight_core.research.baseline_runs import WILCOXON_METRICS
from insight_core.research.datasets import write_dataset
from insight_core.research.eval_config import BASELINES, METHODS
from insight_core.research.evalstats import paired_wilcoxon, stars
from insight_core.research.metrics import pr_auc, realtime, roc_auc
from insight_core.research.splits import episode_folds
from insight_core.research.synthetic import synthetic_dataset

FAST = ["--epochs", "2", "--d-ff", "64", "--patience", "2"]  # a tiny recipe for CI time


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)  # the CLI sets its own thread count


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    a = synthetic_dataset(12, seed=1, steps=(5, 9), tokens=(6, 14), prefix="id")
    b = synthetic_dataset(
        6, seed=2, steps=(5, 9), tokens=(6, 14), prefix="shift", split="shift", separation=0.6
    )
    write_dataset(root / "a", a)
    write_dataset(root / "b", b)
    return root, a, b


def test_evaluate_writes_every_artifact(datasets, tmp_path, capsys):
    root, a, _ = datasets
    out = tmp_path / "eval"
    assert (
        main(
            ["evaluate", "--data", str(root / "a"), "--folds", "3", "--out", str(out), "--save-models", *FAST]
        )
        == 0
    )
    assert "Help detection on Test=STRONG" in capsys.readouterr().out
    for name in (
        "results.json",
        "tables.md",
        "tables.tex",
        "boxplot_test_strong.png",
        "boxplot_test_weak.png",
        "timeline.png",
        "roc.png",
    ):
        assert (out / name).stat().st_size > 0, name
    assert (out / "timeline.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads((out / "results.json").read_text())
    assert res["baselines"]["methods"] == list(BASELINES) and res["baselines"]["skipped"] == {}
    assert len(res["rows"]) == 2 * (6 + len(BASELINES))  # (methods + baselines) x 2 test labels
    n_labelled = sum(int((ep.labels >= 0).sum()) for ep in a.episodes)
    for row in res["rows"]:
        assert set(row) >= {"method", "train_labels", "test_labels", "per_fold", "mean", "std", "pooled"}
        assert all(len(v) == 3 for v in row["per_fold"].values())
        pooled = row["pooled"]
        total = pooled["tp"] + pooled["fp"] + pooled["fn"] + pooled["tn"]
        assert total == (n_labelled if row["test_labels"] == "strong" else len(a.episodes))
        assert row["mean"]["f1"] == pytest.approx(np.mean(row["per_fold"]["f1"]))
    assert {r["train_labels"] for r in res["rows"] if r["method"].startswith("cp-w")} == {"weak"}
    assert {r["train_labels"] for r in res["rows"] if r["method"].endswith("-s")} == {"strong"}
    assert len(res["wilcoxon"]) == 2 * 2 * (4 + len(BASELINES)) * 6  # labels x ours x baselines x metrics
    tf = res["threshold_free"]
    assert [r["method"] for r in tf["rows"]] == [*METHODS, *BASELINES]
    assert all(len(v) == 3 for r in tf["rows"] for v in r["per_fold"].values())
    always = next(r for r in tf["rows"] if r["method"] == "ask-always")
    assert always["mean"]["step_roc_auc"] == 0.5 and always["mean"]["op_help_step_recall"] == 0.0
    assert len(tf["wilcoxon"]) == 2 * (4 + len(BASELINES)) * len(WILCOXON_METRICS)
    assert set(tf["roc"]) == {*METHODS, *BASELINES}
    md = (out / "tables.md").read_text()
    assert "| Ask always |" in md and "Help rec. @op" in md
    assert {r["method"] for r in res["realtime"]} == {r["method"] for r in res["rows"]}
    assert res["timeline"]["outcome"] == 1
    assert len(list((out / "models").glob("fold_*/insight-*/model.safetensors"))) == 6
    (out / "tables.md").unlink()
    (out / "roc.png").unlink()
    assert main(["report", str(out)]) == 0
    assert (out / "tables.md").read_text() == md and (out / "roc.png").is_file()  # from results.json alone


def test_transfer_setting_tests_every_fold_on_the_other_dataset(datasets, tmp_path):
    root, a, b = datasets
    out = tmp_path / "transfer"
    assert (
        main(
            [
                "evaluate",
                "--data",
                str(root / "a"),
                "--test",
                str(root / "b"),
                "--folds",
                "2",
                "--methods",
                "insight-strong",
                "cp-w-entropy",
                "--out",
                str(out),
                *FAST,
            ]
        )
        == 0
    )
    res = json.loads((out / "results.json").read_text())
    assert [f["n_test_episodes"] for f in res["folds"]] == [len(b.episodes)] * 2
    assert res["data"]["mode"] == "transfer" and "shift" in res["data"]["test"]
    assert (
        main(["evaluate", "--data", str(root / "a"), "--data", str(root / "a"), "--out", str(out)]) == 2
    )  # merging a dataset with itself duplicates episode ids


def test_folds_partition_episodes():
    folds = episode_folds(23, 10, 1337)
    assert sorted(itertools.chain.from_iterable(folds)) == list(range(23))
    assert [len(f) for f in folds] == [3, 3, 3, 2, 2, 2, 2, 2, 2, 2]
    assert all(np.array_equal(x, y) for x, y in zip(folds, episode_folds(23, 10, 1337)))


def test_auc_oracles():
    rng = np.random.default_rng(0)
    y = rng.random(60) < 0.4
    s = np.round(rng.normal(size=60) + y, 1)  # rounding creates ties
    pairs = [(1.0 if a > b else 0.5 if a == b else 0.0) for a in s[y] for b in s[~y]]
    assert roc_auc(y, s) == pytest.approx(np.mean(pairs))
    # Average precision by hand: precision at each positive's rank, ties resolved as one block.
    assert pr_auc([1, 0, 1, 0], [0.9, 0.8, 0.7, 0.1]) == pytest.approx((1 + 2 / 3) / 2)
    assert np.isnan(roc_auc([1, 1], [0.1, 0.2]))


def test_realtime_metrics_by_hand():
    flags = [
        np.array([0, 0, 1, 1], bool),
        np.array([0, 0, 0], bool),
        np.array([1, 0], bool),
        np.array([0, 1, 0, 0, 0], bool),
    ]
    m = realtime(flags, [1, 1, 0, 0])
    assert m["failure_detection"] == 0.5 and m["success_purity"] == 0.0
    assert m["ttfh"] == 3 and m["ttfh_normalized"] == 0.75
    assert m["flags_per_failure"] == 1.0 and m["flags_per_success"] == 1.0
    assert m["flag_rate_success"] == pytest.approx((0.5 + 0.2) / 2)


def test_paired_wilcoxon():
    a = [0.8, 0.7, 0.9, 0.85, 0.75, 0.8, 0.9, 0.7, 0.88, 0.83]
    b = [0.5, 0.6, 0.55, 0.4, 0.62, 0.5, 0.45, 0.58, 0.52, 0.49]
    stat, p, n = paired_wilcoxon(a, b)
    assert p == pytest.approx(wilcoxon(a, b).pvalue) and n == 10 and stars(p) == "**"
    assert paired_wilcoxon(a, a)[1] == 1.0
    assert paired_wilcoxon([np.nan, 1.0], [0.0, 0.5])[2] == 1


def test_outcome_only_data_needs_weak_methods(tmp_path):
    """Flywheel data often has outcomes but no step labels: weak methods run, strong ones refuse."""
    import dataclasses

    from insight_core.research.records import RolloutDataset

    ds = synthetic_dataset(8, seed=3, steps=(4, 6), tokens=(6, 10))
    eps = tuple(
        dataclasses.replace(ep, steps=tuple(dataclasses.replace(s, label=-1) for s in ep.steps))
        for ep in ds.episodes
    )
    write_dataset(tmp_path / "ds", RolloutDataset(ds.contract, eps))
    base = ["evaluate", "--data", str(tmp_path / "ds"), "--folds", "2", "--out", str(tmp_path / "o"), *FAST]
    assert main(base) == 2
    assert main([*base, "--methods", "insight-weak", "cp-w-entropy"]) == 0
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    strong_rows = [r for r in res["rows"] if r["test_labels"] == "strong"]
    assert all(r["mean"]["f1"] is None and r["per_fold"]["n"] == [0, 0] for r in strong_rows)
    assert all(r["mean"]["accuracy"] is not None for r in res["rows"] if r["test_labels"] == "weak")
