"""Issue 30's baselines and threshold-free / operating-point metrics, each on a fixture whose
answer is known by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from insight_core.errors import InsightError
from insight_core.research.baselines import (
    BaselineConfig,
    best_f1_cut,
    fit_baseline,
    windowed_entropy,
)
from insight_core.research.conformal import missed_help_threshold
from insight_core.research.ranking_metrics import (
    detection_lead,
    operating_point,
    ranking,
    within_task_ranking,
)
from insight_core.research.records import EpisodeRecord, StepRecord


def step(i: int, label: int, n_tokens: int = 4, entropy: float = 0.5, feats=None) -> StepRecord:
    x = np.zeros((n_tokens, 4), np.float32)
    x[:, 0], x[:, 1], x[:, 2], x[:, 3] = 0.3, 0.4, entropy, -0.2
    if feats is not None:
        x[:] = np.asarray(feats, np.float32)
    return StepRecord(index=i, features=x, label=label)


def episode(eid: str, labels, outcome: int, task: str = "reach", **per_step) -> EpisodeRecord:
    steps = []
    for i, lab in enumerate(labels):
        kw = {k: v[i] for k, v in per_step.items()}
        steps.append(step(i, lab, **kw))
    return EpisodeRecord(eid, "r0", task, "in_distribution", outcome, "p0", tuple(steps))


# ---- baselines ---------------------------------------------------------------------------------


def two_task_fixture() -> list[EpisodeRecord]:
    # task a: 1 of 4 labelled steps is help; task b: 3 of 4 (one unknown step is ignored)
    return [
        episode("a0", [0, 0], 0, "a"),
        episode("a1", [0, 1], 1, "a"),
        episode("b0", [1, 1, -1], 1, "b"),
        episode("b1", [0, 1], 1, "b"),
    ]


def test_task_prior_is_the_training_help_rate_per_task_and_the_overall_rate_for_an_unseen_task():
    fitted = BaselineConfig("task-prior").fit(two_task_fixture())
    assert fitted.params["rates"] == {"a": 0.25, "b": 0.75}
    assert fitted.params["overall"] == 0.5
    test = [episode("ta", [0, 0, 1], 1, "a"), episode("tb", [1], 1, "b"), episode("tc", [0, 1], 1, "c")]
    assert fitted.score(test[0]).tolist() == [0.25] * 3
    assert fitted.score(test[1]).tolist() == [0.75]
    assert fitted.score(test[2]).tolist() == [0.5, 0.5]
    # best F1 on training: asking task b only (tp 3, fp 1, fn 1: F1 0.75) beats asking all (0.667)
    assert fitted.threshold == 0.5 and fitted.params["train_f1"] == pytest.approx(0.75)
    assert fitted.flags(test[1]).tolist() == [True] and not fitted.flags(test[0]).any()
    assert fitted.flags(test[2]).tolist() == [False, False]  # 0.5 is not > 0.5


def test_task_prior_weak_is_the_failure_rate_per_task():
    fitted = BaselineConfig("task-prior", supervision="weak").fit(two_task_fixture())
    assert fitted.params["rates"] == {"a": 0.5, "b": 1.0}
    assert fitted.n_train == 4  # known-outcome episodes


def test_ask_always_asks_on_every_step():
    fitted = BaselineConfig("ask-always").fit(two_task_fixture())
    ep = episode("t", [0, 0, 1, -1], 1)
    assert fitted.score(ep).tolist() == [1.0] * 4
    assert fitted.flags(ep).all()


@pytest.mark.parametrize("help_len, safe_len, direction", [(20, 10, 1.0), (10, 20, -1.0)])
def test_step_length_alone_recovers_labels_that_are_the_length(help_len, safe_len, direction):
    labels = [[0, 0, 1, 1], [0, 1, 1, 1], [0, 0, 0, 1]]
    train = [episode(f"e{i}", lab, 1, n_tokens=[help_len if v else safe_len for v in lab])
             for i, lab in enumerate(labels)]
    fitted = BaselineConfig("step-length").fit(train)
    assert fitted.params["direction"] == direction
    assert fitted.threshold == pytest.approx(direction * 15)  # the midpoint of the two lengths
    test_labels = [1, 0, 1, 0, 0]
    test = episode("t", test_labels, 1, n_tokens=[help_len if v else safe_len for v in test_labels])
    assert fitted.flags(test).tolist() == [bool(v) for v in test_labels]


def test_logistic_regression_separates_a_linearly_separable_fixture():
    rng = np.random.default_rng(0)
    train = []
    for e in range(6):
        labels = rng.integers(0, 2, size=8).tolist()
        # help steps: high entropy, low logp; a margin of 1 between the classes
        ent = [2.0 + rng.uniform(0, 0.5) if v else 0.5 + rng.uniform(0, 0.5) for v in labels]
        train.append(episode(f"e{e}", labels, 1, entropy=ent))
    fitted = BaselineConfig("logistic").fit(train)
    assert fitted.params["train_f1"] == 1.0
    assert fitted.params["coef"][2] > 0  # entropy pushes towards help
    test_labels = [0, 1, 1, 0, 1]
    test = episode("t", test_labels, 1, entropy=[2.2 if v else 0.7 for v in test_labels])
    assert fitted.flags(test).tolist() == [bool(v) for v in test_labels]
    p = fitted.score(test)
    assert ((p > 0.5) == np.array(test_labels, bool)).all()


def test_logistic_regression_needs_both_classes():
    with pytest.raises(InsightError, match="both classes"):
        BaselineConfig("logistic").fit([episode("e", [0, 0, 0], 0)])


def test_windowed_entropy_is_the_running_mean_of_the_last_w_steps():
    ep = episode("e", [0] * 5, 0, entropy=[1.0, 2.0, 3.0, 4.0, 5.0])
    assert windowed_entropy(ep, 1).tolist() == [1, 2, 3, 4, 5]
    assert windowed_entropy(ep, 3).tolist() == pytest.approx([1.0, 1.5, 2.0, 3.0, 4.0])
    assert windowed_entropy(ep, 10).tolist() == pytest.approx([1.0, 1.5, 2.0, 2.5, 3.0])


def test_windowed_entropy_detector_flags_from_the_step_where_entropy_rises():
    # failures: entropy jumps from 0.1 to 2.0 at their onset, and every step from there is help
    train = []
    for e, onset in enumerate([3, 5, 7]):
        labels = [int(i >= onset) for i in range(10)]
        train.append(episode(f"f{e}", labels, 1, entropy=[2.0 if v else 0.1 for v in labels]))
    train.append(episode("s", [0] * 10, 0, entropy=[0.1] * 10))
    fitted = BaselineConfig("windowed-entropy", windows=(4, 1, 2)).fit(train)
    assert fitted.params["window"] == 1 and fitted.params["train_f1"] == 1.0
    test = episode("t", [int(i >= 6) for i in range(9)], 1, entropy=[0.1] * 6 + [2.0] * 3)
    flags = fitted.flags(test)
    assert int(np.argmax(flags)) == 6 and flags[6:].all() and not flags[:6].any()
    # with only w = 4 allowed the running mean crosses later: (0.1 * 2 + 2.0 * 2) / 4 = 1.05 at step 7
    slow = BaselineConfig("windowed-entropy", windows=(4,)).fit(train)
    assert slow.params["window"] == 4 and slow.flags(test).any()
    assert int(np.argmax(slow.flags(test))) >= 6


def test_best_f1_cut_is_a_midpoint_and_ties_take_the_largest_cut():
    cut, f1 = best_f1_cut(np.array([0.1, 0.2, 0.8, 0.9]), np.array([0, 0, 1, 1]))
    assert cut == pytest.approx(0.5) and f1 == 1.0
    # no positives: every cut has F1 0, the largest (never ask) wins
    assert best_f1_cut(np.array([0.1, 0.2]), np.array([0, 0]))[0] == math.inf
    # every case positive: asking all (-inf) is the only F1 = 1
    assert best_f1_cut(np.array([0.3, 0.3]), np.array([1, 1]))[0] == -math.inf


def test_missed_help_threshold_mode_is_cps_rule_on_the_baseline_score():
    train = two_task_fixture()
    fitted = BaselineConfig("task-prior", threshold="missed_help", beta=0.3).fit(train)
    help_scores = np.array([0.25, 0.75, 0.75, 0.75])  # a's one help step, b's three
    assert fitted.threshold == missed_help_threshold(help_scores, 0.3, "valid")


def test_bad_configs_and_inputs_are_insight_errors():
    for kw, name in [({"method": "oracle"}, "method"), ({"supervision": "both"}, "supervision"),
                     ({"threshold": "fixed"}, "threshold"), ({"beta": 1.0}, "beta"),
                     ({"windows": ()}, "windows"), ({"windows": (0,)}, "windows"), ({"c": 0}, "c")]:
        with pytest.raises(InsightError) as err:
            BaselineConfig(**kw)
        assert err.value.field == name
    with pytest.raises(InsightError, match="train_episodes"):
        BaselineConfig("task-prior").fit([episode("u", [-1, -1], -1)])
    with pytest.raises(InsightError, match=r"train_episodes\[0\]"):
        BaselineConfig("task-prior").fit(["not an episode"])
    with pytest.raises(InsightError, match="config"):
        fit_baseline("task-prior", two_task_fixture())


# ---- metrics without a threshold and at an operating point ------------------------------------


def test_roc_and_pr_auc_over_labelled_steps_match_hand_computed_values():
    eps = [episode("e0", [0, 1, -1], 1), episode("e1", [0, 1], 0)]
    scores = [np.array([0.1, 0.35, 99.0]), np.array([0.4, 0.8])]  # the unknown step is skipped
    r = ranking(eps, scores)
    # positives 0.35, 0.8 against negatives 0.1, 0.4: 3 of 4 pairs ordered -> ROC-AUC 0.75
    assert r.roc_auc == pytest.approx(0.75)
    # ranked 0.8 (+), 0.4 (-), 0.35 (+), 0.1 (-): AP = (1/1 + 2/3) / 2
    assert r.pr_auc == pytest.approx(5 / 6)
    assert (r.n, r.n_positive, r.reason) == (4, 2, None)
    # episode level: maxima 99 (failure) and 0.8 (success)
    e = ranking(eps, scores, level="episode")
    assert (e.roc_auc, e.pr_auc, e.n) == (1.0, 1.0, 2)


def test_within_task_macro_auc_skips_a_task_of_one_class():
    eps = [
        episode("a0", [0, 1, 1], 1, "a"),
        episode("a1", [0, 0], 0, "a"),
        episode("b0", [0, 0, 0], 0, "b"),  # no help: skipped
        episode("c0", [1, 0], 1, "c"),
    ]
    scores = [np.array([0.1, 0.6, 0.3]), np.array([0.4, 0.2]), np.array([0.9, 0.9, 0.9]),
              np.array([0.2, 0.7])]
    w = within_task_ranking(eps, scores)
    # a: positives 0.6, 0.3 vs negatives 0.1, 0.4, 0.2 -> 3 + 2 of 6 pairs = 5/6; c: 0 of 1 = 0
    assert w.per_task["a"].roc_auc == pytest.approx(5 / 6) and w.per_task["c"].roc_auc == 0.0
    assert w.tasks == ("a", "c") and "b" in w.skipped
    assert w.roc_auc == pytest.approx((5 / 6 + 0.0) / 2)
    # a: ranked 0.6 (+), 0.4, 0.3 (+), 0.2, 0.1 -> AP (1 + 2/3) / 2; c: AP 1/2
    assert w.pr_auc == pytest.approx(((1 + 2 / 3) / 2 + 0.5) / 2)
    none = within_task_ranking(eps[2:3], scores[2:3])
    assert math.isnan(none.roc_auc) and math.isnan(none.pr_auc) and none.tasks == ()
    assert none.reason == "no task has cases of both classes"
    assert none.as_dict()["skipped"] == {"b": "no positive cases"}


def test_operating_point_allows_at_most_ten_percent_of_success_episodes_to_ask():
    # 10 success episodes whose max scores are 0.1 .. 1.0: one may ask, so the threshold is the
    # second largest max (0.9): only the 1.0 episode is above it
    succ = [episode(f"s{i}", [0, 0], 0) for i in range(10)]
    succ_scores = [np.array([0.0, (i + 1) / 10]) for i in range(10)]
    fail = [episode("f0", [0, 1, 1], 1), episode("f1", [0, 1], 1), episode("f2", [1], 1)]
    fail_scores = [np.array([0.95, 0.99, 0.5]), np.array([0.2, 0.85]), np.array([2.0])]
    op = operating_point(succ + fail, succ_scores + fail_scores)
    assert op.threshold == pytest.approx(0.9)
    assert op.success_ask_rate == pytest.approx(0.1)
    # help steps 0.99, 0.5, 0.85, 2.0: two above 0.9; failures f0 and f2 ask at least once
    assert op.help_step_recall == pytest.approx(0.5)
    assert op.failure_recall == pytest.approx(2 / 3)
    # no-help steps: 20 of the success episodes (one above: 1.0) and f0's 0.95, f1's 0.2
    assert op.false_ask_rate == pytest.approx(2 / 22)
    assert (op.n_success, op.n_failure, op.n_help_steps, op.n_no_help_steps) == (10, 3, 4, 22)
    # a lower threshold would let two success episodes ask; at 5 % none may, so t = the max (1.0)
    assert operating_point(succ + fail, succ_scores + fail_scores, 0.05).threshold == 1.0


def test_asking_always_has_no_recall_at_the_matched_operating_point():
    eps = [episode("s", [0, 0], 0), episode("f", [1, 1], 1)]
    op = operating_point(eps, [np.ones(2), np.ones(2)])
    assert op.threshold == 1.0 and op.help_step_recall == 0.0 and op.failure_recall == 0.0
    free = operating_point(eps[1:], [np.ones(2)])
    assert free.threshold == -math.inf and free.help_step_recall == 1.0 and "no success" in free.reason


def test_detection_lead_counts_steps_to_the_first_help_label_and_to_the_end():
    eps = [
        episode("early", [0, 0, 0, 1, 1, 1], 1),  # flagged at 1, help from 3: lead 2, to end 4
        episode("late", [0, 1, 1, 1], 1),  # flagged at 3, help from 1: lead -2, to end 0
        episode("missed", [0, 1], 1),  # never flagged
        episode("nolabel", [-1, -1, -1], 1),  # flagged at 0, no help label: to end 2 only
        episode("success", [0, 0], 0),  # not a failure: ignored
    ]
    flags = [np.array([0, 1, 0, 1, 1, 0], bool), np.array([0, 0, 0, 1], bool), np.zeros(2, bool),
             np.array([1, 0, 0], bool), np.ones(2, bool)]
    d = detection_lead(eps, flags)
    assert (d.n_failure, d.n_detected, d.n_with_help) == (4, 3, 2)
    assert d.mean_lead_to_help == 0.0 and d.median_lead_to_help == 0.0
    assert d.mean_lead_to_end == pytest.approx(2.0) and d.median_lead_to_end == 2.0
    assert [r["lead_to_help"] for r in d.episodes] == [2, -2, None]
    assert [r["lead_to_end"] for r in d.episodes] == [4, 0, 2]
    none = detection_lead(eps[2:3], flags[2:3])
    assert math.isnan(none.mean_lead_to_end) and none.reason == "no failed episode is flagged"


def test_metric_inputs_are_checked():
    eps = [episode("e", [0, 1], 1)]
    with pytest.raises(InsightError, match="one array per episode"):
        ranking(eps, [])
    with pytest.raises(InsightError, match=r"scores\[0\]"):
        ranking(eps, [np.zeros(3)])
    with pytest.raises(InsightError, match="NaN"):
        ranking(eps, [np.array([0.0, np.nan])])
    with pytest.raises(InsightError, match="bool"):
        detection_lead(eps, [np.array([0.0, 1.0])])
    with pytest.raises(InsightError, match="max_success_ask"):
        operating_point(eps, [np.zeros(2)], 1.0)
    with pytest.raises(InsightError, match="level"):
        ranking(eps, [np.zeros(2)], level="fold")
