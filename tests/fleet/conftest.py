"""Fixtures for fleet tests: a checkpoint, a replayable dataset, and the real sidecar launcher."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import torch

from insight_core.checkpoint import CheckpointMeta, save_checkpoint
from insight_core.models import ModelConfig, build_model
from insight_core.research.datasets import write_dataset
from insight_core.research.synthetic import synthetic_replay_dataset
from insight_fleet.process import spawn_sidecar as sidecar_process  # noqa: F401 (re-exported)


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    model = build_model(ModelConfig())
    with torch.no_grad():
        model.head[2].bias.fill_(2.0)  # a bias towards help, so the flag paths carry data too
    path = tmp_path_factory.mktemp("ckpt") / "model"
    return save_checkpoint(path, model, CheckpointMeta(model=model.config))


@pytest.fixture(scope="session")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("data") / "rollouts"
    return write_dataset(path, synthetic_replay_dataset(12, seed=0), overwrite=True)


def wait_for(predicate, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise TimeoutError(what)
        time.sleep(0.2)
