"""LeRobot pi0-FAST: capture each decoded token's payload with a forward hook on the LM head.

    with Pi0FastCapture(policy) as capture:          # policy: lerobot PI0FastPolicy
        chunk = policy.predict_action_chunk(batch)
    payloads = capture.payloads()                    # one TopKPayload per batch row
    decision = client.decide(payloads[0].request("arm-1", episode_id, step_index))

Written against LeRobot's `src/lerobot/policies/pi0_fast/modeling_pi0_fast.py` (huggingface/lerobot
at commit 02e3ae7031a2e7305dd12436971f8d74867cfab2, read from its source; lerobot itself is not
installed here): `PI0FastPolicy.predict_action_chunk` calls `self.model.sample_actions_fast_kv_cache`
(or `sample_actions_fast`), whose loop calls `lm_head = self.paligemma_with_expert.paligemma.lm_head`
once per decoding step on the last position, `(B, 1, 257152)`, and picks the argmax when
`config.temperature == 0`. It always runs `max_decoding_steps` steps, so each row is cut after its
first EOS (PaliGemma id 1). The generated text is `"Action: " FAST... "|" <eos>`, which is what the
feature contract's 3 + 2 trim expects. The hook sees only logits, not which id a sampler drew, so
sampled decoding (`temperature > 0`) is refused. The hook exists only inside the `with` block, so
training forwards are never touched.
"""

from __future__ import annotations

from typing import Any

from insight_client.logits_torch import device_stats, require_torch
from insight_client.payload import TopKPayload
from insight_client.token_log import eos_set, rows_to_payloads
from insight_core.errors import InsightError

LM_HEAD_PATH = "model.paligemma_with_expert.paligemma.lm_head"  # from PI0FastPolicy
PALIGEMMA_EOS_ID = 1


def resolve(root: Any, path: str) -> Any:
    """`root.a.b.c` for `path = "a.b.c"`, naming the first missing attribute."""
    obj = root
    for i, name in enumerate(path.split(".")):
        if not hasattr(obj, name):
            raise InsightError("policy", f"an attribute {'.'.join(path.split('.')[: i + 1])} (LeRobot "
                               "pi0-FAST structure)", f"{type(obj).__name__} without {name!r}")
        obj = getattr(obj, name)
    return obj


class Pi0FastCapture:
    """A context manager hooking a pi0-FAST policy's LM head during action decoding."""

    def __init__(self, policy: Any, top_k: int = 30, eos_token_id: int = PALIGEMMA_EOS_ID,
                 head_path: str = LM_HEAD_PATH):
        temperature = getattr(getattr(policy, "config", None), "temperature", 0.0) or 0.0
        if temperature > 0:
            raise InsightError("config.temperature", "0 (greedy decoding: the hook cannot see which "
                               "token a sampler drew)", temperature)
        self.head = resolve(policy, head_path)
        self.top_k, self.eos = top_k, eos_set(eos_token_id)
        self._stats: list[Any] = []  # per decoding step: (B, K + 2) on the device
        self._ids: list[Any] = []  # per decoding step: (B,) greedy ids on the device
        self._handle: Any = None

    def _hook(self, module: Any, inputs: Any, output: Any) -> None:
        logits = output[:, -1, :]  # (B, V): the next-token logits of this decoding step
        self._stats.append(device_stats(logits, self.top_k))
        self._ids.append(logits.argmax(dim=-1))

    def __enter__(self) -> Pi0FastCapture:
        self._stats, self._ids = [], []
        self._handle = self.head.register_forward_hook(self._hook)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._handle is not None:
            self._handle.remove()
            self._handle = None

    @property
    def n_tokens(self) -> int:
        return len(self._stats)

    def payloads(self) -> list[TopKPayload]:
        """One payload per batch row: its tokens up to and including the first EOS."""
        torch = require_torch()
        if not self._stats:
            raise InsightError("decoding", "at least one LM-head call inside the capture", "none")
        host = torch.stack(self._stats, dim=1).cpu().numpy()  # (B, N, K + 2): one copy
        ids = torch.stack(self._ids, dim=1).cpu().numpy()  # (B, N)
        return rows_to_payloads(host, ids, self.eos, self.top_k, sampled=False)
