"""`features_from_topk_many`: many steps' features in one pass, each bit for bit what
`features_from_topk` gives it alone; a refused step gets its own error, the others their features."""

from __future__ import annotations

import numpy as np
import pytest

from insight_core.contract import DEFAULT_CONTRACT, FeatureContract
from insight_core.errors import InsightError
from insight_core.features import features_from_topk, features_from_topk_many
from insight_core.logit_stats import logit_stats

TOP_K_CONTRACT = FeatureContract(entropy_vocab="top_k")


def payload(rng: np.random.Generator, t: int, k: int = 30, exact: bool = True, chosen: bool = False,
            dtype: type = np.float32, kind: str = "random"):
    """A top-K payload of `t` tokens (K = `k`) from full logits over 300 ids."""
    z = {"random": lambda: rng.normal(0, 3, (t, 300)),
         "all_negative": lambda: -np.abs(rng.normal(5, 2, (t, 300))) - 1.0,
         "peaked": lambda: rng.normal(0, 1, (t, 300)) + 40.0 * (np.arange(300) == 7)}[kind]()
    top, lse, ent = logit_stats(z, z.max(axis=1), k)
    chosen_logit = top[:, rng.integers(0, k)] if chosen else None
    cast = (lambda a: None if a is None else a.astype(dtype))
    return (cast(top), cast(lse) if exact else None, cast(ent) if exact else None, cast(chosen_logit))


def alone(p, contract=DEFAULT_CONTRACT):
    try:
        return features_from_topk(p[0], contract, *p[1:])
    except InsightError as e:
        return e


def assert_same(many, payloads, contract=DEFAULT_CONTRACT):
    assert len(many) == len(payloads)
    for got, p in zip(many, payloads, strict=True):
        want = alone(p, contract)
        if isinstance(want, InsightError):
            assert isinstance(got, InsightError) and str(got) == str(want) and got.field == want.field
        else:
            assert not isinstance(got, InsightError), got
            assert got.values.dtype == want.values.dtype and np.array_equal(got.values, want.values)
            assert got.approximate == want.approximate


@pytest.mark.parametrize("contract", [DEFAULT_CONTRACT, TOP_K_CONTRACT], ids=["full", "top_k"])
def test_many_steps_equal_each_step_alone_bit_for_bit(contract):
    rng = np.random.default_rng(0)
    payloads = []
    for i in range(40):  # mixed lengths, forms, K, dtypes and distributions: several passes
        payloads.append(payload(rng, t=int(rng.integers(6, 90)), k=(30, 40)[i % 2], exact=i % 3 != 0,
                                chosen=i % 4 == 0, dtype=(np.float32, np.float64)[i % 5 == 0],
                                kind=("random", "all_negative", "peaked")[i % 3]))
    many = features_from_topk_many(payloads, contract)
    assert_same(many, payloads, contract)
    assert all(not isinstance(f, InsightError) for f in many)
    assert {f.approximate for f in many} == {True, False}


def bad(kind: str, rng: np.random.Generator):
    top, lse, ent, chosen = payload(rng, 20)
    if kind == "nan":
        top = top.copy()
        top[9, 3] = np.nan
    elif kind == "not_descending":
        top = top.copy()
        top[11, [4, 5]] = top[11, [5, 4]] + np.float32([0, 1])
    elif kind == "normaliser_below_max":
        lse = lse.copy()
        lse[6] = top[6, 0] - 1.0
    elif kind == "entropy_length":
        ent = ent[:-1]
    elif kind == "too_few_tokens":
        top, lse, ent, chosen = payload(rng, DEFAULT_CONTRACT.head_trim + DEFAULT_CONTRACT.tail_trim)
    elif kind == "too_many_tokens":
        top, lse, ent, chosen = payload(rng, DEFAULT_CONTRACT.max_tokens + 10)
    elif kind == "k_below_contract":
        top, lse, ent, chosen = payload(rng, 20, k=10)
    elif kind == "logit_out_of_range":
        top = top.copy()
        top[2, :] += 2e4
    return top, lse, ent, chosen


KINDS = ["nan", "not_descending", "normaliser_below_max", "entropy_length", "too_few_tokens",
         "too_many_tokens", "k_below_contract", "logit_out_of_range"]


@pytest.mark.parametrize("kind", KINDS)
def test_one_bad_step_is_refused_alone_and_the_others_are_answered(kind):
    rng = np.random.default_rng(1)
    good = [payload(rng, int(t)) for t in (12, 30, 64, 64, 17)]
    payloads = [*good[:2], bad(kind, rng), *good[2:]]
    many = features_from_topk_many(payloads, DEFAULT_CONTRACT)
    assert isinstance(many[2], InsightError), kind
    assert [isinstance(f, InsightError) for f in many] == [False, False, True, False, False, False]
    assert_same(many, payloads)  # the error is the one the step gets alone, token index and all


def test_no_steps_and_one_step():
    rng = np.random.default_rng(2)
    assert features_from_topk_many([], DEFAULT_CONTRACT) == []
    p = payload(rng, 30)
    assert_same(features_from_topk_many([p], DEFAULT_CONTRACT), [p])
