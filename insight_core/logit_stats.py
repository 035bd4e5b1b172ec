"""The numpy reference of the token statistics: logits -> top-K, log-normaliser, entropy.

One routine for every numpy caller: the core's `insight_core.features.token_stats` (float64, behind
every feature the research pipeline and the sidecar compute from logits, and the renormalised
top-K of an approximate payload) and the robot's `insight_client.logits.top_k_payload` (float32,
the payload it sends). numpy only, so the robot-side install (grpcio, protobuf, numpy) imports it.
The torch builder (`insight_client.logits_torch`) and the JAX one (`insight_client.logits_jax`)
are tested equal to it.

With `m` the row maximum: `lse = m + log(sum(exp(z - m)))` and `entropy = -sum(p * log p)` with
`log p = z - lse`; masked ids (-inf) and underflowing probabilities contribute 0.
"""

from __future__ import annotations

import numpy as np

# Log-probabilities are clamped here before exp(): exp(-1e4) is 0 in float32 and float64, so a
# masked id (-inf) contributes 0 * -1e4 = 0 instead of the NaN of 0 * -inf, and a clamped value
# had a probability of 0 already.
LOGP_CLAMP = -1e4


def log_normalizer_entropy(z: np.ndarray, zmax: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """logsumexp `(T,)` and entropy `(T,)` (nats, >= 0) of the softmax over each row of `z (T, V)`.

    In `z`'s dtype. `zmax` is the row maximum, passed in because the callers check it first: no
    NaN or +inf logits, at least one finite logit per token.
    """
    buf = z - zmax[:, None]  # (T, V): the one full-size scratch array besides the probabilities
    np.exp(buf, out=buf)
    lse = zmax + np.log(buf.sum(axis=1))
    np.subtract(z, lse[:, None], out=buf)  # log p
    np.maximum(buf, LOGP_CLAMP, out=buf)
    p = np.exp(buf)
    p *= buf  # p * log p
    return lse, np.maximum(-p.sum(axis=1), 0.0)


def logit_stats(z: np.ndarray, zmax: np.ndarray, top_k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Top-K logits `(T, K)` descending, logsumexp and entropy `(T,)` of logits `z (T, V)`, V >= top_k."""
    v = z.shape[1]
    top = -np.sort(-np.partition(z, v - top_k, axis=1)[:, v - top_k:], axis=1)
    return (top, *log_normalizer_entropy(z, zmax))
