"""The Meta-World benchmark's action-token policy (`insight_sim`) behind openpi's policy interface,
for `insight demo` and `insight openpi-serve --policy insight_sim.demo.policy:make`.

`infer({"state": obs (39,), "task_id": int})` generates the step's tokens greedily, decodes the FAST
chunk and returns `actions [10, 4]` plus the step's exact top-K payload (`insight_top_k`,
`insight_log_normalizer`, `insight_entropy`) and `decode_failed`, which `HelpGatedPolicy` turns into
scalar help fields. Needs the `sim` extra; insight_sim and torch are imported when built.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from insight_client.logits import top_k_payload


class MetaWorldPolicy:
    """A policy folder from `insight sim build` (`policy.json`, `policy.safetensors`, tokenizer)."""

    def __init__(self, policy_dir: str | Path, top_k: int = 30):
        import torch

        from insight_sim.agent import Agent
        from insight_sim.bc import load_policy
        from insight_sim.tasks import TRAIN_TASKS

        torch.set_num_threads(1)
        model, tokenizer, training = load_policy(policy_dir)
        self.agent, self.top_k = Agent(model, tokenizer), top_k
        self.metadata = {"policy": "insight_sim action-token policy", "policy_dir": str(policy_dir),
                         "action_horizon": int(tokenizer.config.horizon), "tasks": list(TRAIN_TASKS)}

    def infer(self, obs: dict) -> dict:
        out = self.agent.act(np.asarray(obs["state"], np.float32), int(obs["task_id"]))
        p = top_k_payload(out.logits, np.asarray(out.ids, np.int64), self.top_k)
        return {"actions": np.asarray(out.chunk, np.float32), "decode_failed": bool(out.decode_failed),
                "insight_top_k": p.logits, "insight_log_normalizer": p.log_normalizer,
                "insight_entropy": p.entropy, "insight_chosen_logit": p.chosen_logit}

    def reset(self) -> None:
        pass


def make(policy_dir: str) -> MetaWorldPolicy:
    return MetaWorldPolicy(policy_dir)
