"""Checkpoints: safetensors + JSON round trips, official imports, and refusal of bad files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from insight_core.checkpoint import (
    CheckpointMeta,
    Provenance,
    Threshold,
    load_checkpoint,
    read_meta,
    save_checkpoint,
)
from insight_core.errors import CheckpointError, InsightError
from insight_core.models import ModelConfig, build_model, pad_steps
from insight_core.official import import_official


@pytest.fixture
def strong(tmp_path: Path) -> Path:
    torch.manual_seed(0)
    model = build_model(ModelConfig())
    meta = CheckpointMeta(model=model.config, provenance=Provenance(source="test", seed=0))
    return save_checkpoint(tmp_path / "ckpt", model, meta)


def test_round_trip_reproduces_logits(strong: Path) -> None:
    torch.manual_seed(0)
    original = build_model(ModelConfig()).eval()
    loaded, meta = load_checkpoint(strong)
    x, mask = pad_steps([np.random.default_rng(0).normal(size=(n, 4)).astype(np.float32) for n in (3, 9)])
    torch.testing.assert_close(loaded.step_logits(x, mask), original.step_logits(x, mask), atol=0, rtol=0)
    assert meta.threshold == Threshold(0.5, "probability")
    assert meta.provenance.seed == 0
    doc = json.loads((strong / "insight.json").read_text())
    assert doc["format_version"] == 1 and doc["contract"]["top_k"] == 30


def test_file_holds_no_pickle(strong: Path) -> None:
    # safetensors: an 8-byte little-endian header length, then a JSON header, then raw bytes.
    raw = (strong / "model.safetensors").read_bytes()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + n])
    assert "pos.pe" in header and header["pos.pe"]["dtype"] == "F32"


@pytest.mark.parametrize("kind", ["strong", "weak"])
@pytest.mark.parametrize("pe_2d", [False, True])
def test_import_official_state_dict(tmp_path: Path, kind: str, pe_2d: bool) -> None:
    torch.manual_seed(3)
    model = build_model(ModelConfig(kind=kind)).eval()
    state = model.state_dict()
    if pe_2d:  # some versions store the positional table as (P, D)
        key = "token_enc.pos.pe" if kind == "weak" else "pos.pe"
        state = {**state, key: state[key][0]}
    torch.save(state, tmp_path / "official.pt")
    out = import_official(tmp_path / "official.pt", kind, tmp_path / "imported")
    loaded, meta = load_checkpoint(out)
    assert meta.threshold == Threshold(0.5, "logit")  # the release deploys with logit >= 0.5
    assert meta.model == model.config
    x, mask = pad_steps([np.ones((5, 4), np.float32)])
    torch.testing.assert_close(loaded.step_logits(x, mask), model.step_logits(x, mask), atol=0, rtol=0)


class NotATensor:  # a class in a .pt file needs unpickling of code: weights_only refuses it
    pass


def test_import_official_refuses_pickled_objects(tmp_path: Path) -> None:
    torch.save({"proj.weight": NotATensor()}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="weights_only"):
        import_official(tmp_path / "evil.pt", "strong", tmp_path / "out")


def test_import_official_wrong_kind(tmp_path: Path) -> None:
    torch.save(build_model(ModelConfig()).state_dict(), tmp_path / "strong.pt")
    with pytest.raises(CheckpointError, match="token_enc.proj.weight"):
        import_official(tmp_path / "strong.pt", "weak", tmp_path / "out")


def _edit_json(folder: Path, **changes: object) -> None:
    doc = json.loads((folder / "insight.json").read_text())
    doc.update(changes)
    (folder / "insight.json").write_text(json.dumps(doc))


def _corruptions():
    def bad_json(p: Path) -> None:
        (p / "insight.json").write_text("{not json")

    def other_format(p: Path) -> None:
        _edit_json(p, format="something-else")

    def future_version(p: Path) -> None:
        _edit_json(p, format_version=99)

    def unknown_key(p: Path) -> None:
        _edit_json(p, extra=1)

    def bad_threshold(p: Path) -> None:
        _edit_json(p, threshold={"value": 1.5, "applies_to": "probability"})

    def bad_contract(p: Path) -> None:
        _edit_json(p, contract={"top_k": 0})

    def bad_token_range(p: Path) -> None:
        _edit_json(p, provenance={"token_range": [30, 6]})

    def unknown_model_field(p: Path) -> None:
        doc = json.loads((p / "insight.json").read_text())
        _edit_json(p, model={**doc["model"], "d_models": 64})

    def flipped_weight_byte(p: Path) -> None:
        raw = bytearray((p / "model.safetensors").read_bytes())
        raw[-1] ^= 0xFF
        (p / "model.safetensors").write_bytes(bytes(raw))

    def missing_weights(p: Path) -> None:
        (p / "model.safetensors").unlink()

    def missing_key(p: Path) -> None:
        state = {
            k: v.contiguous() for k, v in build_model(ModelConfig()).state_dict().items() if k != "v.bias"
        }
        _rewrite_weights(p, state)

    def wrong_shape(p: Path) -> None:
        state = {k: v.contiguous() for k, v in build_model(ModelConfig()).state_dict().items()}
        state["head.0.weight"] = torch.zeros(16, 64)
        _rewrite_weights(p, state)

    def nan_weight(p: Path) -> None:
        state = {k: v.contiguous() for k, v in build_model(ModelConfig()).state_dict().items()}
        state["proj.bias"] = torch.full((64,), float("nan"))
        _rewrite_weights(p, state)

    # (corruption, text the error names)
    return [
        (bad_json, "valid JSON"),
        (other_format, "format"),
        (future_version, "format_version"),
        (unknown_key, "extra"),
        (bad_threshold, "threshold.value"),
        (bad_contract, "contract.top_k"),
        (bad_token_range, "provenance.token_range"),
        (unknown_model_field, "d_models"),
        (flipped_weight_byte, "SHA-256"),
        (missing_weights, "missing"),
        (missing_key, "v.bias"),
        (wrong_shape, "head.0.weight"),
        (nan_weight, "proj.bias"),
    ]


def _rewrite_weights(p: Path, state: dict[str, torch.Tensor]) -> None:
    import hashlib

    save_file(state, str(p / "model.safetensors"))
    _edit_json(p, weights_sha256=hashlib.sha256((p / "model.safetensors").read_bytes()).hexdigest())


@pytest.mark.parametrize(("corrupt", "named"), _corruptions(), ids=[c.__name__ for c, _ in _corruptions()])
def test_bad_checkpoints_are_refused_with_a_named_field(strong: Path, corrupt, named: str) -> None:
    corrupt(strong)
    with pytest.raises(CheckpointError, match=named):
        load_checkpoint(strong)


def test_meta_consistency_checks() -> None:
    with pytest.raises(InsightError, match="max_tokens"):
        CheckpointMeta(model=ModelConfig(max_positions=100))


@pytest.mark.parametrize(
    ("threshold", "logits", "expected"),
    [
        (Threshold(0.5, "probability"), [-0.1, 0.0, 0.1], [False, True, True]),  # p >= 0.5 <=> l >= 0
        (Threshold(0.5, "logit"), [0.4, 0.5, 0.6], [False, True, True]),  # the release's rule
        (Threshold(0.9, "probability"), [2.0, 2.2], [False, True]),  # logit(0.9) = 2.197
    ],
)
def test_threshold_decisions(threshold: Threshold, logits: list[float], expected: list[bool]) -> None:
    assert threshold.decide(np.array(logits)).tolist() == expected


def test_read_meta_without_loading_weights(strong: Path) -> None:
    meta, sha = read_meta(strong)
    assert meta.model.kind == "strong" and len(sha) == 64


def test_token_range_round_trips_and_names_the_side(tmp_path: Path) -> None:
    torch.manual_seed(0)
    meta = CheckpointMeta(ModelConfig(), provenance=Provenance(token_range=(6, 31)))
    path = save_checkpoint(tmp_path / "c", build_model(ModelConfig()).eval(), meta)
    assert json.loads((path / "insight.json").read_text())["provenance"]["token_range"] == [6, 31]
    card = read_meta(path)[0].provenance
    assert card.token_range == (6, 31)
    assert [card.out_of_range(n) for n in (5, 6, 31, 32)] == ["fewer_tokens", None, None, "more_tokens"]
    assert Provenance().out_of_range(1000) is None  # an old checkpoint: the range is unknown
