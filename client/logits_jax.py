"""Full-vocabulary JAX logits -> token statistics on the policy's device (pi0-FAST in openpi).

The same formulas as `insight_client.logits_torch`, written in `jax.numpy` so they trace into the
policy's own jitted program, and tested equal to the numpy reference (`insight_client.logits`):

- `token_stats_jax(logits, chosen=None, top_k=30)`: pure and jit-able over the LAST axis (the
  vocabulary), any leading shape: a step's `(T, V)`, one token's `(V,)` inside a `lax.scan` /
  `lax.while_loop` decode step, or openpi's batch `(B, V)`. Returns `TokenStats` (a NamedTuple, so a
  pytree): top-K logits descending, logsumexp, entropy, and the chosen token's logit when `chosen` is
  given. Every shape is static: `jax.jit` compiles once per (logits shape, dtype, K, chosen or not).
- `packed_stats_jax(...)`: the same as one float32 array `(..., K + 2)` (`K + 3` with `chosen`), for a
  decode loop that writes row `step` of a preallocated buffer (`row_width` gives its width).
- `top_k_payload_jax(logits, chosen=None, top_k=30)`: host convenience: one jitted call, one copy of
  `(T, K + 2 [+ 1])` floats to the host, checked -> `TopKPayload`.
- `payload_from_rows(rows, top_k=30, sampled=False)`: a decode loop's buffer, cut to the generated
  tokens and copied to the host, checked -> `TopKPayload`.

jax is imported when called, not at import time, so a robot without jax can still import
`insight_client` (install it with `pip install 'insight-sidecar[jax]'`).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import numpy as np

from insight_client.logits import check_row_max
from insight_client.payload import TopKPayload
from insight_core.errors import InsightError

# Shifted logits are clamped here before exp(): exp(-1e4) is 0 in float32, and 0 * -1e4 is 0,
# whereas a masked id's 0 * -inf would be NaN.
SHIFT_FLOOR = -1e4
INSTALL_HINT = "pip install 'insight-sidecar[jax]', or pip install jax"


def require_jax() -> Any:
    try:
        import jax
    except ImportError:
        raise ImportError(f"insight_client.logits_jax needs jax ({INSTALL_HINT})") from None
    return jax


class TokenStats(NamedTuple):
    """Per token (leading axes of the logits): device arrays, float32."""

    top_k: Any  # (..., K) the K largest logits, descending
    log_normalizer: Any  # (...,) logsumexp over the full vocabulary
    entropy: Any  # (...,) Shannon entropy (nats) over the full vocabulary
    chosen_logit: Any | None = None  # (...,) logit of the given token id; None without `chosen`


def row_width(top_k: int = 30, sampled: bool = False) -> int:
    """Columns of `packed_stats_jax`: K top logits, logsumexp, entropy (+ the chosen logit)."""
    return top_k + 2 + int(sampled)


def token_stats_jax(logits: Any, chosen: Any | None = None, top_k: int = 30) -> TokenStats:
    """`logits` `(..., V)` of any float dtype (-inf marks masked ids); `chosen` integer ids `(...)`.

    Traceable (no host synchronisation, no value-dependent shapes); `top_k` must be static under
    `jax.jit` (`static_argnames="top_k"`, as `jitted_stats` does). NaN / +inf / all-masked rows show
    up as a NaN logsumexp, and the first top-K column is then the row's maximum (NaN propagates), so
    the host side can name the bad token. Ids outside [0, V) are clamped here: check them on the host.
    """
    jax = require_jax()
    jnp = jax.numpy
    z = jnp.asarray(logits)
    if z.ndim < 1 or not jnp.issubdtype(z.dtype, jnp.floating):
        raise InsightError("logits", "a floating-point array (..., V)", f"dtype {z.dtype}, shape {z.shape}")
    v = z.shape[-1]
    if v < top_k:
        raise InsightError("logits", f"a vocabulary of at least top_k = {top_k}", f"V = {v}")
    z = z.astype(jnp.float32)  # half / bfloat16 upcast on the device
    m = jnp.max(z, axis=-1)  # (...,); NaN propagates
    zs = jnp.maximum(z - m[..., None], SHIFT_FLOOR)  # <= 0; masked ids floored so 0 * floor = 0
    e = jnp.exp(zs)
    s = jnp.sum(e, axis=-1)  # >= 1
    log_s = jnp.log(s)
    entropy = jnp.maximum(log_s - jnp.sum(e * zs, axis=-1) / s, 0.0)
    top = jax.lax.top_k(z, top_k)[0]  # (..., K) descending
    # The first column is the row maximum, NaN included (lax.top_k's order for NaN is not documented).
    top = top.at[..., 0].set(m)
    chosen_logit = None
    if chosen is not None:
        ids = jnp.asarray(chosen)
        if not jnp.issubdtype(ids.dtype, jnp.integer) or ids.shape != z.shape[:-1]:
            raise InsightError("chosen", f"integer token ids of shape {tuple(z.shape[:-1])}",
                               f"dtype {ids.dtype}, shape {ids.shape}")
        ids = jnp.clip(ids.astype(jnp.int32), 0, v - 1)
        chosen_logit = jnp.take_along_axis(z, ids[..., None], axis=-1)[..., 0]
    return TokenStats(top, m + log_s, entropy, chosen_logit)


def packed_stats_jax(logits: Any, chosen: Any | None = None, top_k: int = 30) -> Any:
    """`token_stats_jax` as one float32 array `(..., row_width(top_k, chosen is not None))`."""
    jnp = require_jax().numpy
    st = token_stats_jax(logits, chosen, top_k)
    cols = [st.top_k, st.log_normalizer[..., None], st.entropy[..., None]]
    if st.chosen_logit is not None:
        cols.append(st.chosen_logit[..., None])
    return jnp.concatenate(cols, axis=-1)


@functools.cache
def jitted_stats(packed: bool = True) -> Any:
    """`jax.jit` of `packed_stats_jax` (or of `token_stats_jax`), `top_k` static: compiled once
    per (logits shape, dtype, K, chosen or not) and cached by jax."""
    jax = require_jax()
    return jax.jit(packed_stats_jax if packed else token_stats_jax, static_argnames=("top_k",))


def payload_from_rows(rows: Any, top_k: int = 30, sampled: bool = False) -> TopKPayload:
    """Rows `(T, K + 2 [+ 1])` of `packed_stats_jax` for the generated tokens (a decode loop's
    buffer cut at the token count; a jax or numpy array) -> a checked `TopKPayload`."""
    host = np.asarray(rows, dtype=np.float32)  # a jax array: its one device-to-host copy
    width = row_width(top_k, sampled)
    if host.ndim != 2 or host.shape[0] == 0 or host.shape[1] != width:
        raise InsightError("rows", f"a non-empty (T, {width}) array (top_k = {top_k}, sampled = {sampled})",
                           f"shape {host.shape}")
    if not np.isfinite(host[:, top_k]).all():
        check_row_max(host[:, 0])  # the first column is the row maximum: names the token
        bad = int(np.argmax(~np.isfinite(host[:, top_k])))
        raise InsightError("logits", "a finite log-normaliser", f"{host[bad, top_k]} at token {bad}")
    chosen_logit = None
    if sampled:
        chosen_logit = host[:, top_k + 2].copy()
        if np.isneginf(chosen_logit).any():
            raise InsightError("chosen", "tokens with a finite logit (a masked id cannot be generated)",
                               f"-inf at token {int(np.argmax(np.isneginf(chosen_logit)))}")
    return TopKPayload(host[:, :top_k].copy(), host[:, top_k].copy(), host[:, top_k + 1].copy(),
                       chosen_logit)


def top_k_payload_jax(logits: Any, chosen: Any | None = None, top_k: int = 30) -> TopKPayload:
    """`logits` `(T, V)` (a jax array on the policy's device, or numpy); `chosen` ids `(T,)`."""
    jax = require_jax()
    jnp = jax.numpy
    shape = tuple(getattr(logits, "shape", ()))
    dtype = getattr(logits, "dtype", None)
    if len(shape) != 2 or shape[0] == 0 or dtype is None or not jnp.issubdtype(dtype, jnp.floating):
        raise InsightError("logits", "a non-empty floating-point array (T, V)",
                           f"{type(logits).__name__} dtype {dtype}, shape {shape}")
    t, v = shape
    if v < top_k:
        raise InsightError("logits", f"a vocabulary of at least top_k = {top_k}", f"V = {v}")
    if chosen is not None:
        ids = np.asarray(chosen)  # (T,) ints: a small copy, checked on the host
        if ids.dtype.kind not in "iu" or ids.shape != (t,) or ((ids < 0) | (ids >= v)).any():
            raise InsightError("chosen", f"integer token ids in [0, {v}) of shape ({t},)",
                               f"dtype {ids.dtype}, shape {ids.shape}")
    rows = jitted_stats()(logits, chosen, top_k=top_k)
    return payload_from_rows(jax.device_get(rows), top_k, chosen is not None)
