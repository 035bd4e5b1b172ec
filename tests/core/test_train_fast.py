"""The fast training path computes the model's own function: packed feed-forward, batch tables,
mask dropout, chunked weak validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from insight_core.models import MaskDropout, ModelConfig, build_model, packed_step_logits, pad_steps
from insight_core.research.batches import BagTable, StepTable, augmented_bags, bag_indices, pad_bags
from insight_core.research.synthetic import synthetic_dataset
from insight_core.research.train import episode_logits

SMALL = ModelConfig(d_ff=128)

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/core/conftest.py


def _steps(n=12, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.normal(size=(int(rng.integers(2, 15)), 4)).astype(np.float32) for _ in range(n)]


@pytest.mark.parametrize("kind", ["strong", "weak"])
@pytest.mark.parametrize("layers", [1, 2])
def test_packed_logits_and_gradients_equal_the_models_own(kind, layers):
    torch.manual_seed(0)
    model = build_model(ModelConfig(kind=kind, d_ff=128, n_layers=layers)).eval()  # no dropout
    x, mask = pad_steps(_steps(n=20))  # three attention groups, the last one partial
    ref = model.step_logits(x, mask)
    ref.sum().backward()
    ref_grads = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    got = packed_step_logits(model, x, mask)
    got.sum().backward()
    assert torch.allclose(got, ref, atol=1e-5)
    for p, g in zip(model.parameters(), ref_grads):
        assert torch.allclose(p.grad, g, atol=1e-5)


def test_packed_dropout_draws_every_mask_from_the_seeded_stream():
    torch.manual_seed(0)
    model = build_model(ModelConfig(d_ff=128)).train()
    x, mask = pad_steps(_steps(n=20))
    ref = packed_step_logits(model, x, mask)  # no dropout object: no dropout, even in train mode
    assert torch.allclose(ref, model.eval().step_logits(x, mask), atol=1e-5)
    a, b = (packed_step_logits(model, x, mask, MaskDropout(5)) for _ in range(2))
    assert torch.equal(a, b) and not torch.allclose(a, ref, atol=1e-3)
    # each of the four dropouts (attention, after attention, feed-forward inner and output) moves
    # the output on its own, and all four draw from the stream: torch's generator is not used
    layer = model.enc.layers[0]
    names = ("attn", "dropout1", "dropout", "dropout2")
    for name in names:
        for other in names:
            p = 0.5 if other == name else 0.0
            if other == "attn":
                layer.self_attn.dropout = p
            else:
                getattr(layer, other).p = p
        state = torch.get_rng_state()
        got = packed_step_logits(model, x, mask, MaskDropout(5))
        assert torch.equal(torch.get_rng_state(), state), name
        assert not torch.allclose(got, ref, atol=1e-4), name


def test_step_table_slices_to_the_batch_longest_step():
    steps = _steps()
    table = StepTable(steps)
    idx = np.array([3, 0, 7])
    x, mask = table.take(idx)
    ref_x, ref_mask = pad_steps([steps[i] for i in idx])
    assert torch.equal(x, ref_x) and torch.equal(mask, ref_mask)


def test_bag_table_matches_the_weak_forward_layout():
    eps = list(synthetic_dataset(8, seed=1, steps=(3, 7), tokens=(4, 9), separation=0.5).episodes)
    bags = bag_indices(eps, 1, np.random.default_rng(0))
    same = augmented_bags(eps, 1, np.random.default_rng(0))
    assert all(eps[e] is ep and np.array_equal(i, j) for (e, i), (ep, j) in zip(bags, same, strict=True))
    model = build_model(ModelConfig(kind="weak", d_ff=128)).eval()
    batch = bags[:4]
    x, mask, step_mask, y = BagTable(eps).take(batch)
    ref_ep, ref_steps = model(*pad_bags([(eps[e], i) for e, i in batch])[:3])
    steps = torch.zeros(step_mask.shape).masked_scatter(step_mask, model.step_logits(x, mask))
    assert torch.allclose(steps[step_mask], ref_steps[step_mask], atol=1e-5)
    assert y.tolist() == [float(eps[e].outcome) for e, _ in batch]
    # whole episodes scored in one chunked pass give the forward's episode logits
    whole = [(e, np.arange(len(ep.steps))) for e, ep in enumerate(eps)]
    ref_whole, _ = model(*pad_bags([(eps[e], i) for e, i in whole])[:3])
    pooled, max_step = episode_logits(model, eps)
    assert np.allclose(pooled, ref_whole.detach().numpy(), atol=1e-5)
    assert np.all(max_step <= pooled + 1e-6)  # log-sum-exp pooling is at least the max


def test_mask_dropout_is_inverted_dropout_under_a_seed():
    x = torch.ones(400, 500)
    a, b = MaskDropout(3)(x, 0.1), MaskDropout(3)(x, 0.1)
    assert torch.equal(a, b)
    assert torch.unique(a).tolist() == pytest.approx([0.0, 1 / 0.9])
    assert abs(float((a == 0).float().mean()) - 0.1) < 0.005
    assert not torch.equal(a, MaskDropout(4)(x, 0.1))
    assert MaskDropout(0)(x, 0.0) is x


def test_bf16_feed_forward_trains_and_unknown_precision_is_refused():
    from insight_core.errors import InsightError
    from insight_core.research.train import train_model
    from insight_core.research.train_config import TrainConfig

    eps = list(synthetic_dataset(10, seed=4, steps=(4, 8), tokens=(6, 12), separation=0.5).episodes)
    r = train_model(eps, TrainConfig(max_epochs=2, model=SMALL, precision="bf16"), progress=False)
    assert all(torch.isfinite(p).all() and p.dtype == torch.float32 for p in r.model.parameters())
    x, mask = pad_steps(_steps())
    # in eval mode the bf16 block stays within bf16 rounding of the float32 function
    assert torch.allclose(
        packed_step_logits(r.model, x, mask, bf16_ff=True), r.model.step_logits(x, mask), atol=0.05
    )
    with pytest.raises(InsightError, match="precision"):
        TrainConfig(precision="fp16")


@pytest.mark.parametrize("native", [False, True])
def test_bf16_training_warns_only_without_native_bf16(native, monkeypatch, caplog):
    """bf16 autocast is emulated (10x slower, bench/train_speed.py) on a CPU without AMX or
    AVX512-BF16. MOCK: the CPU-flag query, since this machine's flags are fixed."""
    import insight_core.research.train as train
    from insight_core.research.train_config import TrainConfig

    monkeypatch.setattr(train, "has_bf16", lambda: native)
    eps = list(synthetic_dataset(6, seed=4, steps=(3, 5), tokens=(4, 8), separation=0.5).episodes)
    with caplog.at_level("WARNING", logger=train.__name__):
        train.train_model(eps, TrainConfig(max_epochs=1, model=SMALL, precision="bf16"), progress=False)
        train.train_model(eps, TrainConfig(max_epochs=1, model=SMALL), progress=False)  # fp32: never
    warned = [r for r in caplog.records if "emulated" in r.getMessage()]
    assert len(warned) == (0 if native else 1)
