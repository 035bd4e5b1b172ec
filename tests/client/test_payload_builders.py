"""Robot-side payload builders against the core's feature extraction (the oracle), to 1e-5:
numpy and torch logits -> top-K payloads, and the official release's openpi output -> features.
The numpy builder runs the core's routine (insight_core.logit_stats) in float32."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
import torch

from insight_client.logits import top_k_payload
from insight_client.logits_torch import top_k_payload_torch
from insight_client.openpi.contract import features_from_openpi, openpi_request
from insight_core.contract import DEFAULT_CONTRACT
from insight_core.errors import InsightError
from insight_core.features import features_from_logits, features_from_topk

ATOL = 1e-5


def _logits(t: int, v: int, seed: int, scale: float = 3.0, masked: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    z = (rng.standard_normal((t, v)) * scale).astype(np.float32)
    z[np.arange(t), rng.integers(0, v, t)] += 4 * scale  # a clear winner per token, as in decoding
    if masked:
        z[:, rng.choice(v, masked, replace=False)] = -np.inf
    return z


def _payload_features(p, contract=DEFAULT_CONTRACT) -> np.ndarray:
    return features_from_topk(p.logits, contract, p.log_normalizer, p.entropy, p.chosen_logit).values


CASES = [  # (T, V, scale, masked ids, sampled decoding)
    (12, 1000, 3.0, 0, False),  # moderate logits, greedy
    (9, 4096, 10.0, 100, True),  # peaked, masked ids, sampled tokens
    (8, 30, 1.0, 0, False),  # V == K: the top-K is the whole vocabulary
    (7, 257_152, 3.0, 128, False),  # pi0-FAST's PaliGemma vocabulary
]


@pytest.mark.parametrize("t, v, scale, masked, sampled", CASES)
def test_builders_match_core_features(t, v, scale, masked, sampled):
    z = _logits(t, v, seed=t * v, scale=scale, masked=masked)
    chosen = None
    if sampled:
        finite = np.isfinite(z[0])
        chosen = np.random.default_rng(1).choice(np.flatnonzero(finite), t).astype(np.int64)
    want = features_from_logits(z, DEFAULT_CONTRACT, chosen).values
    p_np = top_k_payload(z, chosen)
    p_t = top_k_payload_torch(torch.from_numpy(z), None if chosen is None else torch.from_numpy(chosen))
    for p in (p_np, p_t):
        assert p.logits.shape == (t, 30) and p.logits.dtype == np.float32
        assert (p.chosen_logit is not None) == sampled
        np.testing.assert_allclose(_payload_features(p), want, atol=ATOL, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_torch_half_precision_matches_core(dtype):
    """The torch builder at low precision against the core's numpy statistics of the same values."""
    rng = np.random.default_rng(5)
    z = torch.tensor(rng.normal(0, 4, (12, 3000)), dtype=dtype)
    chosen = torch.tensor(rng.integers(0, 3000, 12)) % 2000
    z[:, 2000:] = float("-inf")  # masked ids survive low precision too
    want = features_from_logits(z.float().numpy(), DEFAULT_CONTRACT, chosen.numpy()).values
    got = _payload_features(top_k_payload_torch(z, chosen))
    np.testing.assert_allclose(got, want, atol=ATOL, rtol=1e-5)


@pytest.mark.parametrize("bad, message", [
    (np.nan, "no NaN values"), (np.inf, "no +inf values"), (-np.inf, "at least one finite logit")])
def test_builders_refuse_bad_logits(bad, message):
    z = _logits(4, 64, seed=0)
    if bad == -np.inf:
        z[2, :] = bad
    else:
        z[2, 5] = bad
    for build in (top_k_payload, lambda a: top_k_payload_torch(torch.from_numpy(a))):
        with pytest.raises(InsightError, match=re.escape(f"logits: expected {message}") + ".*token 2"):
            build(z)


def test_builders_refuse_masked_chosen_token_and_small_vocab():
    z = _logits(4, 64, seed=1, masked=0)
    z[:, 7] = -np.inf
    ids = np.array([7, 0, 1, 2])
    with pytest.raises(InsightError, match="chosen: expected tokens with a finite logit"):
        top_k_payload(z, ids)
    with pytest.raises(InsightError, match="chosen: expected tokens with a finite logit"):
        top_k_payload_torch(torch.from_numpy(z), torch.from_numpy(ids))
    with pytest.raises(InsightError, match="vocabulary of at least top_k = 30"):
        top_k_payload(z[:, :20])


def _openpi_output(z: np.ndarray) -> dict:
    """What the release's openpi fork returns for a step: untrimmed per-token arrays."""
    untrimmed = dataclasses.replace(DEFAULT_CONTRACT, head_trim=0, tail_trim=0)
    f = features_from_logits(z, untrimmed).values
    return {"actions": np.zeros((10, 7)), "au": f[:, 0], "eu": f[:, 1], "entropy": f[:, 2],
            "perplexity": f[:, 3][None]}  # a batch of one is accepted too


def test_openpi_contract_to_features():
    z = _logits(20, 500, seed=7)
    out = _openpi_output(z)
    np.testing.assert_allclose(features_from_openpi(out), features_from_logits(z, DEFAULT_CONTRACT).values,
                               atol=ATOL, rtol=0)
    req = openpi_request(out, "r", "e", 3, decode_failed=True)
    assert req.decode_failed and req.WhichOneof("payload") == "features"
    assert list(req.features.values.shape) == [15, 4]  # 20 - 3 - 2


@pytest.mark.parametrize("edit, message", [
    (lambda o: o.pop("eu"), "eu: expected the openpi output keys"),
    (lambda o: o.update(perplexity=np.exp(-o["perplexity"])), "perplexity: expected log-probabilities"),
    (lambda o: o.update(au=o["au"][:-1]), "eu: expected 19 tokens \\(as many as .au.\\), got 20"),
    (lambda o: o.update(au=o["au"][:5], eu=o["eu"][:5], entropy=o["entropy"][:5],
                        perplexity=o["perplexity"][:, :5]), "tokens: expected more than"),
])
def test_openpi_contract_refuses(edit, message):
    out = _openpi_output(_logits(20, 100, seed=8))
    edit(out)
    with pytest.raises(InsightError, match=message):
        features_from_openpi(out)
