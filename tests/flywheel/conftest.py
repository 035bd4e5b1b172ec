"""Fixtures for the flywheel tests: a checkpoint, and a scoring core that records.

The sidecar keeps no per-episode table: each reply carries the episode's sealed state and the
next step sends it back. `RecordingCore` plays the robot's side of that (the latest state of each
episode goes with its next step and its EndEpisode), so several cores built with the same
`StateKeys` act as workers or replicas of one fleet: any of them may score any step."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from insight_core.scoring import Scorer
from insight_server.config import CoreConfig
from insight_server.episode_state import StateKeys
from insight_server.model_holder import ModelHolder
from insight_server.payload import StepInput
from insight_server.prometheus import Metrics
from insight_server.recorder import Recorder
from insight_server.service import ScoringCore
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
class Episodes:
    """The robot's side: each episode's latest sealed state, and the one its last step was sent
    with (what a retry of that step sends again). Shared by the cores of one fleet."""

    latest: dict[tuple[str, str], bytes] = field(default_factory=dict)
    sent_with: dict[tuple[str, str], bytes] = field(default_factory=dict)


@dataclass
class RecordingCore:
    core: ScoringCore
    recorder: Recorder
    registry: CollectorRegistry
    directory: Path
    episodes: Episodes = field(default_factory=Episodes)

    def step(self, robot: str, episode: str, index: int, x: np.ndarray, task: str = "pick", *,
             retry: bool = False):
        """Score step `index` with the episode's latest state (`retry`: with the state the last
        step was sent with, as a robot resending a step whose reply it lost)."""
        key, eps = (robot, episode), self.episodes
        state = eps.sent_with.get(key, b"") if retry else eps.latest.get(key, b"")
        step = StepInput(robot, episode, index, task, False, "features", {"values": x}, episode_state=state)
        result = self.core.score_step(step, "grpc", time.perf_counter())
        eps.sent_with[key], eps.latest[key] = state, result.episode_state
        return result

    def end(self, robot: str, episode: str, outcome: str = "success"):
        return self.core.end_episode(robot, episode, outcome, self.episodes.latest.get((robot, episode), b""))

    def episode(self, robot: str, episode: str, xs: list[np.ndarray], outcome: str | None = "success"):
        for i, x in enumerate(xs):
            self.step(robot, episode, i, x)
        if outcome is not None:
            self.end(robot, episode, outcome)

    def close(self) -> None:
        self.recorder.close()
        self.core.close()

    def value(self, name: str, **labels: str) -> float:
        return self.registry.get_sample_value(name, labels) or 0.0


def recording_core(checkpoint: Path, directory: Path, worker: str = "0", *, keys: StateKeys | None = None,
                   episodes: Episodes | None = None, **recorder_kw) -> RecordingCore:
    """A scoring core recording into `directory`; cores given the same `keys` and `episodes` are
    workers of one fleet (each with its own Recorder)."""
    registry = CollectorRegistry()
    metrics = Metrics(registry)
    core = ScoringCore(ModelHolder(Scorer.from_checkpoint(checkpoint), checkpoint, metrics), metrics,
                       CoreConfig(), keys)
    recorder = Recorder(directory, recorder_kw.pop("max_bytes", 1 << 30), registry, worker, **recorder_kw)
    core.recorder = recorder
    return RecordingCore(core, recorder, registry, directory, episodes or Episodes())


@pytest.fixture
def recording(checkpoint: Path, tmp_path: Path) -> Iterator[RecordingCore]:
    rc = recording_core(checkpoint, tmp_path / "rec")
    try:
        yield rc
    finally:
        rc.close()
