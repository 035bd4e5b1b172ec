"""Resource bounds, each with its error: ids and task, the episode state's size, checkpoint sizes before
allocation, status-message length; and a model version that changes with anything that changes
decisions."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from insight_client.payload import features_request, float_array
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_core.checkpoint import MAX_MODEL_BYTES, META_FILE, model_version, read_meta
from insight_core.errors import CheckpointError, InsightError
from insight_core.scoring import Scorer
from insight_server import wire
from insight_server.errors import MAX_MESSAGE_CHARS, StateInvalid, classify
from insight_server.payload import MAX_TASK_BYTES

from .conftest import write_checkpoint


def test_a_state_over_its_bound_is_refused_before_any_parsing():
    from insight_server.episode_state import MAX_STATE_BYTES, StateKeys

    keys = StateKeys(b"k" * 32)
    with pytest.raises(StateInvalid) as info:
        keys.open(b"\x01" * (MAX_STATE_BYTES + 1), "r", "e", 1)
    f = classify(info.value)
    assert (f.code, f.reason) == ("INVALID_ARGUMENT", "state_invalid")
    assert f.message.startswith("episode_state: expected") and f"{MAX_STATE_BYTES + 1} bytes" in f.message


@pytest.mark.parametrize(("field", "change", "expected"), [
    ("robot_id", {"robot_id": "r" * 129}, "1-128 characters"),  # ids: Zenoh key segments
    ("episode_id", {"episode_id": "e/1"}, "1-128 characters"),
    ("task", {"task": "t" * (MAX_TASK_BYTES + 1)}, f"at most {MAX_TASK_BYTES} bytes"),
    ("task", {"task": "\u00e9" * (MAX_TASK_BYTES // 2 + 1)}, "bytes of UTF-8"),  # counted in bytes
])
def test_id_and_task_lengths(field, change, expected):
    req = features_request(np.tile([[0.5, 0.5, 1.0, -0.5]], (4, 1)), "r", "e", 0)
    for k, v in change.items():
        setattr(req, k, v)
    with pytest.raises(InsightError) as info:
        wire.step_from_proto(req)
    assert info.value.field == field and expected in str(info.value)


def test_a_huge_shape_gives_a_short_status_message():
    req = pb.StepRequest(robot_id="r", episode_id="e")
    req.features.values.CopyFrom(pb.FloatArray(shape=[1] * 100_000, dtype=pb.DTYPE_FLOAT32, data=b""))
    with pytest.raises(InsightError) as info:
        wire.step_from_proto(req)
    f = classify(info.value)
    assert f.code == "INVALID_ARGUMENT" and len(f.message) < 200
    assert f.message == ("features.values.shape: expected 2 dimensions, got 100000 dimensions "
                         "[1, 1, 1, 1, 1, 1, 1, 1, ...]")


def test_any_long_message_is_cut_for_the_client():
    f = classify(InsightError("task", "something short", "x" * 300_000))
    assert len(f.message) <= MAX_MESSAGE_CHARS and f.message.startswith("task: expected something short")
    assert "more characters]" in f.message


def _edit_meta(folder, **model):
    doc = json.loads((folder / META_FILE).read_text())
    doc["model"].update(model)
    (folder / META_FILE).write_text(json.dumps(doc))


@pytest.mark.parametrize(("model", "field"), [
    ({"max_positions": 50_000_000}, "max_positions"),  # the reload that ate 13.6 GB
    ({"d_ff": 10**9}, "d_ff"),
    ({"n_layers": 10**6}, "n_layers"),
    ({"d_model": 4096, "n_heads": 64, "d_ff": 65536, "n_layers": 48}, "model"),  # each ok, together huge
])
def test_checkpoint_sizes_are_checked_before_allocation(tmp_path, model, field):
    folder = write_checkpoint(tmp_path / "big", 0)
    _edit_meta(folder, **model)
    with pytest.raises(CheckpointError) as info:
        read_meta(folder)  # raises before any tensor exists
    assert field in info.value.field
    if field == "model":
        assert str(MAX_MODEL_BYTES) in str(info.value)


def test_oversized_weights_file_is_refused_before_reading(tmp_path):
    folder = write_checkpoint(tmp_path / "w", 0)
    with open(folder / "model.safetensors", "ab") as fh:
        fh.truncate(8 << 20)  # sparse: 8 MiB for a 2 MiB model
    with pytest.raises(CheckpointError, match="at most"):
        Scorer.from_checkpoint(folder)


def test_model_version_covers_weights_config_contract_and_threshold(tmp_path):
    meta, sha = read_meta(write_checkpoint(tmp_path / "v", 0))
    v = model_version(meta, sha)
    assert v.startswith("strong-") and v == model_version(meta, sha)
    replace = dataclasses.replace
    changed = [
        model_version(meta, "0" * 64),
        model_version(replace(meta, threshold=replace(meta.threshold, value=0.7)), sha),
        model_version(replace(meta, contract=meta.contract.replace(head_trim=2)), sha),
        model_version(replace(meta, model=replace(meta.model, lse_lambda=3.0)), sha),
    ]
    assert len({v, *changed}) == 5
    assert model_version(meta, sha, "bf16") == v + "+bf16"


def test_float_array_helper_still_roundtrips():
    a = np.arange(8, dtype=np.float32).reshape(2, 4)
    np.testing.assert_array_equal(wire.decode_array(float_array(a), "x", 2), a)


def test_huge_shape_over_grpc_is_a_refusal_not_resource_exhausted(served):
    """The issue's case: a 300 KB status message overflowed gRPC's metadata limit, so the client
    saw RESOURCE_EXHAUSTED and took its fail-safe instead of the refusal."""
    from insight_client.grpc_client import HelpClient

    req = pb.StepRequest(robot_id="r", episode_id="e-huge")
    req.features.values.CopyFrom(pb.FloatArray(shape=[1] * 100_000, dtype=pb.DTYPE_FLOAT32, data=b""))
    with HelpClient(served.address, deadline_s=5.0) as c:
        d = c.decide(req)
    assert d.help and d.reason == "rejected" and d.source == "sidecar"
    assert d.error.startswith("INVALID_ARGUMENT") and "100000 dimensions" in d.error


def test_oversized_reload_fails_counted_and_the_old_model_keeps_serving(tmp_path):
    from prometheus_client import CollectorRegistry

    from insight_server.model_holder import ModelHolder
    from insight_server.prometheus import Metrics

    folder = write_checkpoint(tmp_path / "live", 0)
    registry = CollectorRegistry()
    holder = ModelHolder(Scorer.from_checkpoint(folder), folder, Metrics(registry))
    before = holder.current.version
    _edit_meta(folder, max_positions=50_000_000)
    result = holder.reload()
    assert not result.reloaded and result.version == before and "max_positions" in result.error
    assert registry.get_sample_value("insight_model_reloads_total", {"result": "failure"}) == 1
