"""The autoregressive action-token policy: a small causal transformer shaped like pi0-FAST's output.

Vocabulary: the FAST tokenizer's ids `0 .. F-1`, then six special ids. A step's generated text is
`PREFIX_0 PREFIX_1 PREFIX_2 <FAST tokens> BAR EOS` (pi0-FAST's `"Action: " ... "|" <eos>`), so the
default feature contract's trim of 3 head and 2 tail tokens leaves exactly the FAST tokens.
The sequence the transformer reads is `[context] BOS <generated so far>`, where the context
token embeds the (normalised) observation plus the task.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from insight_core.errors import InsightError

N_SPECIAL = 6  # PREFIX_0..2, BAR, EOS, BOS
N_HEAD_TOKENS = 3  # the prefix, always generated first
MIN_NEW_TOKENS = 6  # EOS is masked before this many tokens: prefix + >= 1 action token + BAR


@dataclass(frozen=True)
class PolicyConfig:
    """Shape of the policy network."""

    # FAST tokenizer vocabulary size F (ids 0..F-1).
    fast_vocab: int
    # Observation size (Meta-World state: 39).
    obs_dim: int = 39
    # Number of training tasks (the task id embedding).
    n_tasks: int = 4
    # Transformer width.
    d_model: int = 128
    # Attention heads.
    n_heads: int = 4
    # Transformer layers.
    n_layers: int = 3
    # Feed-forward width.
    d_ff: int = 512
    # Dropout during training.
    dropout: float = 0.1
    # Most FAST tokens one step may generate before it is cut off (and flagged malformed).
    max_fast_tokens: int = 48
    # Actions of each decoded chunk a step executes before the policy is queried again (openpi's
    # `replan_steps`); 0 executes the whole chunk (the default build).
    execute_steps: int = 0
    # Greedy decoding with a key/value cache (one position per new token) instead of re-running the
    # whole sequence for every token: the same model, logits equal up to float rounding.
    cached_decoding: bool = False

    def __post_init__(self) -> None:
        for name in ("fast_vocab", "obs_dim", "n_tasks", "d_model", "n_heads", "n_layers", "d_ff",
                     "max_fast_tokens"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InsightError(name, "an integer >= 1", value)
        steps = self.execute_steps
        if not isinstance(steps, int) or isinstance(steps, bool) or steps < 0:
            raise InsightError("execute_steps", "an integer >= 0 (0: the whole chunk)", self.execute_steps)
        if not isinstance(self.cached_decoding, bool):
            raise InsightError("cached_decoding", "true or false", self.cached_decoding)
        if self.d_model % self.n_heads:
            raise InsightError("d_model", f"a multiple of n_heads = {self.n_heads}", self.d_model)
        if not 0 <= self.dropout < 1:
            raise InsightError("dropout", "a number in [0, 1)", self.dropout)

    # Special ids follow the FAST ids.
    @property
    def prefix_ids(self) -> tuple[int, int, int]:
        return (self.fast_vocab, self.fast_vocab + 1, self.fast_vocab + 2)

    @property
    def bar_id(self) -> int:
        return self.fast_vocab + 3

    @property
    def eos_id(self) -> int:
        return self.fast_vocab + 4

    @property
    def bos_id(self) -> int:
        return self.fast_vocab + 5

    @property
    def vocab_size(self) -> int:
        return self.fast_vocab + N_SPECIAL

    @property
    def max_new_tokens(self) -> int:
        return N_HEAD_TOKENS + self.max_fast_tokens + 2

    def target(self, fast_ids: list[int]) -> list[int]:
        """The full generated sequence for some FAST ids."""
        return [*self.prefix_ids, *fast_ids, self.bar_id, self.eos_id]


class ActionTokenPolicy(nn.Module):
    """Causal transformer over `[context] BOS tokens...` -> next-token logits `(B, L, V)`."""

    def __init__(self, config: PolicyConfig):
        super().__init__()
        c = config
        self.config = c
        # Observation normalisation, fitted on the demonstrations (saved with the weights).
        self.register_buffer("obs_mean", torch.zeros(c.obs_dim))
        self.register_buffer("obs_std", torch.ones(c.obs_dim))
        self.obs_proj = nn.Sequential(nn.Linear(c.obs_dim, c.d_model), nn.GELU(),
                                      nn.Linear(c.d_model, c.d_model))
        self.task_emb = nn.Embedding(c.n_tasks, c.d_model)
        self.tok_emb = nn.Embedding(c.vocab_size, c.d_model)
        self.pos_emb = nn.Embedding(2 + c.max_new_tokens, c.d_model)
        layer = nn.TransformerEncoderLayer(c.d_model, c.n_heads, c.d_ff, c.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, c.n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(c.d_model)
        self.lm_head = nn.Linear(c.d_model, c.vocab_size, bias=False)

    def forward(self, obs: torch.Tensor, task: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """obs (B, O), task (B,), tokens (B, L) starting with BOS -> logits (B, L, V).

        Position i of the output predicts token i + 1 of the generated sequence (position 0,
        reading BOS, predicts the first prefix token).
        """
        b, length = tokens.shape
        ctx = self.obs_proj((obs - self.obs_mean) / self.obs_std) + self.task_emb(task)  # (B, D)
        x = torch.cat([ctx[:, None, :], self.tok_emb(tokens)], dim=1)  # (B, 1 + L, D)
        x = x + self.pos_emb(torch.arange(1 + length, device=tokens.device))[None]
        mask = nn.Transformer.generate_square_subsequent_mask(1 + length, device=tokens.device)
        h = self.norm(self.blocks(x, mask=mask, is_causal=True))  # (B, 1 + L, D)
        return self.lm_head(h[:, 1:, :])  # (B, L, V): drop the context position

    @torch.no_grad()
    def generate(self, obs: torch.Tensor, task: torch.Tensor) -> tuple[list[int], torch.Tensor]:
        """Greedy decoding of one step for one observation `(O,)`.

        Returns the generated ids and the logits each was chosen from, `(T, V)` float32, over the
        full vocabulary (BOS, and EOS before MIN_NEW_TOKENS, are masked to -inf there).
        """
        c = self.config
        if c.cached_decoding:
            return self._generate_cached(obs, task)
        tokens = torch.tensor([[c.bos_id]], dtype=torch.long)
        out_ids, out_logits = [], []
        for step in range(c.max_new_tokens):
            z = self(obs[None], task.reshape(1), tokens)[0, -1].clone()  # (V,)
            nxt = self._pick(z, step)
            out_ids.append(nxt)
            out_logits.append(z)
            if nxt == c.eos_id:
                break
            tokens = torch.cat([tokens, torch.tensor([[nxt]])], dim=1)
        return out_ids, torch.stack(out_logits)

    def _pick(self, z: torch.Tensor, step: int) -> int:
        """The greedy token from step `step`'s logits `z (V,)`, masked in place: never BOS, and no
        EOS before MIN_NEW_TOKENS."""
        z[self.config.bos_id] = float("-inf")
        if step < MIN_NEW_TOKENS - 1:
            z[self.config.eos_id] = float("-inf")
        return int(torch.argmax(z))

    # -- cached decoding (PolicyConfig.cached_decoding) --------------------------------------------
    def _attend(self, x: torch.Tensor, cache: list) -> torch.Tensor:
        """New positions `x (n, D)` through every block, extending each block's key/value cache.

        The blocks are `nn.TransformerEncoderLayer`s (pre-norm, GELU) in eval mode, written out
        so that keys and values are computed once per position. A first call with n > 1 (no
        cache yet) is causal within itself; later calls add one position that sees them all.
        """
        n, d = x.shape
        heads = self.config.n_heads
        for i, layer in enumerate(self.blocks.layers):
            attn = layer.self_attn
            qkv = nn.functional.linear(layer.norm1(x), attn.in_proj_weight, attn.in_proj_bias)  # (n, 3D)
            q, k, v = qkv.view(n, 3, heads, d // heads).permute(1, 2, 0, 3)  # each (H, n, D/H)
            if cache[i] is not None:
                k = torch.cat([cache[i][0], k], dim=1)
                v = torch.cat([cache[i][1], v], dim=1)
            cache[i] = (k, v)
            o = nn.functional.scaled_dot_product_attention(q, k, v, is_causal=n > 1)  # (H, n, D/H)
            x = x + attn.out_proj(o.transpose(0, 1).reshape(n, d))
            x = x + layer.linear2(nn.functional.gelu(layer.linear1(layer.norm2(x))))
        return x

    @torch.no_grad()
    def _generate_cached(self, obs: torch.Tensor, task: torch.Tensor) -> tuple[list[int], torch.Tensor]:
        c = self.config
        if self.training:
            raise InsightError("policy", "eval mode for cached decoding", "training mode")
        ctx = self.obs_proj((obs - self.obs_mean) / self.obs_std) + self.task_emb(task.reshape(()))  # (D,)
        x = torch.stack([ctx, self.tok_emb.weight[c.bos_id]]) + self.pos_emb.weight[:2]  # (2, D)
        cache: list = [None] * len(self.blocks.layers)
        out_ids, out_logits = [], []
        for step in range(c.max_new_tokens):
            h = self._attend(x, cache)[-1]  # (D,)
            z = self.lm_head(self.norm(h)).clone()  # (V,)
            nxt = self._pick(z, step)
            out_ids.append(nxt)
            out_logits.append(z)
            if nxt == c.eos_id:
                break
            x = (self.tok_emb.weight[nxt] + self.pos_emb.weight[2 + step])[None]  # (1, D)
        return out_ids, torch.stack(out_logits)
