"""Token statistics of full-vocabulary torch logits, computed on the logits' own device.

Only `(T, K + 3)` floats are copied to the host; the `(T, V)` logits never are. The result feeds
`insight_core.features.features_from_stats`, the one place the features are computed.
"""

from __future__ import annotations

import numpy as np
import torch

from insight_core.errors import InsightError
from insight_core.features import TokenStats


@torch.no_grad()
def token_stats_torch(
    logits: torch.Tensor, chosen: torch.Tensor | None = None, top_k: int = 30
) -> TokenStats:
    """Summarise logits `(T, V)` of any float dtype (-inf marks masked ids); greedy by default."""
    if not isinstance(logits, torch.Tensor) or not logits.is_floating_point():
        raise InsightError("logits", "a floating-point torch.Tensor", type(logits).__name__)
    if logits.ndim != 2 or logits.shape[0] == 0:
        raise InsightError("logits", "a non-empty (T, V) tensor", f"shape {tuple(logits.shape)}")
    t, v = logits.shape
    if v < top_k:
        raise InsightError("logits", f"a vocabulary of at least top_k = {top_k}", f"V = {v}")
    z = logits.float()  # half / bfloat16 are upcast on the device
    flags = torch.stack([z.isnan().any(), z.isposinf().any(), z.amax(dim=1).isneginf().any()])
    nan, posinf, all_masked = flags.tolist()
    if nan:
        raise InsightError("logits", "no NaN values", "NaN")
    if posinf:
        raise InsightError("logits", "no +inf values", "+inf")
    if all_masked:
        raise InsightError("logits", "at least one finite logit per token", "a row of all -inf")
    lse = torch.logsumexp(z, dim=1)  # (T,)
    logp = z - lse[:, None]  # (T, V)
    p = logp.exp()
    entropy = -torch.where(p > 0, p * logp.nan_to_num(neginf=0.0), 0.0).sum(dim=1)  # (T,)
    topk = torch.topk(z, top_k, dim=1).values  # (T, K) descending
    if chosen is None:
        chosen_logit = topk[:, 0]
    else:
        if chosen.shape != (t,) or chosen.is_floating_point():
            raise InsightError(
                "chosen",
                f"integer token ids of shape ({t},)",
                f"dtype {chosen.dtype}, shape {tuple(chosen.shape)}",
            )
        ids = chosen.to(device=z.device, dtype=torch.long)
        if bool(((ids < 0) | (ids >= v)).any()):
            raise InsightError("chosen", f"ids in [0, {v})", "an id out of range")
        chosen_logit = z.gather(1, ids[:, None])[:, 0]
    host = torch.cat([topk, chosen_logit[:, None], lse[:, None], entropy[:, None]], dim=1)
    host = host.to("cpu", torch.float64).numpy()  # (T, K + 3): all that leaves the device
    if np.isneginf(host[:, top_k]).any():
        raise InsightError("chosen", "tokens with a finite logit (a masked id cannot be generated)", "-inf")
    return TokenStats(
        host[:, :top_k], host[:, top_k], host[:, top_k + 1], np.maximum(host[:, top_k + 2], 0.0)
    )
