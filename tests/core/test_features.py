"""Feature extraction against an independent scipy reference, properties, and domain errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.special import digamma, softmax

from insight_core.contract import DEFAULT_CONTRACT, FeatureContract
from insight_core.errors import InsightError
from insight_core.features import (
    features_from_logits,
    features_from_topk,
    stats_from_topk,
    token_stats,
    validate_features,
)
from insight_core.logit_stats import logit_stats

K = DEFAULT_CONTRACT.top_k


def reference(logits: np.ndarray, chosen: np.ndarray, contract: FeatureContract) -> np.ndarray:
    """Independent reference, token by token, straight from the formulas of REFERENCE.md."""
    z = logits.astype(np.float64)
    rows = []
    for t in range(contract.head_trim, z.shape[0] - contract.tail_trim):
        p = softmax(z[t])
        nz = p > 0
        entropy = -np.sum(p[nz] * np.log(p[nz]))
        logp = np.log(p[chosen[t]])
        top = np.sort(z[t])[::-1][: contract.top_k]
        alpha = np.maximum(top, 0) + contract.evidence_floor
        a0 = alpha.sum()
        au = -np.sum(alpha / a0 * (digamma(alpha + 1) - digamma(a0 + 1)))
        eu = contract.top_k / np.sum(alpha + 1)
        rows.append([au, eu, entropy, logp])
    return np.array(rows)


def _cases(rng: np.random.Generator) -> dict[str, np.ndarray]:
    v = 500
    one_hot = np.zeros((9, v))
    one_hot[np.arange(9), rng.integers(0, v, 9)] = 40.0
    return {
        # logits of a typical decoder
        "random": rng.normal(0, 3, (9, v)),
        # every logit negative: ReLU evidence is all floor (LogTokU without it gives NaN)
        "all_negative": -np.abs(rng.normal(5, 2, (9, v))) - 1.0,
        # near-deterministic distribution
        "one_hot_like": one_hot,
        # uniform distribution: entropy log V
        "uniform": np.zeros((9, v)),
        # large positive logits (tests the log-sum-exp shift)
        "large": rng.normal(80, 10, (9, v)),
    }


@pytest.mark.parametrize("case", ["random", "all_negative", "one_hot_like", "uniform", "large"])
@pytest.mark.parametrize("sampled", [False, True])
def test_full_logits_match_scipy_reference(case: str, sampled: bool) -> None:
    rng = np.random.default_rng(0)
    z = _cases(rng)[case]
    chosen = rng.integers(0, z.shape[1], z.shape[0]) if sampled else np.argmax(z, axis=1)
    got = features_from_logits(z, DEFAULT_CONTRACT, chosen if sampled else None)
    assert not got.approximate
    assert got.values.shape == (z.shape[0] - 5, 4)
    np.testing.assert_allclose(got.values, reference(z, chosen, DEFAULT_CONTRACT), atol=1e-5, rtol=1e-5)


def test_uniform_entropy_is_log_v() -> None:
    got = features_from_logits(np.zeros((6, 1000)), DEFAULT_CONTRACT).values
    np.testing.assert_allclose(got[:, 2], np.log(1000), atol=1e-5)


@pytest.mark.parametrize("case", ["random", "all_negative", "one_hot_like", "large"])
def test_topk_with_normaliser_equals_full_logits(case: str) -> None:
    rng = np.random.default_rng(1)
    z = _cases(rng)[case]
    chosen = rng.integers(0, z.shape[1], z.shape[0])
    s = token_stats(z, chosen, top_k=40)  # a payload may carry more than the contract's K
    full = features_from_logits(z, DEFAULT_CONTRACT, chosen)
    via_topk = features_from_topk(s.top_k, DEFAULT_CONTRACT, s.log_normalizer, s.entropy, s.chosen_logit)
    assert not via_topk.approximate
    np.testing.assert_allclose(via_topk.values, full.values, atol=1e-6)


def test_topk_alone_is_approximate_and_close_when_mass_is_in_top_k() -> None:
    rng = np.random.default_rng(2)
    z = rng.normal(0, 1, (8, 2000))
    z[:, :5] += 25.0  # almost all probability mass in 5 tokens
    exact = features_from_logits(z, DEFAULT_CONTRACT)
    approx = features_from_topk(token_stats(z, top_k=K).top_k, DEFAULT_CONTRACT)
    assert approx.approximate
    np.testing.assert_allclose(approx.values[:, :2], exact.values[:, :2], atol=1e-6)  # AU, EU exact
    np.testing.assert_allclose(approx.values[:, 2:], exact.values[:, 2:], atol=1e-3)


def test_entropy_over_top_k_contract() -> None:
    rng = np.random.default_rng(3)
    z = rng.normal(0, 3, (7, 300))
    contract = DEFAULT_CONTRACT.replace(entropy_vocab="top_k")
    got = features_from_logits(z, contract).values
    top = -np.sort(-z, axis=1)[3:-2, :K]
    p = softmax(top, axis=1)
    np.testing.assert_allclose(got[:, 2], -(p * np.log(p)).sum(axis=1), atol=1e-5)


def test_masked_logits_are_handled() -> None:
    rng = np.random.default_rng(4)
    z = rng.normal(0, 2, (8, 400))
    z[:, 100:] = -np.inf  # a constrained decoder masks most of the vocabulary
    got = features_from_logits(z, DEFAULT_CONTRACT)
    assert np.isfinite(got.values).all()
    finite = z[:, :100]
    np.testing.assert_allclose(
        got.values[:, 2:], reference(finite, finite.argmax(1), DEFAULT_CONTRACT)[:, 2:], atol=1e-5
    )
    # Fewer than K finite logits: the -inf top-K entries get the evidence floor only.
    z2 = np.full((6, 50), -np.inf)
    z2[:, :3] = [2.0, 1.0, 0.5]
    assert np.isfinite(features_from_logits(z2, DEFAULT_CONTRACT).values).all()


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_logit_stats_equals_the_plain_formula_bit_for_bit(dtype: type) -> None:
    """The in-place routine behind token_stats and the numpy builder, against -sum(p * log p)."""
    rng = np.random.default_rng(8)
    z = rng.normal(0, 4, (16, 3000)).astype(dtype)
    z[np.arange(16), rng.integers(0, 3000, 16)] += 60.0  # peaked: probabilities that underflow
    z[:, 2500:] = -np.inf
    z[3, 1:] = -np.inf  # one finite logit
    zmax = z.max(axis=1)
    lse = zmax + np.log(np.exp(z - zmax[:, None]).sum(axis=1))
    logp = z - lse[:, None]
    p = np.exp(logp)
    entropy = np.maximum(-np.where(p > 0, p * np.where(np.isfinite(logp), logp, 0.0), 0.0).sum(axis=1), 0.0)
    top, got_lse, got_entropy = logit_stats(z, zmax, K)
    for got, want in ((top, -np.sort(-z, axis=1)[:, :K]), (got_lse, lse), (got_entropy, entropy)):
        assert got.dtype == dtype and got.tobytes() == want.tobytes()


def test_half_precision_numpy_input() -> None:
    z = np.random.default_rng(6).normal(0, 4, (8, 500)).astype(np.float16)
    got = features_from_logits(z, DEFAULT_CONTRACT).values
    np.testing.assert_allclose(got, reference(z.astype(np.float64), z.argmax(1), DEFAULT_CONTRACT), atol=1e-5)


logit_rows = arrays(
    np.float64,
    st.tuples(st.integers(6, 10), st.integers(K, 80)),
    elements=st.floats(-60, 60, allow_nan=False, allow_infinity=False),
)


@settings(max_examples=60, deadline=None)
@given(z=logit_rows)
def test_feature_ranges(z: np.ndarray) -> None:
    f = features_from_logits(z, DEFAULT_CONTRACT).values.astype(np.float64)
    au, eu, ent, logp = f.T
    assert (ent >= 0).all() and (ent <= np.log(z.shape[1]) + 1e-5).all()
    assert (eu > 0).all() and (eu <= 1).all()
    assert (au >= -1e-7).all()
    assert (logp <= 0).all()


BAD_INPUTS = [
    # (description, callable, field named in the message)
    ("NaN logit", lambda: features_from_logits(np.full((8, 40), np.nan), DEFAULT_CONTRACT), "logits"),
    ("+inf logit", lambda: features_from_logits(np.full((8, 40), np.inf), DEFAULT_CONTRACT), "logits"),
    ("rank 1 logits", lambda: features_from_logits(np.zeros(40), DEFAULT_CONTRACT), "logits"),
    ("rank 3 logits", lambda: features_from_logits(np.zeros((1, 8, 40)), DEFAULT_CONTRACT), "logits"),
    ("vocabulary below K", lambda: features_from_logits(np.zeros((8, 10)), DEFAULT_CONTRACT), "logits"),
    ("all masked", lambda: features_from_logits(np.full((8, 40), -np.inf), DEFAULT_CONTRACT), "logits"),
    ("K below contract", lambda: features_from_topk(-np.sort(-np.zeros((8, 5))), DEFAULT_CONTRACT), "top_k"),
    ("no tokens after trim", lambda: features_from_logits(np.zeros((5, 40)), DEFAULT_CONTRACT), "tokens"),
    ("too many tokens", lambda: features_from_logits(np.zeros((262, 40)), DEFAULT_CONTRACT), "tokens"),
    ("not descending", lambda: stats_from_topk(np.arange(30.0)[None].repeat(8, 0)), "top_k_logits"),
    ("chosen out of range", lambda: token_stats(np.zeros((8, 40)), np.full(8, 40)), "chosen"),
    (
        "chosen masked",
        lambda: token_stats(np.r_[np.zeros(39), -np.inf][None].repeat(8, 0), np.full(8, 39)),
        "chosen",
    ),
    (
        "normaliser below max",
        lambda: stats_from_topk(np.zeros((8, 30)), np.full(8, -1.0), np.ones(8)),
        "log_normalizer",
    ),
    ("normaliser without entropy", lambda: stats_from_topk(np.zeros((8, 30)), np.ones(8)), "log_normalizer"),
    ("entropy wrong length", lambda: stats_from_topk(np.zeros((8, 30)), np.ones(8), np.ones(7)), "entropy"),
    ("string dtype", lambda: features_from_logits(np.array([["a"] * 40] * 8), DEFAULT_CONTRACT), "logits"),
    ("features wrong width", lambda: validate_features(np.zeros((4, 3)), DEFAULT_CONTRACT), "features"),
    ("features NaN", lambda: validate_features(np.full((4, 4), np.nan), DEFAULT_CONTRACT), "features"),
    ("features empty", lambda: validate_features(np.zeros((0, 4)), DEFAULT_CONTRACT), "features"),
    (
        "features EU out of range",
        lambda: validate_features(np.array([[0.1, 2.0, 1.0, -1.0]]), DEFAULT_CONTRACT),
        "(eu)",
    ),
    (
        "features logp positive",
        lambda: validate_features(np.array([[0.1, 0.5, 1.0, 3.0]]), DEFAULT_CONTRACT),
        "(logp)",
    ),
]


@pytest.mark.parametrize(("what", "call", "field"), BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
def test_bad_input_raises_domain_error(what: str, call, field: str) -> None:
    with pytest.raises(InsightError) as err:
        call()
    message = str(err.value)
    assert field in message and "expected" in message and "got" in message, message


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("head_trim", -1),
        ("top_k", 0),
        ("evidence_floor", 0.0),
        ("max_tokens", 0),
        ("entropy_vocab", "v"),
        ("feature_names", ("eu", "au", "entropy", "logp")),
    ],
)
def test_contract_validation(field: str, value: object) -> None:
    with pytest.raises(InsightError, match=field):
        FeatureContract(**{field: value})


def test_contract_mismatch_names_field() -> None:
    with pytest.raises(InsightError, match=r"contract\.top_k.*30 \(model\).*5 \(payload\)"):
        DEFAULT_CONTRACT.check_matches(DEFAULT_CONTRACT.replace(top_k=5), "model", "payload")
