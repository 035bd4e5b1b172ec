"""One policy step as a pi0-FAST server runs it: generate tokens greedily, parse, decode the chunk."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from insight_sim.fast import FastTokenizer
from insight_sim.policy_model import N_HEAD_TOKENS, ActionTokenPolicy


@dataclass(frozen=True)
class StepOutput:
    """What one policy step produced."""

    ids: list[int]  # generated token ids, prefix to EOS (T,)
    logits: np.ndarray  # (T, V) float32 full-vocabulary logits each id was chosen from
    chunk: np.ndarray  # (H, 4) float32 actions to execute (the first `execute_steps` when set); zeros when
    # decode_failed
    decode_failed: bool  # the generated text was not `prefix FAST... BAR EOS` or FAST decoding failed
    repaired: bool  # relaxed FAST decoding padded or cut the coefficients (`FastConfig.relaxed_decoding`)


class Agent:
    """A trained policy and its tokenizer."""

    def __init__(self, model: ActionTokenPolicy, tokenizer: FastTokenizer):
        self.model = model
        self.tokenizer = tokenizer

    def parse(self, ids: list[int]):
        """The chunk of a generated sequence (`Decoded`, failed when malformed)."""
        c = self.model.config
        fast = ids[N_HEAD_TOKENS:-2]
        well_formed = (
            len(ids) >= N_HEAD_TOKENS + 3
            and tuple(ids[:N_HEAD_TOKENS]) == c.prefix_ids
            and ids[-2:] == [c.bar_id, c.eos_id]
            and all(i < c.fast_vocab for i in fast)
        )
        return self.tokenizer.decode(fast if well_formed else [])

    def act(self, obs: np.ndarray, task_id: int) -> StepOutput:
        ids, logits = self.model.generate(torch.as_tensor(obs, dtype=torch.float32),
                                          torch.tensor(task_id, dtype=torch.long))
        decoded = self.parse(ids)
        execute = self.model.config.execute_steps
        actions = decoded.actions[:execute] if execute else decoded.actions
        return StepOutput(ids, logits.numpy().astype(np.float32), actions, decoded.failed, decoded.repaired)
