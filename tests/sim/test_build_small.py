"""`insight sim build --small` end to end (real Meta-World, real datasets on disk), resume, determinism.

Needs the `sim` extra; CI installs it through the `dev` extra.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

NO_SIM = "the sim extra is not installed (pip install 'insight-sidecar[sim]')"

pytest.importorskip("metaworld", reason=NO_SIM)
pytest.importorskip("tokenizers", reason=NO_SIM)

from insight_cli.main import main  # noqa: E402
from insight_core.contract import DEFAULT_CONTRACT  # noqa: E402
from insight_core.features import features_from_topk  # noqa: E402
from insight_core.research.datasets import read_dataset  # noqa: E402
from insight_sim.collect import CollectConfig, collect  # noqa: E402
from insight_sim.tasks import OOD_TASKS, SETTINGS, TRAIN_TASKS  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bench") / "small"
    assert main(["sim", "build", "--out", str(out), "--small", "--quiet"]) == 0
    return out


def test_build_writes_three_settings_with_labels_payloads_and_a_record(small: Path) -> None:
    record = json.loads((small / "build.json").read_text())
    assert set(record["settings"]) == set(SETTINGS)
    for name in ("metaworld", "mujoco", "tokenizers", "torch"):
        assert record["versions"][name] != "not installed"
    for setting in SETTINGS:
        ds = read_dataset(small / "datasets" / setting)
        summary = record["settings"][setting]
        assert len(ds.episodes) == summary["episodes"] == 4
        assert ds.metadata["setting"] == setting
        assert {ep.split for ep in ds.episodes} == {setting}
        tasks = {ep.task for ep in ds.episodes}
        assert tasks == (set(OOD_TASKS) if setting == "ood" else set(TRAIN_TASKS))
        assert sum(len(ep.steps) for ep in ds.episodes) == summary["steps"]
        assert sum(int(ep.outcome == 0) for ep in ds.episodes) == round(summary["success_rate"] * 4)
        for ep in ds.episodes:
            assert ep.outcome in (0, 1)
            max_steps = -(-record["config"]["budget"] // 10)  # env steps in chunks of 10
            assert 1 <= len(ep.steps) <= max_steps
            for step in ep.steps:
                assert step.label in (0, 1)
                t_raw = step.top_k_logits.shape[0]
                assert step.top_k_logits.shape[1] == DEFAULT_CONTRACT.top_k
                assert step.features.shape == (t_raw - 5, 4)
                # The stored payload replays to the stored features, exactly (full normaliser given).
                replay = features_from_topk(step.top_k_logits, DEFAULT_CONTRACT, step.log_normalizer,
                                            step.entropy, step.chosen_logit)
                np.testing.assert_allclose(replay.values, step.features, rtol=1e-4, atol=1e-5)
            if ep.outcome == 1:
                assert len(ep.steps) == max_steps  # a failed episode used its whole budget


def test_rerunning_resumes_without_redoing_work(small: Path) -> None:
    before = json.loads((small / "build.json").read_text())
    weights = (small / "policy" / "policy.safetensors").stat().st_mtime_ns
    t0 = time.perf_counter()
    assert main(["sim", "build", "--out", str(small), "--small", "--quiet"]) == 0
    assert (small / "policy" / "policy.safetensors").stat().st_mtime_ns == weights  # not retrained
    after = json.loads((small / "build.json").read_text())
    assert after["settings"] == before["settings"]
    assert time.perf_counter() - t0 < before["wall_times"]["total_seconds"]


def test_collection_is_deterministic_whatever_the_number_of_workers(small: Path, tmp_path: Path) -> None:
    budget = json.loads((small / "build.json").read_text())["config"]["budget"]
    cfg = CollectConfig(policy=str(small / "policy"), setting="shift", episodes=4, workers=1, shard_size=3,
                        budget=budget)
    collect(cfg, tmp_path / "work", tmp_path / "shift", progress=False)
    mine = read_dataset(tmp_path / "shift")
    theirs = read_dataset(small / "datasets" / "shift")
    assert [ep.episode_id for ep in mine.episodes] == [ep.episode_id for ep in theirs.episodes]
    for a, b in zip(mine.episodes, theirs.episodes):
        assert a.outcome == b.outcome and len(a.steps) == len(b.steps)
        for sa, sb in zip(a.steps, b.steps):
            assert sa.label == sb.label and sa.decode_failed == sb.decode_failed
            np.testing.assert_array_equal(sa.top_k_logits, sb.top_k_logits)


def test_missing_policy_folder_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["sim", "collect", "--policy", str(tmp_path / "nope"), "--setting", "ood", "--episodes", "1",
                 "--out", str(tmp_path / "ds"), "--workers", "1", "--quiet"])
    assert code == 2
    assert "policy" in capsys.readouterr().err
