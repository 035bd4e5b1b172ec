"""Full-vocabulary torch logits -> `TopKPayload`, computed on the logits' own device.

One call does the reduction on the device (row max, exp-sum, the entropy sum and top-K: the
`(T, V)` logits are read a few times by device kernels but never copied), and one copy brings
`(T, K + 2)` floats per step (`K + 3` with sampled decoding's chosen logit) to the host: for
K = 30 that is 128 bytes per token instead of about 1 MB for a 257,152-token vocabulary.
The one torch implementation of the token statistics (the transformers and LeRobot hooks,
`insight_client.hf` and `insight_client.lerobot_adapter`, call `device_stats` too), tested equal
to the numpy reference (`insight_core.logit_stats`) to 1e-5. With `m` the row maximum,
`e = exp(z - m)` and `s = sum(e)`: `lse = m + log s` and `entropy = log s - sum(e * (z - m)) / s`
(no cancellation: both terms are small for a peaked distribution; masked ids (-inf) contribute 0).
torch is imported when called, not at import time, so a robot without torch can still import
`insight_client`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from insight_client.logits import check_row_max
from insight_client.payload import TopKPayload
from insight_core.errors import InsightError


def require_torch() -> Any:
    try:
        import torch
    except ImportError:
        raise ImportError("top_k_payload_torch needs torch (pip install torch)") from None
    return torch


def device_stats(z: Any, top_k: int) -> Any:
    """`(T, K + 2)` float32 on z's device: top-K logits, logsumexp, entropy of logits `z` (T, V).

    No host synchronisation: callers that collect many tokens (`insight_client.hf`) copy once at
    the end. NaN / +inf / all-masked rows show up as a non-finite logsumexp.
    """
    torch = require_torch()
    with torch.no_grad():
        z = z.float()  # (T, V); half / bfloat16 upcast on the device
        m = z.amax(dim=1)  # (T,); NaN propagates
        zs = z - m[:, None]  # (T, V) <= 0
        e = zs.exp()  # masked ids: exp(-inf) = 0
        s = e.sum(dim=1)  # (T,)
        log_s = s.log()
        # in place e * (z - m); a masked id's 0 * -inf is NaN and counts 0 (NaN logits are refused)
        entropy = (log_s - torch.nansum(e.mul_(zs), dim=1) / s).clamp_min(0.0)
        return torch.cat([torch.topk(z, top_k, dim=1).values, (m + log_s)[:, None], entropy[:, None]], 1)


def check_stats(host: np.ndarray, top_k: int, logits: Any) -> None:
    """Refuse a step whose logsumexp is not finite, naming the first bad token (rare path)."""
    if not np.isfinite(host[:, top_k]).all():
        check_row_max(logits.float().amax(dim=1).cpu().numpy())


def check_logits(logits: Any, top_k: int) -> None:
    torch = require_torch()
    if not isinstance(logits, torch.Tensor) or not logits.is_floating_point() or logits.ndim != 2 \
            or logits.shape[0] == 0:
        raise InsightError("logits", "a non-empty floating-point torch.Tensor (T, V)",
                           f"{type(logits).__name__} {tuple(getattr(logits, 'shape', ()))}")
    if logits.shape[1] < top_k:
        raise InsightError("logits", f"a vocabulary of at least top_k = {top_k}", f"V = {logits.shape[1]}")


def top_k_payload_torch(logits: Any, chosen: Any | None = None, top_k: int = 30) -> TopKPayload:
    """`logits` torch `(T, V)` of any float dtype (-inf marks masked ids); `chosen` ids `(T,)`."""
    torch = require_torch()
    check_logits(logits, top_k)
    t, v = logits.shape
    cols = [device_stats(logits, top_k)]
    if chosen is not None:
        if not isinstance(chosen, torch.Tensor) or chosen.shape != (t,) or chosen.is_floating_point():
            raise InsightError("chosen", f"integer token ids of shape ({t},)",
                               f"{type(chosen).__name__} {tuple(getattr(chosen, 'shape', ()))}")
        ids = chosen.to(device=logits.device, dtype=torch.long)
        cols.append(logits.float().gather(1, ids.clamp(0, v - 1)[:, None]))
    host = torch.cat(cols, dim=1).cpu().numpy()  # (T, K + 2 [+ 1]): all that leaves the device
    check_stats(host, top_k, logits)
    chosen_logit = None
    if chosen is not None:
        ids_host = chosen.cpu().numpy()
        if ((ids_host < 0) | (ids_host >= v)).any():
            raise InsightError("chosen", f"ids in [0, {v})", "an id out of range")
        chosen_logit = host[:, top_k + 2].copy()
        if np.isneginf(chosen_logit).any():
            raise InsightError("chosen", "tokens with a finite logit (a masked id cannot be generated)",
                               "-inf")
    return TopKPayload(host[:, :top_k].copy(), host[:, top_k].copy(), host[:, top_k + 1].copy(),
                       chosen_logit)
