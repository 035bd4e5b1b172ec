"""Context across steps (`--context previous`): the inputs, training both models, the checkpoint
format (tests/server/test_context_serving.py serves such a model)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from insight_core.checkpoint import CheckpointMeta, load_checkpoint, model_version, read_meta, save_checkpoint
from insight_core.context import with_step_context
from insight_core.model_config import ModelConfig
from insight_core.models import build_model
from insight_core.research.batches import episode_inputs
from insight_core.research.synthetic import synthetic_dataset
from insight_core.research.train import step_logits, train_model
from insight_core.research.train_config import TrainConfig

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/core/conftest.py


def test_each_step_reads_the_previous_step_and_the_mean_of_all_earlier_ones():
    rng = np.random.default_rng(0)
    steps = [rng.normal(size=(n, 4)).astype(np.float32) for n in (3, 5, 2, 4)]
    out = with_step_context(steps)
    means = [s.mean(axis=0) for s in steps]
    assert [o.shape for o in out] == [(3, 13), (5, 13), (2, 13), (4, 13)]
    for t, (o, s) in enumerate(zip(out, steps)):
        np.testing.assert_array_equal(o[:, :4], s)  # the step's own features, untouched
        assert (o[:, 4:] == o[0, 4:]).all()  # the context is the same for every token
        if t == 0:
            assert not o[0, 4:].any()
            continue
        np.testing.assert_allclose(o[0, 4:8], means[t - 1], rtol=1e-6)
        np.testing.assert_allclose(o[0, 8:12], np.mean(means[:t], axis=0), rtol=1e-6, atol=1e-7)
        assert o[0, 12] == 1.0


@pytest.mark.parametrize("kind", ["strong", "weak"])
def test_a_context_model_trains_round_trips_and_reads_earlier_steps(tmp_path: Path, kind: str):
    data = synthetic_dataset(12, seed=1, steps=(4, 7), tokens=(5, 12), prefix="c")
    model_config = ModelConfig(kind=kind, d_ff=64, context="previous")
    config = TrainConfig(supervision=kind, max_epochs=2, patience=2, model=model_config)
    result = train_model(list(data.episodes), config, progress=False)
    meta = CheckpointMeta(model_config, data.contract, result.threshold)
    save_checkpoint(tmp_path / "ctx", result.model, meta)
    model, meta = load_checkpoint(tmp_path / "ctx")
    assert meta.model.context == "previous"
    assert json.loads((tmp_path / "ctx" / "insight.json").read_text())["model"]["context"] == "previous"
    ep = data.episodes[0]
    inputs = episode_inputs(ep, "previous")
    np.testing.assert_array_equal(step_logits(model, inputs), step_logits(result.model, inputs))
    # a step's score moves with the previous step's features, not only with its own
    first = dataclasses.replace(ep.steps[0], features=ep.steps[0].features + 1)
    changed = dataclasses.replace(ep, steps=(first, *ep.steps[1:]))
    moved = step_logits(model, episode_inputs(changed, "previous"))
    assert not np.isclose(moved[1], step_logits(model, inputs)[1])


def test_a_model_without_context_keeps_its_insight_json_and_version(tmp_path: Path):
    """The option postdates format_version 1: a model without it is written and versioned as
    before. The fixture is the insight.json of the model shipped before the option existed
    (`strong-d3dd86d7cc13`, its weights not kept here: the version hashes their SHA-256)."""
    before = Path(__file__).parent / "data" / "model_before_context"
    doc = json.loads((before / "insight.json").read_text())
    assert "context" not in doc["model"]
    meta, sha = read_meta(before)
    assert meta.model.context == "none" and model_version(meta, sha) == "strong-d3dd86d7cc13"
    save_checkpoint(tmp_path / "again", build_model(meta.model), meta)
    again = json.loads((tmp_path / "again" / "insight.json").read_text())
    assert again["model"] == doc["model"]
    assert model_version(dataclasses.replace(meta, model=dataclasses.replace(meta.model, context="previous")),
                         sha) != model_version(meta, sha)


def test_fold_models_saved_before_the_option_are_still_reused():
    """`--models-from` matches a saved model by its training key: the key of a recipe without
    context is the one computed before the option existed (the release recipe, no episodes)."""
    from insight_core.research.fold_store import training_key

    key = training_key("insight-strong", TrainConfig(), [], [])
    assert key == "097339de574d632a0e9bb1932908996b83ed6e9c476d43c372bdcf29d07c4935"
    context = TrainConfig(model=ModelConfig(context="previous"))
    assert training_key("insight-strong", context, [], []) != key
