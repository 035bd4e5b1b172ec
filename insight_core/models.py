"""INSIGHT's help-trigger classifiers, built exactly as the official release builds them.

Strong model (`StepScorer`, keys `proj.*`, `pos.pe`, `enc.layers.0.*`, `v.*`, `w.weight`,
`head.0.*`, `head.2.*`; 285,697 parameters at the defaults): one step's token features -> one
logit. Weak model (`EpisodeScorer`, keys `token_enc.*` and `head.*`): the same encoder and head per
step, step logits pooled into an episode logit (multiple-instance learning).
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
