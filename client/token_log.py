"""Per-token device statistics collected during a decoding loop -> one `TopKPayload` per batch row.

Shared by the transformers logits processor (`insight_client.hf`) and the LeRobot hook
(`insight_client.lerobot_adapter`): each decoding step appends `(B, K + 2 [+ 1])` statistics
(`insight_client.logits_torch.device_stats`, plus the chosen logit when sampling) on the device;
`payloads` makes the one copy to the host and cuts each row after its first EOS.
"""

from __future__ import annotations

import numpy as np

from insight_client.payload import TopKPayload
from insight_core.errors import InsightError


def eos_set(eos_token_id: int | list[int] | None) -> set[int]:
    return set(np.atleast_1d(eos_token_id).tolist()) if eos_token_id is not None else set()


def rows_to_payloads(host: np.ndarray, ids: np.ndarray, eos: set[int], top_k: int,
                     sampled: bool) -> list[TopKPayload]:
    """host `(B, N, K + 2 [+ 1])` float32 statistics, ids `(B, N)` generated token ids."""
    out = []
    for row in range(host.shape[0]):
        ends = [i for i, tok in enumerate(ids[row].tolist()) if tok in eos]
        h = host[row, : (ends[0] + 1 if ends else host.shape[1])]  # (T, K + 2 [+ 1])
        bad = ~np.isfinite(h[:, top_k])
        if bad.any():
            raise InsightError("logits", "finite logits (no NaN / +inf; not all masked)",
                               f"a non-finite logsumexp at generated token {int(np.argmax(bad))}, "
                               f"batch row {row}")
        k = top_k
        out.append(TopKPayload(h[:, :k].copy(), h[:, k].copy(), h[:, k + 1].copy(),
                               h[:, k + 2].copy() if sampled else None))
    return out
