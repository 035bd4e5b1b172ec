"""INSIGHT's help-trigger classifiers, built exactly as the official release builds them.

Strong model (`StepScorer`, keys `proj.*`, `pos.pe`, `enc.layers.0.*`, `v.*`, `w.weight`,
`head.0.*`, `head.2.*`; 285,697 parameters at the defaults): one step's token features -> one
logit. Weak model (`EpisodeScorer`, keys `token_enc.*` and `head.*`): the same encoder and head per
step, step logits pooled into an episode logit (multiple-instance learning).

`packed_step_logits` is the same function of the real tokens, run packed (training's fast path,
`insight_core.research.train`): each encoder layer on the real tokens only, attention in groups of
steps of similar length, every dropout mask from one seeded numpy stream (`MaskDropout`). It lives
beside the forward it must equal (tests check equal logits and gradients).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from insight_core.errors import InsightError
from insight_core.model_config import ModelConfig


class SinusoidalPositions(nn.Module):
    """Fixed sin/cos positional encoding, stored as the buffer `pe` of shape (1, P, D)."""

    def __init__(self, d_model: int, max_positions: int):
        super().__init__()
        pos = torch.arange(max_positions, dtype=torch.float32)[:, None]  # (P, 1)
        freq = torch.exp(torch.arange(0, d_model, 2, dtype=torch.float32) * (-math.log(10000.0) / d_model))
        pe = torch.zeros(max_positions, d_model)  # (P, D)
        pe[:, 0::2] = torch.sin(pos * freq)
        pe[:, 1::2] = torch.cos(pos * freq)
        self.register_buffer("pe", pe[None])  # (1, P, D)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return h + self.pe[:, : h.shape[1]]  # (N, T, D)


def _head(config: ModelConfig) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(config.d_model, config.head_hidden), nn.ReLU(), nn.Linear(config.head_hidden, 1)
    )


class TokenEncoder(nn.Module):
    """Token features (N, T, F) -> one pooled step embedding (N, D)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.proj = nn.Linear(config.input_width, config.d_model)
        self.pos = SinusoidalPositions(config.d_model, config.max_positions)
        layer = nn.TransformerEncoderLayer(
            config.d_model, config.n_heads, config.d_ff, config.dropout, batch_first=True
        )
        # No nested-tensor fast path: padded and unpadded steps give the same numbers.
        self.enc = nn.TransformerEncoder(layer, config.n_layers, enable_nested_tensor=False)
        self.v = nn.Linear(config.d_model, config.pool_hidden)
        self.w = nn.Linear(config.pool_hidden, 1, bias=False)

    def encode(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """x (N, T, F) float, mask (N, T) bool with True on real tokens -> (N, D)."""
        h = self.pos(self.proj(x))  # (N, T, D)
        h = self.enc(h, src_key_padding_mask=~mask)  # (N, T, D)
        score = self.w(torch.tanh(self.v(h)))[..., 0]  # (N, T)
        attn = torch.softmax(score.masked_fill(~mask, float("-inf")), dim=1)  # (N, T)
        return (attn[..., None] * h).sum(dim=1)  # (N, D)


class StepScorer(TokenEncoder):
    """Strong model: one help logit per step."""

    def __init__(self, config: ModelConfig):
        super().__init__(config)
        self.head = _head(config)

    def step_logits(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return self.head(self.encode(x, mask))[:, 0]  # (N,)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return self.step_logits(x, mask)


class EpisodeScorer(nn.Module):
    """Weak model: step logits from the shared encoder and head, pooled per episode."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.token_enc = TokenEncoder(config)
        self.head = _head(config)

    def step_logits(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Step-level logits before pooling: x (N, T, F), mask (N, T) -> (N,)."""
        return self.head(self.token_enc.encode(x, mask))[:, 0]

    def forward(
        self, x: torch.Tensor, token_mask: torch.Tensor, step_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, S, T, F), token_mask (B, S, T), step_mask (B, S) -> episode (B,), steps (B, S)."""
        b, s, t, f = x.shape
        flat = step_mask.reshape(b * s)  # (B*S,)
        logits = x.new_zeros(b * s)
        logits[flat] = self.step_logits(x.reshape(b * s, t, f)[flat], token_mask.reshape(b * s, t)[flat])
        steps = logits.reshape(b, s)  # (B, S)
        return pool_episode(steps, step_mask, self.config), steps


def pool_episode(step_logits: torch.Tensor, step_mask: torch.Tensor, config: ModelConfig) -> torch.Tensor:
    """Episode logit (B,) from step logits (B, S) over the steps where step_mask is True."""
    if config.pooling == "lse":
        lam = config.lse_lambda
        masked = (lam * step_logits).masked_fill(~step_mask, float("-inf"))
        return torch.logsumexp(masked, dim=1) / lam
    if config.pooling == "max":
        return step_logits.masked_fill(~step_mask, float("-inf")).amax(dim=1)
    # noisy-OR: P(episode) = 1 - prod(1 - sigmoid(l)); returned as a logit, stably.
    log_none = -(nn.functional.softplus(step_logits) * step_mask).sum(dim=1)  # log prod(1 - p)
    log_none = log_none.clamp(max=-1e-7)
    return torch.log(-torch.expm1(log_none)) - log_none


def build_model(config: ModelConfig) -> StepScorer | EpisodeScorer:
    return StepScorer(config) if config.kind == "strong" else EpisodeScorer(config)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def pad_steps(steps: Sequence[np.ndarray], n_features: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    """Variable-length steps [(T_i, F)] -> padded x (N, T_max, F) float32 and mask (N, T_max)."""
    if not steps:
        raise InsightError("steps", "at least one step", "none")
    t_max = max(s.shape[0] for s in steps)
    x = np.zeros((len(steps), t_max, n_features), dtype=np.float32)
    mask = np.zeros((len(steps), t_max), dtype=bool)
    for i, s in enumerate(steps):
        x[i, : s.shape[0]] = s
        mask[i, : s.shape[0]] = True
    return torch.from_numpy(x), torch.from_numpy(mask)


class MaskDropout:
    """Inverted dropout with masks drawn from a numpy PCG64 stream (about 3x cheaper per element
    than torch's CPU Bernoulli, which dominated a training step): zero with probability `p`,
    scale the rest by 1 / (1 - p), as `nn.Dropout` does."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng([seed, 1])

    def __call__(self, x: torch.Tensor, p: float) -> torch.Tensor:
        if p == 0.0:
            return x
        keep = torch.from_numpy(self.rng.random(x.shape, dtype=np.float32))
        return x * keep.ge_(p).mul_(1.0 / (1.0 - p)).to(x.dtype)


ATTENTION_GROUP = 8  # steps per attention call, by length (measured: 4-8 best at batch 16)


def _packed_attention(
    attn: torch.nn.MultiheadAttention, rows: torch.Tensor, lengths: np.ndarray, dropout: MaskDropout | None
) -> torch.Tensor:
    """`attn(h, h, h, key_padding_mask=pad)` on the real tokens `rows` (n_real, D), which are the
    steps' tokens back to back (step i has `lengths[i]`), as (n_real, D).

    The steps are sorted by length and attended in groups of `ATTENTION_GROUP`, each padded to its
    own longest step, so that padding costs little; with `dropout`, the attention probabilities'
    dropout mask comes from it."""
    n, width = rows.shape
    heads = attn.num_heads
    qkv = torch.nn.functional.linear(rows, attn.in_proj_weight, attn.in_proj_bias)  # (n, 3D)
    qkv = torch.cat([qkv, qkv.new_zeros(1, 3 * width)])  # row n: padding
    starts = np.cumsum(lengths) - lengths
    order = np.argsort(lengths, kind="stable")
    outs, placed = [], []
    for i in range(0, order.size, ATTENTION_GROUP):
        group = order[i : i + ATTENTION_GROUP]
        t = int(lengths[group].max())
        real = np.arange(t)[None, :] < lengths[group][:, None]  # (G, t)
        idx = np.where(real, starts[group][:, None] + np.arange(t)[None, :], n)
        q, k, v = qkv[torch.from_numpy(idx)].view(group.size, t, 3, heads, -1).permute(2, 0, 3, 1, 4)
        score = (q @ k.transpose(-1, -2)) * q.shape[-1] ** -0.5  # (G, H, t, t)
        prob = torch.softmax(score.masked_fill(torch.from_numpy(~real)[:, None, None, :], float("-inf")), -1)
        if dropout is not None:
            prob = dropout(prob, attn.dropout)
        out = (prob @ v).transpose(1, 2).reshape(group.size, t, width)
        outs.append(out[torch.from_numpy(real)])
        placed.append(idx[real])
    back = np.empty(n, dtype=np.int64)
    back[np.concatenate(placed)] = np.arange(n)
    return attn.out_proj(torch.cat(outs)[torch.from_numpy(back)])


def packed_step_logits(
    model: StepScorer | EpisodeScorer,
    x: torch.Tensor,
    mask: torch.Tensor,
    dropout: MaskDropout | None = None,
    bf16_ff: bool = False,
) -> torch.Tensor:
    """`model.step_logits(x, mask)` (N,), with each encoder layer run on the real tokens only.

    Same function of the real tokens as the model's own forward (padded positions are never
    attended to nor pooled; tests check equal logits and gradients), using the layer's own
    weights and norms: projections, feed-forward and norms on the real tokens packed back to back,
    attention in length groups (`_packed_attention`). With `dropout` (training), every dropout of
    the layer (attention probabilities, after attention, the feed-forward's inner and output
    ones) draws its mask from it, with the layer's probabilities; without, none is applied.
    `bf16_ff` runs the feed-forward blocks (most of the arithmetic) under bfloat16 CPU autocast;
    weights, gradients and everything else stay float32. Falls back to `model.step_logits` for a
    pre-norm or final-norm encoder.
    """
    enc = model.token_enc if isinstance(model, EpisodeScorer) else model
    layers = enc.enc.layers
    if enc.enc.norm is not None or any(layer.norm_first for layer in layers):
        return model.step_logits(x, mask)

    def drop(t: torch.Tensor, p: float) -> torch.Tensor:
        return dropout(t, p) if dropout is not None else t

    h = enc.pos(enc.proj(x))  # (N, T, D)
    lengths = mask.sum(dim=1).numpy()
    real = h[mask]  # (n_real, D), step by step
    for layer in layers:
        att = _packed_attention(layer.self_attn, real, lengths, dropout)
        real = layer.norm1(real + drop(att, layer.dropout1.p))
        rows = real
        if bf16_ff:  # whole blocks of 32 rows: few distinct shapes, so oneDNN reuses its kernels
            rows = torch.nn.functional.pad(real, (0, 0, 0, -real.shape[0] % 32))
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16_ff):
            inner = drop(layer.activation(layer.linear1(rows)), layer.dropout.p)  # (rows, d_ff)
            ff = drop(layer.linear2(inner), layer.dropout2.p)
        real = layer.norm2(real + ff[: real.shape[0]].float())
    h = torch.zeros_like(h).masked_scatter(mask[..., None], real)
    score = enc.w(torch.tanh(enc.v(h)))[..., 0]  # (N, T)
    attn = torch.softmax(score.masked_fill(~mask, float("-inf")), dim=1)
    return model.head((attn[..., None] * h).sum(dim=1))[:, 0]
