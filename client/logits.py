"""Full-vocabulary logits (numpy) -> `TopKPayload`: per token the top-K logits, the log-normaliser
and the entropy, so K + 2 floats (+ the chosen logit when sampling) per token go on the wire.

The statistics are `insight_core.logit_stats` (numpy only), the routine behind the core's
`insight_core.features.token_stats`, computed here in float32; `insight_client.logits_torch` (on
the policy's device) and `insight_client.logits_jax` are tested equal to it to 1e-5. Needs numpy only.
"""

from __future__ import annotations

import numpy as np

from insight_client.payload import TopKPayload
from insight_core.errors import InsightError
from insight_core.logit_stats import logit_stats


def check_row_max(m: np.ndarray) -> None:
    """Refuse NaN, +inf and all-masked tokens, naming the first one (m: (T,) row maxima)."""
    for bad, expected, got in ((np.isnan(m), "no NaN values", "NaN"),
                               (np.isposinf(m), "no +inf values", "+inf"),
                               (np.isneginf(m), "at least one finite logit per token", "all -inf")):
        if bad.any():
            raise InsightError("logits", expected, f"{got} at token {int(np.argmax(bad))}")


def top_k_payload(logits: np.ndarray, chosen: np.ndarray | None = None, top_k: int = 30) -> TopKPayload:
    """Logits `(T, V)` of the generated tokens; `chosen` ids `(T,)` for sampled decoding."""
    z = np.asarray(logits)
    if z.dtype.kind != "f" or z.ndim != 2 or z.shape[0] == 0:
        raise InsightError("logits", "a non-empty float array (T, V)", f"dtype {z.dtype}, shape {z.shape}")
    z = z.astype(np.float32, copy=False)
    t, v = z.shape
    if v < top_k:
        raise InsightError("logits", f"a vocabulary of at least top_k = {top_k}", f"V = {v}")
    m = z.max(axis=1)  # (T,); NaN propagates
    check_row_max(m)
    top, lse, entropy = logit_stats(z, m, top_k)  # float32: (T, K) descending, (T,), (T,)
    chosen_logit = None
    if chosen is not None:
        ids = np.asarray(chosen)
        if ids.dtype.kind not in "iu" or ids.shape != (t,) or ((ids < 0) | (ids >= v)).any():
            raise InsightError("chosen", f"integer token ids in [0, {v}) of shape ({t},)",
                               f"dtype {ids.dtype}, shape {ids.shape}")
        chosen_logit = z[np.arange(t), ids]
        if np.isneginf(chosen_logit).any():
            raise InsightError("chosen", "tokens with a finite logit (a masked id cannot be generated)",
                               f"-inf at token {int(np.argmax(np.isneginf(chosen_logit)))}")
    return TopKPayload(top, lse, entropy, chosen_logit)
