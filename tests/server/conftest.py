"""Fixtures for the sidecar tests: seeded random-init checkpoints, feature steps, and real
servers on loopback (gRPC on port 0, Zenoh on a free tcp/127.0.0.1 port, scouting off)."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from prometheus_client import CollectorRegistry

from insight_core.checkpoint import CheckpointMeta, Threshold, save_checkpoint
from insight_core.models import ModelConfig, build_model
from insight_core.scoring import Scorer
from insight_server.config import CoreConfig, GrpcOptions
from insight_server.episode_state import StateKeys
from insight_server.grpc_server import GrpcServer, build_grpc_server
from insight_server.model_holder import ModelHolder
from insight_server.prometheus import Metrics
from insight_server.service import ScoringCore

N_STEPS = 12


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_steps(n: int, seed: int = 0, tokens: tuple[int, int] = (6, 40)) -> list[np.ndarray]:
    """Plausible trimmed feature steps [(T, 4)]: au >= 0, eu in (0, 1], entropy >= 0, logp <= 0."""
    rng = np.random.default_rng(seed)
    steps = []
    for _ in range(n):
        t = int(rng.integers(*tokens))
        steps.append(np.stack([rng.gamma(2.0, 0.5, t), rng.uniform(0.05, 1.0, t),
                               rng.gamma(2.0, 0.7, t), -rng.gamma(1.5, 0.8, t)], axis=1).astype(np.float32))
    return steps


def write_checkpoint(folder: Path, seed: int, kind: str = "strong",
                     steps: list[np.ndarray] | None = None) -> Path:
    """A random-init model (torch.manual_seed(seed)); with `steps`, its logit threshold is the
    median logit of those steps, so that about half of them ask for help."""
    torch.manual_seed(seed)
    config = ModelConfig(kind=kind)
    model = build_model(config).eval()
    threshold = Threshold()
    if steps is not None:
        logits = Scorer(model, CheckpointMeta(config), "probe").step_logits(steps)
        threshold = Threshold(float(np.median(logits)), applies_to="logit")
    return save_checkpoint(folder, model, CheckpointMeta(config, threshold=threshold))


@pytest.fixture(scope="session")
def steps() -> list[np.ndarray]:
    return make_steps(N_STEPS)


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory, steps) -> Path:
    return write_checkpoint(tmp_path_factory.mktemp("ckpt") / "strong", 0, steps=steps)


@pytest.fixture(scope="session")
def steps_npz(tmp_path_factory, steps) -> Path:
    path = tmp_path_factory.mktemp("steps") / "steps.npz"
    np.savez(path, **{f"step_{i:03d}": s for i, s in enumerate(steps)})
    return path


@dataclass
class Served:
    """A scoring core behind a real gRPC server (and optionally a Zenoh bridge)."""

    core: ScoringCore
    registry: CollectorRegistry
    grpc: GrpcServer
    port: int
    zenoh: object | None = None
    zenoh_endpoint: str | None = None

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def stop(self) -> None:
        self.grpc.stop(0.5)
        if self.zenoh is not None:
            self.zenoh.stop()
        self.core.close()

    def counter(self, name: str, **labels: str) -> float:
        return self.registry.get_sample_value(name, labels) or 0.0


def serve(scorer: Scorer, path: Path | None = None, config: CoreConfig | None = None,
          zenoh: bool = False, options: GrpcOptions | None = None, keys: StateKeys | None = None) -> Served:
    """A real in-process sidecar; `keys` shared by two of them make them replicas of one fleet."""
    registry = CollectorRegistry()
    metrics = Metrics(registry)
    core = ScoringCore(ModelHolder(scorer, path, metrics), metrics, config or CoreConfig(), keys)
    server, port = build_grpc_server(core, options or GrpcOptions(address="127.0.0.1:0", reflection=True))
    served = Served(core, registry, server, port)
    if zenoh:
        from insight_server.zenoh_bridge import ZenohBridge

        served.zenoh_endpoint = f"tcp/127.0.0.1:{free_port()}"
        served.zenoh = ZenohBridge(core, [served.zenoh_endpoint])
    return served


@pytest.fixture(scope="module")
def served(checkpoint) -> Iterator[Served]:
    s = serve(Scorer.from_checkpoint(checkpoint), checkpoint, zenoh=True)
    try:
        yield s
    finally:
        s.stop()
