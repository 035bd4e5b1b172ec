"""The action-token policy: pi0-FAST's output shape, parsing, and features from its logits."""

from __future__ import annotations

import numpy as np
import pytest
import torch

NO_SIM = "the sim extra is not installed (pip install 'insight-sidecar[sim]')"

pytest.importorskip("tokenizers", reason=NO_SIM)

from insight_core.contract import DEFAULT_CONTRACT  # noqa: E402
from insight_core.features import features_from_topk  # noqa: E402
from insight_sim.agent import Agent  # noqa: E402
from insight_sim.fast import FastConfig, FastTokenizer  # noqa: E402
from insight_sim.policy_model import MIN_NEW_TOKENS, ActionTokenPolicy, PolicyConfig  # noqa: E402
from insight_sim.rollout import record_step  # noqa: E402

from .test_fast import smooth_chunks  # noqa: E402


@pytest.fixture(scope="module")
def agent() -> Agent:
    tok = FastTokenizer.train(smooth_chunks(300, 0), FastConfig(vocab_size=300))
    torch.manual_seed(0)
    model = ActionTokenPolicy(PolicyConfig(fast_vocab=tok.vocab_size, d_model=32, n_layers=1, d_ff=64,
                                           max_fast_tokens=12)).eval()
    return Agent(model, tok)


def test_a_target_sequence_parses_back_to_its_chunk(agent: Agent) -> None:
    c = agent.model.config
    chunk = smooth_chunks(1, 1)[0]
    ids = c.target(agent.tokenizer.encode(chunk))
    assert ids[:3] == list(c.prefix_ids) and ids[-2:] == [c.bar_id, c.eos_id]
    decoded = agent.parse(ids)
    assert not decoded.failed
    np.testing.assert_allclose(decoded.actions, agent.tokenizer.decode(ids[3:-2]).actions)


@pytest.mark.parametrize(
    "mangle",
    [
        lambda ids, c: ids[1:],  # prefix incomplete
        lambda ids, c: ids[:-1],  # no EOS (cut off at max_new_tokens)
        lambda ids, c: ids[:-2] + [c.eos_id],  # EOS without the BAR
        lambda ids, c: ids[:3] + [c.bar_id] + ids[3:],  # a special id among the action tokens
        lambda ids, c: ids[:4] + ids[-2:],  # well framed, too few FAST tokens
    ],
)
def test_malformed_generations_are_flagged_and_give_zeros(agent: Agent, mangle) -> None:
    c = agent.model.config
    ids = c.target(agent.tokenizer.encode(smooth_chunks(1, 2)[0]))
    decoded = agent.parse(mangle(ids, c))
    assert decoded.failed and not decoded.actions.any()


def test_generation_respects_the_frame_and_returns_full_vocabulary_logits(agent: Agent) -> None:
    c = agent.model.config
    out = agent.act(np.zeros(39, dtype=np.float32), 1)
    t = len(out.ids)
    assert out.logits.shape == (t, c.vocab_size)
    assert MIN_NEW_TOKENS <= t <= c.max_new_tokens
    assert c.bos_id not in out.ids
    assert c.eos_id not in out.ids[: MIN_NEW_TOKENS - 1]
    # Greedy: each id is its row's argmax.
    np.testing.assert_array_equal(out.logits.argmax(axis=1), out.ids)
    assert out.decode_failed or out.chunk.shape == (10, 4)


def test_recorded_step_replays_as_a_wire_payload(agent: Agent) -> None:
    out = agent.act(np.ones(39, dtype=np.float32), 0)
    step = record_step(0, out.ids, out.logits, 1, out.decode_failed, DEFAULT_CONTRACT)
    assert step.top_k_logits.shape == (len(out.ids), DEFAULT_CONTRACT.top_k)
    assert step.features.shape == (len(out.ids) - 5, 4)
    replay = features_from_topk(step.top_k_logits, DEFAULT_CONTRACT, step.log_normalizer, step.entropy,
                                step.chosen_logit)
    np.testing.assert_allclose(replay.values, step.features, rtol=1e-4, atol=1e-5)
    assert not replay.approximate


def test_forward_is_causal(agent: Agent) -> None:
    c = agent.model.config
    tokens = torch.tensor([[c.bos_id, *c.prefix_ids, 5, 6]])
    obs, task = torch.zeros(1, 39), torch.zeros(1, dtype=torch.long)
    full = agent.model(obs, task, tokens)
    changed = tokens.clone()
    changed[0, -1] = 7
    again = agent.model(obs, task, changed)
    torch.testing.assert_close(full[:, :-1], again[:, :-1])  # earlier positions cannot see the future
