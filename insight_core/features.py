"""INSIGHT's per-token uncertainty features `[AU, EU, entropy, logp]` (pure numpy/scipy).

Every payload form goes through one path: the distribution behind each generated token is
summarised as `TokenStats` (its top-K logits, and where known the full-vocabulary log-normaliser,
entropy and the generated token's logit), the contract's head/tail trim is applied, and
`features_from_stats` computes the four features. Full-vocabulary logits are summarised by
`token_stats` (numpy, float64: `insight_core.logit_stats`, the robot's numpy builder's routine too);
on a policy's device the robot reduces them with `insight_client.logits_torch` (torch) or
`insight_client.logits_jax`, so only K + 3 floats per token ever need to leave it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import digamma

from insight_core.contract import FeatureContract
from insight_core.errors import InsightError
from insight_core.logit_stats import log_normalizer_entropy, logit_stats

# Slack for range checks of precomputed features (float32 round-off).
_RANGE_SLACK = 1e-4
# Input bounds (the fail-safe invariant, docs/security.md): every value a payload may carry is
# finite and of a size the model can score without overflowing float32. Logits of real policies
# are at most a few hundred; beyond 1e4 a payload is corrupt or hostile.
MAX_ABS_LOGIT = 1e4
# Largest vocabulary the full-vocabulary entropy bound allows (log(2**24) = 16.6 nats; pi0-FAST's
# PaliGemma vocabulary is 257,152 tokens).
MAX_VOCAB = 2**24
LOG_MAX_VOCAB = math.log(MAX_VOCAB)
# log_normalizer = logsumexp over <= MAX_VOCAB logits of |z| <= MAX_ABS_LOGIT.
MAX_LOG_NORMALIZER = MAX_ABS_LOGIT + LOG_MAX_VOCAB
# logp = chosen_logit - log_normalizer >= -MAX_ABS_LOGIT - MAX_LOG_NORMALIZER.
LOGP_FLOOR = -(MAX_ABS_LOGIT + MAX_LOG_NORMALIZER)


@dataclass(frozen=True)
class FeatureBounds:
    """The range each feature's definition allows under a contract (closed intervals)."""

    # AU is the expected entropy of a categorical draw from a Dirichlet: at most log K (K = top_k)
    # when computed here from logits. Precomputed features are held to the looser cap
    # log(MAX_VOCAB) (no categorical over a vocabulary has more): other pipelines and this
    # project's synthetic fixtures exceed log K, and the model scores finitely up to this cap.
    au_max: float
    entropy_max: float  # Shannon entropy over V tokens: [0, log V] (V <= MAX_VOCAB, or K for top_k)
    logp_min: float  # log-softmax of the generated token: [LOGP_FLOOR, 0]
    # EU = K / (alpha_0 + K) with alpha_0 > 0: (0, 1]


def feature_bounds(contract: FeatureContract) -> FeatureBounds:
    k = math.log(contract.top_k)
    return FeatureBounds(LOG_MAX_VOCAB, LOG_MAX_VOCAB if contract.entropy_vocab == "full" else k, LOGP_FLOOR)


def _check_logit_range(z: np.ndarray, field: str) -> None:
    """Finite logits within +-MAX_ABS_LOGIT (-inf marks a masked token and is allowed)."""
    if z.size == 0 or (z.max() <= MAX_ABS_LOGIT and z.min() >= -MAX_ABS_LOGIT):
        return  # the common case in two reductions; NaN fails both and is found below
    bad = np.isfinite(z) & (np.abs(z) > MAX_ABS_LOGIT)
    if bad.any():
        raise InsightError(field, f"logits within +-{MAX_ABS_LOGIT:g} (or -inf for a masked token)",
                           f"{z[bad][0]:.6g} at index {_first(bad)}")


@dataclass(frozen=True)
class TokenStats:
    """What INSIGHT needs of each generated token's distribution. All arrays float64."""

    top_k: np.ndarray  # (T, K) the K largest logits, descending
    chosen_logit: np.ndarray  # (T,) logit of the token actually generated
    log_normalizer: np.ndarray | None = None  # (T,) logsumexp over the full vocabulary
    entropy: np.ndarray | None = None  # (T,) Shannon entropy (nats) over the full vocabulary

    @property
    def n_tokens(self) -> int:
        return self.top_k.shape[0]

    def trimmed(self, contract: FeatureContract) -> TokenStats:
        """Drop the contract's head and tail tokens."""
        t = self.n_tokens
        keep = t - contract.head_trim - contract.tail_trim
        if keep < 1:
            raise InsightError(
                "tokens",
                f"more than head_trim + tail_trim = {contract.head_trim + contract.tail_trim} "
                "generated tokens (none left after trimming)",
                f"{t} tokens",
            )
        if keep > contract.max_tokens:
            raise InsightError("tokens", f"at most max_tokens = {contract.max_tokens} after trimming", keep)
        sl = slice(contract.head_trim, contract.head_trim + keep)

        def cut(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[sl]

        return TokenStats(self.top_k[sl], self.chosen_logit[sl], cut(self.log_normalizer), cut(self.entropy))


@dataclass(frozen=True)
class Features:
    """A step's features after trimming, in the contract's order."""

    values: np.ndarray  # (T, 4) float32: [AU, EU, entropy, logp]
    approximate: bool  # True when entropy and/or logp were estimated from the top-K alone


def _as_float(a: object, field: str, rank: int) -> np.ndarray:
    arr = np.asarray(a)
    if arr.dtype.kind not in "fiu" and arr.dtype.name != "bfloat16":
        raise InsightError(field, "a real-valued array", f"dtype {arr.dtype}")
    if arr.ndim != rank:
        raise InsightError(field, f"a rank-{rank} array", f"shape {tuple(arr.shape)}")
    arr = arr.astype(np.float64)
    if arr.size == 0 or arr.max() < np.inf:
        return arr  # no NaN (max would be NaN) and no +inf: the common case in one reduction
    if np.isnan(arr).any():
        raise InsightError(field, "no NaN values", f"NaN at index {_first(np.isnan(arr))}")
    if np.isposinf(arr).any():
        raise InsightError(field, "no +inf values", f"+inf at index {_first(np.isposinf(arr))}")
    return arr


def _first(mask: np.ndarray) -> tuple[int, ...] | int:
    idx = tuple(int(i) for i in np.argwhere(mask)[0])
    return idx[0] if len(idx) == 1 else idx


def _finite(arr: np.ndarray, field: str) -> None:
    if arr.size == 0 or np.isfinite(arr.sum()):
        return  # a finite sum has finite terms; an overflowing one falls through to the exact check
    bad = ~np.isfinite(arr)
    if bad.any():
        raise InsightError(field, "finite values", f"{arr[bad][0]} at index {_first(bad)}")


def token_stats(logits: object, chosen: object | None = None, top_k: int = 30) -> TokenStats:
    """Summarise full-vocabulary logits `(T, V)` (any float dtype; -inf marks masked ids).

    `chosen` holds the generated token ids `(T,)`; default greedy (argmax).
    """
    z = _as_float(logits, "logits", 2)
    _check_logit_range(z, "logits")
    t, v = z.shape
    if t == 0:
        raise InsightError("logits", "at least one token", "shape (0, V)")
    if v < top_k:
        raise InsightError("logits", f"a vocabulary of at least top_k = {top_k}", f"V = {v}")
    zmax = z.max(axis=1)
    if np.isneginf(zmax).any():
        raise InsightError(
            "logits",
            "at least one finite logit per token",
            f"all -inf at token {int(np.argmax(np.isneginf(zmax)))}",
        )
    topk, lse, entropy = logit_stats(z, zmax, top_k)
    if chosen is None:
        chosen_logit = zmax
    else:
        ids = np.asarray(chosen)
        if ids.dtype.kind not in "iu" or ids.shape != (t,):
            raise InsightError(
                "chosen", f"integer token ids of shape ({t},)", f"dtype {ids.dtype}, shape {tuple(ids.shape)}"
            )
        if ((ids < 0) | (ids >= v)).any():
            raise InsightError("chosen", f"ids in [0, {v})", f"{ids[(ids < 0) | (ids >= v)][0]}")
        chosen_logit = z[np.arange(t), ids]
        if np.isneginf(chosen_logit).any():
            raise InsightError(
                "chosen",
                "tokens with a finite logit (a masked id cannot be generated)",
                f"-inf at token {int(np.argmax(np.isneginf(chosen_logit)))}",
            )
    return TokenStats(topk, chosen_logit, lse, entropy)


def stats_from_topk(
    top_k: object,
    log_normalizer: object | None = None,
    entropy: object | None = None,
    chosen_logit: object | None = None,
) -> TokenStats:
    """Check and wrap a top-K payload: logits `(T, K)` descending, optional per-token arrays.

    Without `log_normalizer` and `entropy` the features are approximate (see `features_from_stats`).
    `chosen_logit` defaults to the largest logit (greedy decoding).
    """
    z = _as_float(top_k, "top_k_logits", 2)
    _check_logit_range(z, "top_k_logits")
    t, k = z.shape
    if t == 0 or k == 0:
        raise InsightError("top_k_logits", "a non-empty (T, K) array", f"shape {z.shape}")
    if np.isneginf(z[:, 0]).any():
        raise InsightError(
            "top_k_logits",
            "a finite largest logit per token",
            f"-inf at token {int(np.argmax(np.isneginf(z[:, 0])))}",
        )
    descending = z[:, 1:] <= z[:, :-1]
    if not descending.all():
        row, col = np.argwhere(~descending)[0]
        raise InsightError(
            "top_k_logits",
            "logits sorted in descending order per token",
            f"an increase at token {row}, position {col + 1}",
        )

    def per_token(a: object | None, field: str) -> np.ndarray | None:
        if a is None:
            return None
        arr = _as_float(a, field, 1)
        if arr.shape != (t,):
            raise InsightError(field, f"shape ({t},) (one value per token)", f"shape {arr.shape}")
        _finite(arr, field)
        return arr

    lse = per_token(log_normalizer, "log_normalizer")
    ent = per_token(entropy, "entropy")
    chosen = per_token(chosen_logit, "chosen_logit")
    if (lse is None) != (ent is None):
        raise InsightError("log_normalizer", "log_normalizer and entropy given together", "only one of them")
    if lse is not None and (lse < z[:, 0] - 1e-6).any():
        raise InsightError(
            "log_normalizer",
            "a value >= the largest logit of each token (it is the logsumexp over the whole vocabulary)",
            f"{lse[lse < z[:, 0] - 1e-6][0]}",
        )
    if ent is not None and (ent < -1e-6).any():
        raise InsightError("entropy", "values >= 0", f"{ent[ent < -1e-6][0]}")
    if lse is not None and (lse > MAX_LOG_NORMALIZER).any():
        raise InsightError("log_normalizer", f"values <= {MAX_LOG_NORMALIZER:.6g} (logsumexp of at most "
                           f"{MAX_VOCAB} logits within +-{MAX_ABS_LOGIT:g})",
                           f"{lse[lse > MAX_LOG_NORMALIZER][0]:.6g}")
    if ent is not None and (ent > LOG_MAX_VOCAB + _RANGE_SLACK).any():
        raise InsightError("entropy", f"values <= log({MAX_VOCAB}) = {LOG_MAX_VOCAB:.4f}",
                           f"{ent[ent > LOG_MAX_VOCAB + _RANGE_SLACK][0]:.6g}")
    if chosen is not None:
        _check_logit_range(chosen, "chosen_logit")
    return TokenStats(
        z, z[:, 0].copy() if chosen is None else chosen, lse, None if ent is None else np.maximum(ent, 0.0)
    )


def dirichlet_uncertainty(top_k: np.ndarray, evidence_floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Aleatoric and epistemic uncertainty `(T,)` of top-K logits `(T, K)` (LogTokU, ReLU evidence)."""
    alpha = np.maximum(top_k, 0.0) + evidence_floor  # (T, K); -inf -> floor
    alpha0 = alpha.sum(axis=1, keepdims=True)  # (T, 1)
    au = -((alpha / alpha0) * (digamma(alpha + 1.0) - digamma(alpha0 + 1.0))).sum(axis=1)
    eu = top_k.shape[1] / (alpha0[:, 0] + top_k.shape[1])
    return au, eu


def _renormalised(top_k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """logsumexp and entropy of the softmax over the top-K logits alone."""
    return log_normalizer_entropy(top_k, top_k[:, 0])


def features_from_stats(stats: TokenStats, contract: FeatureContract) -> Features:
    """Trim per the contract, then compute `[AU, EU, entropy, logp]` per remaining token."""
    _check_top_k(stats.top_k.shape[1], contract)
    return _token_features(stats.trimmed(contract), contract)


def _check_top_k(k: int, contract: FeatureContract) -> None:
    if k < contract.top_k:
        raise InsightError("top_k", f">= {contract.top_k} logits per token for this contract", k)


def _token_features(s: TokenStats, contract: FeatureContract) -> Features:
    """`[AU, EU, entropy, logp]` of each row of trimmed stats: every operation is per token (a
    row's features do not depend on the other rows), which is what lets `features_from_topk_many`
    compute many steps' rows in one pass."""
    topk = s.top_k[:, : contract.top_k]  # (T, K)
    au, eu = dirichlet_uncertainty(topk, contract.evidence_floor)
    approx = s.log_normalizer is None
    if approx:
        lse, ent = _renormalised(s.top_k)
    else:
        lse, ent = s.log_normalizer, s.entropy
    if contract.entropy_vocab == "top_k":
        ent = _renormalised(topk)[1]
    logp = np.minimum(s.chosen_logit - lse, 0.0)
    values = np.stack([au, eu, ent, logp], axis=1).astype(np.float32)  # (T, 4)
    return Features(values, approximate=approx)


def features_from_logits(logits: object, contract: FeatureContract, chosen: object | None = None) -> Features:
    """Exact features of full-vocabulary logits `(T, V)` for the generated tokens (greedy by default)."""
    return features_from_stats(token_stats(logits, chosen, contract.top_k), contract)


def features_from_topk(
    top_k: object,
    contract: FeatureContract,
    log_normalizer: object | None = None,
    entropy: object | None = None,
    chosen_logit: object | None = None,
) -> Features:
    """Features of a top-K payload: exact with the normaliser and entropy, approximate without."""
    return features_from_stats(stats_from_topk(top_k, log_normalizer, entropy, chosen_logit), contract)


TopK = tuple[object, object | None, object | None, object | None]  # a payload's arrays:
# (top_k, log_normalizer, entropy, chosen_logit), as `features_from_topk` takes them


def features_from_topk_many(payloads: Sequence[TopK],
                            contract: FeatureContract) -> list[Features | InsightError]:
    """`features_from_topk` of each payload, in order, bit for bit, with the rows of payloads of
    one shape (K) and dtypes checked and computed in one numpy pass (the per-call overhead of a
    64-token step is about half its cost). A payload `features_from_topk` would refuse gets its
    InsightError in its place and the others their features: the one pass checks every row with
    the same code (all its checks are per token), and when it refuses, each payload of that pass
    is taken alone, so an error names the payload's own token as it would alone."""
    if len(payloads) == 1:
        return [_alone(payloads[0], contract)]
    out: list[Features | InsightError | None] = [None] * len(payloads)
    groups: dict[tuple, list[int]] = {}
    for i, arrays in enumerate(payloads):
        a = [None if x is None else np.asarray(x) for x in arrays]
        z = a[0]
        if z.ndim == 2 and z.shape[0] > 0 and all(x is None or x.shape == (z.shape[0],) for x in a[1:]):
            key = (z.shape[1], *(None if x is None else x.dtype.str for x in a))
            groups.setdefault(key, []).append(i)
        else:  # a shape only the payload's own checks explain
            out[i] = _alone(payloads[i], contract)
    for members in groups.values():
        if len(members) == 1:
            out[members[0]] = _alone(payloads[members[0]], contract)
            continue
        try:
            _check_top_k(np.shape(payloads[members[0]][0])[1], contract)
            stats = stats_from_topk(*(None if payloads[members[0]][j] is None else
                                      np.concatenate([payloads[i][j] for i in members]) for j in range(4)))
        except InsightError:  # some payload is refused: each alone says which and why
            for i in members:
                out[i] = _alone(payloads[i], contract)
            continue
        rows, keeps, kept = [], [], []
        start = 0
        for i in members:
            t = np.shape(payloads[i][0])[0]
            keep = t - contract.head_trim - contract.tail_trim
            if 1 <= keep <= contract.max_tokens:
                rows.append(np.arange(start + contract.head_trim, start + contract.head_trim + keep))
                keeps.append(keep)
                kept.append(i)
            else:  # too few or too many tokens: the trim's own error
                out[i] = _alone(payloads[i], contract)
            start += t
        if not kept:
            continue
        sel = np.concatenate(rows)
        lse, ent = (None if x is None else x[sel] for x in (stats.log_normalizer, stats.entropy))
        f = _token_features(TokenStats(stats.top_k[sel], stats.chosen_logit[sel], lse, ent), contract)
        for i, values in zip(kept, np.split(f.values, np.cumsum(keeps)[:-1]), strict=True):
            out[i] = Features(values, f.approximate)
    return out  # type: ignore[return-value] - every entry is set above


def _alone(arrays: TopK, contract: FeatureContract) -> Features | InsightError:
    try:
        return features_from_topk(arrays[0], contract, *arrays[1:])
    except InsightError as e:
        return e


def validate_features(values: object, contract: FeatureContract, field: str = "features") -> np.ndarray:
    """Check precomputed (already trimmed) features `(T, 4)`; return them as float32."""
    x = _as_float(values, field, 2)
    if x.shape[1] != contract.n_features:
        raise InsightError(
            field, f"shape (T, {contract.n_features}) {list(contract.feature_names)}", f"shape {x.shape}"
        )
    if not 1 <= x.shape[0] <= contract.max_tokens:
        raise InsightError(field, f"1 to max_tokens = {contract.max_tokens} tokens", x.shape[0])
    _finite(x, field)
    au, eu, ent, logp = x.T
    b = feature_bounds(contract)
    checks = (
        ("au", (au >= -_RANGE_SLACK) & (au <= b.au_max + _RANGE_SLACK),
         f">= 0 and <= {b.au_max:.4f} (log {MAX_VOCAB})"),
        ("eu", (eu > 0) & (eu <= 1 + _RANGE_SLACK), "in (0, 1]"),
        ("entropy", (ent >= -_RANGE_SLACK) & (ent <= b.entropy_max + _RANGE_SLACK),
         f">= 0 and <= {b.entropy_max:.4f} (log V)"),
        ("logp", (logp <= _RANGE_SLACK) & (logp >= b.logp_min), f"<= 0 and >= {b.logp_min:.6g}"),
    )
    for name, ok, expected in checks:
        if not ok.all():
            row = int(np.argmax(~ok))
            col = contract.feature_names.index(name)
            raise InsightError(f"{field}[{row}, {col}] ({name})", expected, float(x[row, col]))
    return x.astype(np.float32)
