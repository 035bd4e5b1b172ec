"""InsightLogitsProcessor inside a real transformers `generate()` on a tiny randomly initialised
GPT-2 built from a config (no downloads): its payloads equal the core's features of the model's
own logits (`output_logits=True`) to 1e-5, greedy and sampled, and a real sidecar scores them."""

from __future__ import annotations

import uuid

import numpy as np
import pytest
import torch

from insight_client.grpc_client import HelpClient
from insight_client.hf import InsightLogitsProcessor
from insight_client.payload import features_request
from insight_core.contract import DEFAULT_CONTRACT
from insight_core.errors import InsightError
from insight_core.features import features_from_logits, features_from_topk

transformers = pytest.importorskip("transformers")

NEW_TOKENS = 12


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    config = transformers.GPT2Config(n_layer=1, n_head=2, n_embd=32, vocab_size=300, n_positions=64,
                                     bos_token_id=0, eos_token_id=None, pad_token_id=0)
    return transformers.GPT2LMHeadModel(config).eval()


def _generate(model, collector, **kw):
    """No EOS (so no min-length processor masks the scores our processor sees): always N tokens."""
    prompt = torch.tensor([[5, 17, 42, 8], [3, 3, 250, 1]])
    with torch.no_grad():
        return model.generate(prompt, attention_mask=torch.ones_like(prompt), max_new_tokens=NEW_TOKENS,
                              logits_processor=[collector],
                              return_dict_in_generate=True, output_logits=True, **kw)


def _features(p):
    return features_from_topk(p.logits, DEFAULT_CONTRACT, p.log_normalizer, p.entropy, p.chosen_logit).values


@pytest.mark.parametrize("sampled", [False, True])
def test_payloads_match_core_features(model, sampled):
    collector = InsightLogitsProcessor(sampled=sampled)
    kw = {"do_sample": True, "top_k": 0, "temperature": 1.3} if sampled else {"do_sample": False}
    torch.manual_seed(1)
    out = _generate(model, collector, **kw)
    assert collector.n_tokens == NEW_TOKENS
    logits = torch.stack(out.logits, dim=1)  # (B, N, V): the model's raw logits per step
    generated = out.sequences[:, -NEW_TOKENS:]
    payloads = collector.payloads(out.sequences)
    for row, p in enumerate(payloads):
        assert p.n_tokens == NEW_TOKENS and (p.chosen_logit is not None) == sampled
        chosen = generated[row].numpy() if sampled else None
        want = features_from_logits(logits[row].numpy(), DEFAULT_CONTRACT, chosen).values
        np.testing.assert_allclose(_features(p), want, atol=1e-5, rtol=0)
    if sampled:  # sampled at T = 1.3 with no top-k: some draws are not the argmax
        assert any((p.chosen_logit < p.logits[:, 0]).any() for p in payloads)


def test_payloads_stop_at_eos_and_check_sequences(model):
    collector = InsightLogitsProcessor()
    out = _generate(model, collector, do_sample=False)
    generated = out.sequences[:, -NEW_TOKENS:].numpy()
    eos = int(generated[0, 6])
    cut = collector.payloads(out.sequences, eos_token_id=[eos])
    assert cut[0].n_tokens == int(np.flatnonzero(generated[0] == eos)[0]) + 1
    with pytest.raises(InsightError, match="sequences: expected shape"):
        collector.payloads(out.sequences[:, :-1])


def test_sidecar_scores_the_collected_step(model, sidecar):
    collector = InsightLogitsProcessor()
    out = _generate(model, collector, do_sample=False)
    p = collector.payloads(out.sequences)[0]
    exact = features_from_logits(torch.stack(out.logits, 1)[0].numpy(), DEFAULT_CONTRACT).values
    ep = uuid.uuid4().hex
    with HelpClient(sidecar[0].grpc_address, deadline_s=5.0) as c:
        d_payload = c.decide(p.request("hf", ep, 0))
        d_features = c.decide(features_request(exact, "hf", ep, 1))
    assert d_payload.scored and d_features.scored
    assert d_payload.probability == pytest.approx(d_features.probability, abs=1e-5)
