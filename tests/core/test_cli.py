"""The `insight` CLI end to end, in subprocesses, as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from insight_core.contract import DEFAULT_CONTRACT
from insight_core.features import features_from_logits
from insight_core.models import ModelConfig, build_model, pad_steps


def insight(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "insight_cli.main", *args], capture_output=True, text=True, timeout=120
    )


def test_import_official_then_score_reproduces_in_memory_logits(tmp_path: Path) -> None:
    torch.manual_seed(7)
    model = build_model(ModelConfig()).eval()
    torch.save(model.state_dict(), tmp_path / "official.pt")  # the release's key names
    imported = insight(
        "checkpoint",
        "import-official",
        str(tmp_path / "official.pt"),
        "--kind",
        "strong",
        "--out",
        str(tmp_path / "ckpt"),
    )
    assert imported.returncode == 0, imported.stderr

    rng = np.random.default_rng(7)
    steps = [features_from_logits(rng.normal(0, 3, (n, 257)), DEFAULT_CONTRACT).values for n in (6, 20, 64)]
    np.savez(tmp_path / "steps.npz", **{f"step_{i:03d}": s for i, s in enumerate(steps)})
    scored = insight("score", "--model", str(tmp_path / "ckpt"), "--features", str(tmp_path / "steps.npz"))
    assert scored.returncode == 0, scored.stderr
    rows = [json.loads(line) for line in scored.stdout.splitlines()]

    with torch.no_grad():
        expected = model.step_logits(*pad_steps(steps)).numpy()
    assert [r["step"] for r in rows] == [0, 1, 2]
    np.testing.assert_allclose([r["logit"] for r in rows], expected, atol=1e-6)
    for r in rows:
        assert r["help"] == (r["logit"] >= 0.5)  # the release's deployment rule came along
        assert abs(r["probability"] - 1 / (1 + np.exp(-r["logit"]))) < 1e-12

    info = insight("checkpoint", "info", str(tmp_path / "ckpt"))
    assert info.returncode == 0, info.stderr
    doc = json.loads(info.stdout)
    assert doc["parameters"] == 285_697
    assert doc["threshold"] == {"value": 0.5, "applies_to": "logit"}
    assert doc["provenance"]["source"] == "import-official:official.pt"


def test_features_command_matches_library(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    logits = rng.normal(0, 3, (14, 600)).astype(np.float32)
    chosen = rng.integers(0, 600, 14)
    np.savez(tmp_path / "dump.npz", logits=logits, chosen=chosen)
    done = insight("features", "--logits", str(tmp_path / "dump.npz"), "--out", str(tmp_path / "f.npz"))
    assert done.returncode == 0, done.stderr
    with np.load(tmp_path / "f.npz", allow_pickle=False) as out:
        got = out["features"]
    np.testing.assert_array_equal(got, features_from_logits(logits, DEFAULT_CONTRACT, chosen).values)
    assert got.shape == (9, 4)

    # Contract options: no trim, top-5 evidence.
    done = insight(
        "features",
        "--logits",
        str(tmp_path / "dump.npz"),
        "--out",
        str(tmp_path / "g.npz"),
        "--head-trim",
        "0",
        "--tail-trim",
        "0",
        "--top-k",
        "5",
    )
    assert done.returncode == 0, done.stderr
    with np.load(tmp_path / "g.npz", allow_pickle=False) as out:
        assert out["features"].shape == (14, 4)


def test_cli_errors_name_the_field_and_exit_2(tmp_path: Path) -> None:
    np.savez(tmp_path / "bad.npz", logits=np.full((8, 40), np.nan))
    done = insight("features", "--logits", str(tmp_path / "bad.npz"), "--out", str(tmp_path / "o.npz"))
    assert done.returncode == 2
    assert "logits: expected no NaN values" in done.stderr and "Traceback" not in done.stderr

    np.savez(tmp_path / "pickled.npz", steps=np.array([{"a": 1}], dtype=object))
    done = insight("score", "--model", str(tmp_path), "--features", str(tmp_path / "pickled.npz"))
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "insight.json" in done.stderr  # the model folder is checked first

    (tmp_path / "ckpt").mkdir()
    done = insight("checkpoint", "info", str(tmp_path / "ckpt"))
    assert done.returncode == 2 and "checkpoint: expected a folder holding insight.json" in done.stderr


def test_score_rejects_misordered_features(tmp_path: Path) -> None:
    torch.manual_seed(0)
    from insight_core.checkpoint import CheckpointMeta, save_checkpoint

    model = build_model(ModelConfig())
    save_checkpoint(tmp_path / "ckpt", model, CheckpointMeta(model=model.config))
    good = features_from_logits(np.random.default_rng(0).normal(0, 3, (10, 64)), DEFAULT_CONTRACT).values
    np.savez(tmp_path / "swapped.npz", a=good[:, ::-1])  # logp first: out of range for AU
    done = insight("score", "--model", str(tmp_path / "ckpt"), "--features", str(tmp_path / "swapped.npz"))
    assert done.returncode == 2
    assert "steps[0][0, 0] (au): expected >= 0" in done.stderr


def test_score_defaults_to_the_shipped_model(tmp_path: Path) -> None:
    from insight_core.default_model import shipped_checkpoint
    from insight_core.scoring import Scorer

    shipped = Scorer.from_checkpoint(shipped_checkpoint())
    steps = [features_from_logits(np.random.default_rng(9).normal(0, 3, (12, 100)), DEFAULT_CONTRACT).values]
    np.savez(tmp_path / "steps.npz", s=steps[0])
    done = insight("score", "--features", str(tmp_path / "steps.npz"))
    assert done.returncode == 0, done.stderr
    row = json.loads(done.stdout)
    assert row["model_version"] == shipped.version
    np.testing.assert_allclose(row["logit"], shipped.score(steps).logits[0], atol=1e-6)
