"""Conformal baselines: scores, order-statistic rules, and coverage on exchangeable FIXTURES."""

from __future__ import annotations

import math

import numpy as np
import pytest

from insight_core.errors import InsightError
from insight_core.research.conformal import (
    ConformalConfig,
    calibrate,
    false_ask_threshold,
    missed_help_threshold,
    step_score,
    step_scores,
)
from insight_core.research.synthetic import synthetic_features


def test_step_scores_match_their_definitions():
    x = np.zeros((10, 4), np.float32)
    x[:, 2] = np.arange(10)  # entropies 0..9
    x[:, 3] = -np.linspace(0.1, 1.0, 10)
    assert step_score(x, "entropy") == pytest.approx(8.1)  # numpy's linear 90th percentile
    assert step_score(x, "perplexity") == pytest.approx(math.exp(0.55), rel=1e-6)
    with pytest.raises(InsightError, match="score"):
        step_score(x, "variance")


@pytest.mark.parametrize(
    "n, beta, k_valid, k_release",
    [
        (50, 0.2, 10, 11),  # (n+1) beta = 10.2
        (19, 0.1, 2, 2),  # (n+1) beta = 2 exactly: both rules agree
        (3, 0.2, 0, 1),  # floor 0: the valid rule always asks
    ],
)
def test_rules_pick_the_documented_order_statistic(n, beta, k_valid, k_release):
    scores = np.arange(1.0, n + 1)[::-1].copy()  # k-th smallest is k
    assert missed_help_threshold(scores, beta, "valid") == (k_valid if k_valid else -math.inf)
    assert missed_help_threshold(scores, beta, "release") == k_release


def test_false_ask_rule_and_never_ask_past_n():
    assert false_ask_threshold(np.arange(1.0, 20.0), 0.1) == 18  # ceil(20 * 0.9)
    assert false_ask_threshold(np.arange(1.0, 6.0), 0.1) == math.inf  # ceil(6 * 0.9) = 6 > 5
    with pytest.raises(InsightError, match="help_scores"):
        missed_help_threshold(np.array([]), 0.2)


@pytest.mark.parametrize("n, beta", [(50, 0.2), (40, 0.1), (19, 0.1), (99, 0.05)])
def test_valid_rule_coverage_exact(n, beta):
    """Exchangeable FIXTURE with a known law (Exp(1)): P(miss | tau) = 1 - exp(-tau) exactly."""
    rng = np.random.default_rng(0)
    reps = 20000
    cal = rng.exponential(size=(reps, n))
    miss = {}
    for rule in ("valid", "release"):
        taus = np.array([missed_help_threshold(c, beta, rule) for c in cal])
        p = np.where(np.isneginf(taus), 0.0, 1.0 - np.exp(-np.maximum(taus, 0)))
        miss[rule] = (p.mean(), p.std() / math.sqrt(reps))
    mean, se = miss["valid"]
    assert mean - 3 * se <= beta  # at most beta on average (3 standard errors of Monte Carlo)
    assert mean == pytest.approx(math.floor((n + 1) * beta) / (n + 1), abs=4 * se)
    mean_r, se_r = miss["release"]
    assert mean_r + 3 * se_r >= beta  # the release's rule sits at or above beta
    assert mean_r == pytest.approx(math.ceil((n + 1) * beta) / (n + 1), abs=4 * se_r)


def test_cp_s_valid_rule_on_synthetic_steps():
    """CP-S through `calibrate` on an exchangeable FIXTURE of i.i.d. synthetic steps.

    Each repetition calibrates on fresh episodes (help and no-help steps) and counts how many
    fresh help steps it misses; averaged over repetitions the valid rule misses <= beta and the
    release's rule misses >= beta (within 3 Monte Carlo standard errors).
    """
    rng = np.random.default_rng(7)
    beta, reps = 0.2, 150

    def steps(n, badness):
        return [synthetic_features(rng, int(rng.integers(8, 24)), badness) for _ in range(n)]

    rates = {"valid": [], "release": []}
    for _ in range(reps):
        episodes = []
        for _ in range(6):  # 6 calibration episodes x 8 help + 4 no-help steps
            feats = steps(8, 1.0) + steps(4, 0.0)
            episodes.append((feats, np.array([1] * 8 + [0] * 4), 1))
        test_scores = step_scores(steps(60, 1.0), "entropy")
        for rule in rates:
            trig = calibrate(ConformalConfig(level="step", score="entropy", beta=beta, rule=rule), episodes)
            assert trig.n_calibration == 48
            rates[rule].append(1.0 - trig.decide(test_scores).mean())
    for rule, sign in (("valid", 1), ("release", -1)):
        r = np.array(rates[rule])
        se = r.std() / math.sqrt(reps)
        assert sign * (r.mean() - beta) <= 3 * se, (rule, r.mean(), se)
    assert np.mean(rates["release"]) > np.mean(rates["valid"])


def test_cp_w_calibrates_on_failed_episodes_max():
    eps = []
    for i, outcome in enumerate((1, 1, 1, 0, -1)):
        feats = [np.tile([0.1, 0.5, float(i + j), -0.1], (4, 1)).astype(np.float32) for j in range(3)]
        eps.append((feats, np.array([-1, -1, -1]), outcome))
    trig = calibrate(ConformalConfig(level="episode", score="entropy", beta=0.5, rule="valid"), eps)
    assert trig.n_calibration == 3  # the success and the unknown outcome are not help cases
    assert trig.tau == pytest.approx(3.0)  # floor(4 * 0.5) = 2nd smallest of maxima {2, 3, 4}
    safe = calibrate(ConformalConfig(level="episode", control="false_ask", alpha=0.5), eps)
    assert safe.n_calibration == 1
    with pytest.raises(InsightError, match="help case"):
        calibrate(ConformalConfig(level="step"), eps)  # no step labels at all
