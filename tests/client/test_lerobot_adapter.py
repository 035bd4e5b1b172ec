"""Pi0FastCapture. lerobot is not installed here (it pins torch < 2.11 and is about 8 GB), so the
hook is tested on a STAND-IN that copies only the attribute path and the decoding-loop shape of
LeRobot's PI0FastPolicy (lm_head called once per step on the last position, greedy, a fixed number
of steps); the real-lerobot test below runs only where lerobot is installed."""

from __future__ import annotations

import inspect
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from insight_client.lerobot_adapter import LM_HEAD_PATH, Pi0FastCapture
from insight_core.contract import DEFAULT_CONTRACT
from insight_core.errors import InsightError
from insight_core.features import features_from_logits, features_from_topk

VOCAB, WIDTH, STEPS, EOS = 512, 16, 14, 1


class StandInPi0Fast(nn.Module):
    """Not LeRobot: `policy.model.paligemma_with_expert.paligemma.lm_head` and a greedy loop."""

    def __init__(self, temperature: float = 0.0):
        super().__init__()
        torch.manual_seed(0)
        paligemma = nn.Module()
        paligemma.lm_head = nn.Linear(WIDTH, VOCAB)
        self.eos_state = torch.zeros(WIDTH)
        self.eos_state[0] = 3.0  # outside tanh's range: only this state decodes to EOS
        with torch.no_grad():
            paligemma.lm_head.weight[EOS] = 20 * self.eos_state / 3
            paligemma.lm_head.bias[EOS] = -30.0  # EOS logit < -10 for any tanh state, 30 for eos_state
        expert = nn.Module()
        expert.paligemma = paligemma
        self.model = nn.Module()
        self.model.paligemma_with_expert = expert
        self.embed = nn.Embedding(VOCAB, WIDTH)
        self.config = SimpleNamespace(temperature=temperature)
        self.seen: list[torch.Tensor] = []  # the oracle: logits of each step

    @torch.no_grad()
    def predict_action_chunk(self, batch: torch.Tensor) -> torch.Tensor:
        lm_head = self.model.paligemma_with_expert.paligemma.lm_head
        h = batch  # (B, WIDTH)
        tokens = []
        for t in range(STEPS):
            if t == 8:  # row 0 ends at step 8; row 1 never does
                h = torch.cat([self.eos_state[None], h[1:]])
            logits = lm_head(h[:, None, :])  # (B, 1, V)
            self.seen.append(logits[:, -1].clone())
            nxt = logits[:, -1].argmax(-1)
            tokens.append(nxt)
            h = torch.tanh(h + self.embed(nxt))
        return torch.stack(tokens, 1)


def test_capture_matches_core_features_and_cuts_at_eos():
    policy = StandInPi0Fast()
    batch = torch.randn(2, WIDTH)
    with Pi0FastCapture(policy) as cap:
        policy.predict_action_chunk(batch)
    payloads = cap.payloads()
    logits = torch.stack(policy.seen, 1).numpy()  # (B, N, V)
    assert [p.n_tokens for p in payloads] == [9, STEPS]
    for row, p in enumerate(payloads):
        want = features_from_logits(logits[row, : p.n_tokens], DEFAULT_CONTRACT).values
        got = features_from_topk(p.logits, DEFAULT_CONTRACT, p.log_normalizer, p.entropy).values
        np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
    policy.predict_action_chunk(batch)  # outside the capture: the hook is gone
    assert cap.n_tokens == STEPS


def test_capture_refuses_sampling_and_other_structures():
    with pytest.raises(InsightError, match="config.temperature: expected 0"):
        Pi0FastCapture(StandInPi0Fast(temperature=0.7))
    with pytest.raises(InsightError, match="model.paligemma_with_expert"):
        Pi0FastCapture(SimpleNamespace(model=nn.Linear(2, 2)))


def test_real_lerobot_structure():
    """Runs only with lerobot installed: its pi0-FAST decoding loop still uses this LM head."""
    modeling = pytest.importorskip("lerobot.policies.pi0_fast.modeling_pi0_fast")
    src = inspect.getsource(modeling.PI0FastPytorch)
    assert "self.paligemma_with_expert.paligemma.lm_head" in src
    assert "lm_head(" in inspect.getsource(modeling.PI0FastPytorch.sample_actions_fast_kv_cache)
    assert LM_HEAD_PATH.startswith("model.") and "self.model = PI0FastPytorch" in inspect.getsource(
        modeling.PI0FastPolicy)
