"""Fixtures for the flywheel tests: a checkpoint, and a scoring core that records."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from insight_core.scoring import Scorer
from insight_server.metrics import Metrics
from insight_server.models import ModelHolder
from insight_server.payload import StepInput
from insight_server.recorder import Recorder
from insight_server.service import CoreConfig, ScoringCore
from tests.server.conftest import make_steps, write_checkpoint


@pytest.fixture(scope="session")
def steps() -> list[np.ndarray]:
    """Feature steps inside the contract's value ranges (AU <= log top_k, logp > -10)."""
    lo, hi = np.array([0.0, 0.05, 0.0, -10.0]), np.array([3.3, 1.0, 3.3, 0.0])
    return [np.clip(x, lo, hi).astype(np.float32) for x in make_steps(40, seed=5)]


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory: pytest.TempPathFactory, steps) -> Path:
    return write_checkpoint(tmp_path_factory.mktemp("flywheel-ckpt") / "strong", 0, steps=steps)


@dataclass
class RecordingCore:
    core: ScoringCore
    recorder: Recorder
    registry: CollectorRegistry
    directory: Path

    def step(self, robot: str, episode: str, index: int, x: np.ndarray, task: str = "pick"):
        return self.core.score_step(StepInput(robot, episode, index, task, False, "features", {"values": x}),
                                    "grpc", time.perf_counter())

    def episode(self, robot: str, episode: str, xs: list[np.ndarray], outcome: str | None = "success"):
        for i, x in enumerate(xs):
            self.step(robot, episode, i, x)
        if outcome is not None:
            self.core.end_episode(robot, episode, outcome)

    def value(self, name: str, **labels: str) -> float:
        return self.registry.get_sample_value(name, labels) or 0.0


def recording_core(checkpoint: Path, directory: Path, worker: str = "0", **recorder_kw) -> RecordingCore:
    registry = CollectorRegistry()
    metrics = Metrics(registry)
    core = ScoringCore(ModelHolder(Scorer.from_checkpoint(checkpoint), checkpoint, metrics), metrics,
                       CoreConfig())
    recorder = Recorder(directory, recorder_kw.pop("max_bytes", 1 << 30), registry, worker, **recorder_kw)
    core.recorder = recorder
    return RecordingCore(core, recorder, registry, directory)


@pytest.fixture
def recording(checkpoint: Path, tmp_path: Path) -> Iterator[RecordingCore]:
    rc = recording_core(checkpoint, tmp_path / "rec")
    try:
        yield rc
    finally:
        rc.recorder.close()
        rc.core.close()
