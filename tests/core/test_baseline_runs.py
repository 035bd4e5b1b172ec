"""The baselines on a protocol run's folds (`baseline_runs`), their threshold-free metrics and the
Wilcoxon pairing against INSIGHT, on hand-made folds whose answers are known; and the committed
runs' tables, which `insight report` must still reproduce byte for byte."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import wilcoxon

from insight_cli.main import main
from insight_core.errors import InsightError
from insight_core.research.baseline_runs import (
    add_baselines,
    fold_metrics,
    ranking_wilcoxon,
    threshold_free,
)
from insight_core.research.eval_config import BASELINES, EvalConfig
from insight_core.research.fold_store import FoldPredictions, run_config
from insight_core.research.records import EpisodeRecord, StepRecord
from insight_core.research.report import tables

ROOT = Path(__file__).resolve().parents[2]


def episode(eid: str, labels, outcome: int, task: str, n_tokens=None) -> EpisodeRecord:
    steps = []
    for i, lab in enumerate(labels):
        n = 4 if n_tokens is None else n_tokens[i]
        x = np.zeros((n, 4), np.float32)
        x[:, 2] = 0.5
        steps.append(StepRecord(index=i, features=x, label=lab))
    return EpisodeRecord(eid, "r0", task, "in_distribution", outcome, "p0", tuple(steps))


def fold(k: int, test, scores) -> FoldPredictions:
    outputs = {"insight-strong": [(np.asarray(s, float), np.asarray(s, float) > 0.5) for s in scores]}
    return FoldPredictions(k, tuple(test), outputs, {"insight-strong": 0.5}, 0.0)


def test_task_prior_on_a_fold_scores_each_test_step_with_its_tasks_training_help_rate():
    train = [episode("a0", [0, 0], 0, "a"), episode("a1", [0, 1], 1, "a"),
             episode("b0", [1, 1], 1, "b"), episode("b1", [0, 1], 1, "b")]
    test = [episode("ta", [0, 0, 1], 1, "a"), episode("tb", [1, 1], 1, "b"), episode("tc", [0], 0, "c")]
    folds, added, skipped = add_baselines([fold(0, test, [[0.1, 0.2, 0.9], [0.8, 0.9], [0.1]])], [train],
                                          ("ask-always", "task-prior-s", "task-prior-w"))
    assert added == ["ask-always", "task-prior-s", "task-prior-w"] and skipped == {}
    out = folds[0].outputs
    assert [s.tolist() for s, _ in out["task-prior-s"]] == [[0.25] * 3, [0.75] * 2, [0.5]]  # c: unseen
    assert [s.tolist() for s, _ in out["task-prior-w"]] == [[0.5] * 3, [1.0] * 2, [0.75]]
    assert all(f.all() for _, f in out["ask-always"])
    assert folds[0].thresholds["ask-always"] == 0.0 and "insight-strong" in out


def test_step_length_is_a_perfect_ranker_where_length_is_the_label():
    def ep(eid, labels, outcome):
        return episode(eid, labels, outcome, "t", n_tokens=[30 if lab else 5 for lab in labels])

    train = [ep("r0", [0, 1, 1], 1), ep("r1", [0, 0], 0)]
    test = [ep("e0", [0, 0, 1], 1), ep("e1", [0, 0], 0), ep("e2", [1, 0], 1)]
    scores = [[0.5] * 3, [0.5] * 2, [0.5] * 2]
    folds, _, _ = add_baselines([fold(0, test, scores)], [train], ("step-length-s",))
    m = fold_metrics(folds[0], "step-length-s", decode_failed_asks=False)
    assert m["step_roc_auc"] == 1.0 and m["step_pr_auc"] == 1.0
    # one success episode: at most 10 % of it may ask -> none; every help step is longer than it
    assert m["op_help_step_recall"] == 1.0 and m["op_failure_recall"] == 1.0 and m["op_false_ask_rate"] == 0
    assert m["op_lead_to_help"] == 0.0  # flagged exactly at the first help step
    assert m["op_lead_to_end"] == pytest.approx((0 + 1) / 2)  # e0: last step; e2: one step before the end


def test_operating_point_on_a_hand_computed_fold():
    # 10 success episodes with max scores 0.1..1.0; at most 1 may ask: threshold 0.9 (only 1.0 asks)
    succ = [episode(f"s{i}", [0, 0], 0, "t") for i in range(10)]
    fail = [episode("f0", [0, 1, 1], 1, "t"), episode("f1", [0, 0, 1], 1, "t")]
    scores = [[0.0, (i + 1) / 10] for i in range(10)] + [[0.2, 0.95, 0.5], [0.1, 0.3, 0.85]]
    m = fold_metrics(fold(0, succ + fail, scores), "insight-strong", decode_failed_asks=False)
    assert m["op_success_ask_rate"] == pytest.approx(0.1)
    assert m["op_help_step_recall"] == pytest.approx(1 / 3)  # of help steps 0.95, 0.5, 0.85 only 0.95 > 0.9
    assert m["op_failure_recall"] == pytest.approx(0.5)
    assert m["op_false_ask_rate"] == pytest.approx(1 / 23)  # 20 + 1 + 2 no-help steps, only s9's 1.0
    assert m["op_lead_to_help"] == 0.0 and m["op_lead_to_end"] == 1.0  # f0: first flag on step 1 of 3


def test_wilcoxon_pairs_each_fold_with_the_same_fold_and_drops_unknown_pairs():
    a = [0.9, 0.8, 0.85, 0.95, 0.7, 0.88, 0.92, math.nan]
    b = [0.6, 0.7, 0.5, 0.55, 0.72, 0.61, 0.58, 0.4]
    rows = [{"method": "insight-strong", "per_fold": {m: a for m in ("step_roc_auc",)}},
            {"method": "task-prior-s", "per_fold": {m: b for m in ("step_roc_auc",)}}]
    for r in rows:  # the other metrics all unknown
        r["per_fold"].update({m: [math.nan] * 8 for m in ("within_step_roc_auc", "episode_roc_auc",
                             "within_episode_roc_auc", "op_help_step_recall", "op_failure_recall")})
    tests = {t["metric"]: t for t in ranking_wilcoxon(rows)}
    t = tests["step_roc_auc"]
    assert (t["method"], t["baseline"], t["n_folds"]) == ("insight-strong", "task-prior-s", 7)
    assert t["p_value"] == pytest.approx(wilcoxon(a[:7], b[:7]).pvalue)
    assert t["mean_difference"] == pytest.approx(np.mean(np.subtract(a[:7], b[:7])))
    # shuffling one side's folds breaks the pairing: a different statistic
    shuffled = dict(rows[1], per_fold={**rows[1]["per_fold"], "step_roc_auc": b[::-1]})
    assert ranking_wilcoxon([rows[0], shuffled])[0]["statistic"] != t["statistic"]
    assert tests["op_failure_recall"]["n_folds"] == 0 and math.isnan(tests["op_failure_recall"]["p_value"])


def test_a_baseline_that_cannot_be_fitted_is_skipped_with_its_reason():
    train = [episode("a0", [1, 1], 1, "a"), episode("a1", [1], 1, "a")]  # one class only
    test = [episode("t0", [0, 1], 1, "a")]
    folds, added, skipped = add_baselines([fold(0, test, [[0.1, 0.9]])], [train],
                                          ("logistic-s", "ask-always"))
    assert added == ["ask-always"] and "both classes" in skipped["logistic-s"]
    assert set(folds[0].outputs) == {"insight-strong", "ask-always"}
    rows = threshold_free(folds, ["insight-strong", "ask-always"], decode_failed_asks=False)
    assert rows[0]["mean"]["step_roc_auc"] == 1.0 and rows[1]["mean"]["step_roc_auc"] == 0.5


def test_baselines_are_config_checked_and_leave_the_fold_fingerprint_alone():
    with pytest.raises(InsightError, match="baselines"):
        EvalConfig(baselines=("ask-never",))
    with pytest.raises(InsightError, match="baselines"):
        EvalConfig(baselines=("ask-always", "ask-always"))
    assert run_config(EvalConfig()) == run_config(EvalConfig(baselines=()))
    assert EvalConfig().baselines == BASELINES


def test_baselines_none_and_a_bad_mix_on_the_command_line(tmp_path, capsys):
    rc = main(["evaluate", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--baselines", "none",
               "ask-always"])
    assert rc == 2 and "baselines" in capsys.readouterr().err


def committed_runs() -> list[Path]:
    return sorted(p.parent for p in (ROOT / "docs" / "results").rglob("results.json")
                  if (p.parent / "tables.md").is_file())


def test_the_committed_runs_tables_are_reproduced_byte_for_byte():
    """`insight report` on every committed run (none has the issue-30 fields) writes its tables unchanged."""
    runs = committed_runs()
    assert len(runs) >= 60
    for run in runs:
        res = json.loads((run / "results.json").read_text())
        assert tables(res, latex=False) == (run / "tables.md").read_text(), run
        if (run / "tables.tex").is_file():
            assert tables(res, latex=True) == (run / "tables.tex").read_text(), run
