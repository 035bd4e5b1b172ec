"""Both INSIGHT models: parameter counts, official state-dict keys, masking, pooling formulas."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from insight_core.errors import InsightError
from insight_core.models import (
    EpisodeScorer,
    ModelConfig,
    StepScorer,
    build_model,
    count_parameters,
    pad_steps,
    pool_episode,
)

LAYER_KEYS = [
    "self_attn.in_proj_weight",
    "self_attn.in_proj_bias",
    "self_attn.out_proj.weight",
    "self_attn.out_proj.bias",
    "linear1.weight",
    "linear1.bias",
    "linear2.weight",
    "linear2.bias",
    "norm1.weight",
    "norm1.bias",
    "norm2.weight",
    "norm2.bias",
]
ENCODER_KEYS = (
    ["proj.weight", "proj.bias", "pos.pe"]
    + [f"enc.layers.0.{k}" for k in LAYER_KEYS]
    + ["v.weight", "v.bias", "w.weight"]
)
HEAD_KEYS = ["head.0.weight", "head.0.bias", "head.2.weight", "head.2.bias"]


def test_strong_model_matches_official_release() -> None:
    model = build_model(ModelConfig())
    assert isinstance(model, StepScorer)
    assert count_parameters(model) == 285_697
    assert list(model.state_dict()) == ENCODER_KEYS + HEAD_KEYS
    assert model.state_dict()["pos.pe"].shape == (1, 4096, 64)


def test_weak_model_matches_official_release() -> None:
    model = build_model(ModelConfig(kind="weak"))
    assert isinstance(model, EpisodeScorer)
    assert count_parameters(model) == 285_697  # the same encoder and head; pooling has no weights
    assert list(model.state_dict()) == [f"token_enc.{k}" for k in ENCODER_KEYS] + HEAD_KEYS


def test_padding_does_not_change_a_steps_logit() -> None:
    torch.manual_seed(0)
    model = build_model(ModelConfig()).eval()
    rng = np.random.default_rng(0)
    steps = [rng.normal(size=(n, 4)).astype(np.float32) for n in (1, 7, 40, 256)]
    batched = model.step_logits(*pad_steps(steps))
    single = torch.cat([model.step_logits(*pad_steps([s])) for s in steps])
    torch.testing.assert_close(batched, single, atol=1e-5, rtol=1e-5)


def test_weak_model_step_logits_are_the_episodes_steps() -> None:
    torch.manual_seed(1)
    model = build_model(ModelConfig(kind="weak")).eval()
    x = torch.randn(2, 3, 6, 4)
    token_mask = torch.ones(2, 3, 6, dtype=torch.bool)
    token_mask[0, 1, 4:] = False
    step_mask = torch.tensor([[True, True, False], [True, True, True]])
    episode, steps = model(x, token_mask, step_mask)
    direct = model.step_logits(x[0, :2], token_mask[0, :2])
    torch.testing.assert_close(steps[0, :2], direct, atol=1e-6, rtol=1e-6)
    manual = torch.logsumexp(6.0 * steps[0, :2], 0) / 6.0
    torch.testing.assert_close(episode[0], manual, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize(
    ("pooling", "expected"),
    [
        # log-sum-exp with lambda = 6 over the unmasked steps
        ("lse", lambda z: np.log(np.exp(6 * z).sum()) / 6),
        # the most failure-indicative step
        ("max", lambda z: z.max()),
        # P = 1 - prod(1 - sigmoid(l)), as a logit
        ("noisy_or", lambda z: (lambda p: np.log(p / (1 - p)))(1 - np.prod(1 - 1 / (1 + np.exp(-z))))),
    ],
)
def test_pooling_formulas(pooling: str, expected) -> None:
    logits = torch.tensor([[-2.0, 0.3, 1.5, 99.0]], dtype=torch.float64)
    mask = torch.tensor([[True, True, True, False]])
    got = pool_episode(logits, mask, ModelConfig(kind="weak", pooling=pooling))
    np.testing.assert_allclose(got.item(), expected(logits[0, :3].numpy()), rtol=1e-6)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("kind", "medium"),
        ("pooling", "mean"),
        ("d_model", 66),
        ("n_layers", 0),
        ("dropout", 1.5),
        ("lse_lambda", 0.0),
    ],
)
def test_config_validation(field: str, value: object) -> None:
    with pytest.raises(InsightError, match=field):
        ModelConfig(**{field: value})
