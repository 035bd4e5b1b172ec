"""Fixtures for fleet tests: a real `insight serve` process, a checkpoint, a replayable dataset."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import torch

from insight_core.checkpoint import CheckpointMeta, save_checkpoint
from insight_core.datasets import write_dataset
from insight_core.models import ModelConfig, build_model
from insight_core.synthetic import synthetic_replay_dataset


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


@dataclass
class SidecarProcess:
    proc: subprocess.Popen
    grpc_port: int
    metrics_port: int
    log: list[dict] = field(default_factory=list)

    @property
    def grpc_address(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    def rss_bytes(self) -> int:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        raise RuntimeError("no VmRSS")


@contextlib.contextmanager
def sidecar_process(model: Path, *flags: str, cpu: int | None = None) -> Iterator[SidecarProcess]:
    """`insight serve` on ephemeral loopback ports; its ports are read from its JSON log."""
    cmd = [
        sys.executable,
        "-m",
        "insight_core.cli.main",
        "serve",
        "--model",
        str(model),
        "--grpc-address",
        "127.0.0.1:0",
        "--metrics-address",
        "127.0.0.1:0",
        *flags,
    ]
    if "--zenoh-endpoint" not in flags:
        cmd += ["--zenoh-endpoint", "none"]
    proc = subprocess.Popen(
        cmd,
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        preexec_fn=(lambda: os.sched_setaffinity(0, {cpu})) if cpu is not None else None,
    )
    log: list[dict] = []
    ready = threading.Event()

    def pump() -> None:
        for line in proc.stderr:
            with contextlib.suppress(json.JSONDecodeError):
                log.append(json.loads(line))
                if log[-1].get("msg") == "sidecar serving":
                    ready.set()

    threading.Thread(target=pump, daemon=True).start()
    try:
        if not ready.wait(60):
            raise RuntimeError(f"sidecar did not start: {log[-5:]}")
        serving = next(e for e in log if e.get("msg") == "sidecar serving")
        yield SidecarProcess(proc, serving["grpc_port"], serving["metrics_port"], log)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def wait_for(predicate, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise TimeoutError(what)
        time.sleep(0.2)
