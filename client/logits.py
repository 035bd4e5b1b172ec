"""Full-vocabulary logits (numpy) -> `TopKPayload`: per token the top-K logits, the log-normaliser
and the entropy, so K + 2 floats (+ the chosen logit when sampling) per token go on the wire.

The same formulas as `insight_client.logits_torch` (for logits on the policy's device); the
reference is `insight_core.features.token_stats`, which the tests match to 1e-5. Needs numpy only.
With `m` the row maximum, `e = exp(z - m)` and `s = sum(e)`:
`lse = m + log s` and `entropy = log s - sum(e * (z - m)) / s` (no cancellation: both terms are small
for a peaked distribution; masked ids (-inf) contribute 0).
"""

from __future__ import annotations

import numpy as np

from insight_client.payload import TopKPayload
from insight_core.errors import InsightError

# Shifted logits are clamped here before exp(): exp(-1e4) is 0 in float32, and 0 * -1e4 is 0,
# whereas a masked id's 0 * -inf would be NaN.
SHIFT_FLOOR = -1e4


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
    zs = z - m[:, None]  # (T, V) <= 0
    np.maximum(zs, SHIFT_FLOOR, out=zs)
    e = np.exp(zs)  # (T, V)
    s = e.sum(axis=1)  # (T,) >= 1; numpy sums pairwise (einsum does not: 3e-4 off at V = 257,152)
    log_s = np.log(s)
    e *= zs  # in place: e * (z - m)
    entropy = np.maximum(log_s - e.sum(axis=1) / s, 0.0)
    top = -np.sort(-np.partition(z, v - top_k, axis=1)[:, v - top_k:], axis=1)  # (T, K) descending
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
    return TopKPayload(top.astype(np.float32), (m + log_s).astype(np.float32),
                       entropy.astype(np.float32), chosen_logit)
