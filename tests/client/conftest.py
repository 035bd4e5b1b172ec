"""Fixtures for the client tests: a checkpoint, feature steps, and real `insight serve` children."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from insight_fleet.process import SidecarProcess, spawn_sidecar
from tests.server.conftest import make_steps, write_checkpoint


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def steps() -> list[np.ndarray]:
    return make_steps(12, seed=3)


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory: pytest.TempPathFactory, steps: list[np.ndarray]) -> Path:
    """A random-init strong model whose threshold makes about half of `steps` ask for help."""
    return write_checkpoint(tmp_path_factory.mktemp("client-ckpt") / "strong", 0, steps=steps)


@pytest.fixture(scope="session")
def sidecar(checkpoint: Path) -> Iterator[tuple[SidecarProcess, str]]:
    """One healthy sidecar for the session: (process, Zenoh endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with spawn_sidecar(checkpoint, "--zenoh-endpoint", endpoint) as proc:
        yield proc, endpoint


@contextlib.contextmanager
def stopped(proc: SidecarProcess) -> Iterator[None]:
    """SIGSTOP the sidecar and its workers (it accepts connections but answers nothing), SIGCONT
    afterwards."""
    pids = (proc.proc.pid, *proc.worker_pids)
    for pid in pids:
        os.kill(pid, signal.SIGSTOP)
    try:
        _wait_stopped(pids)
        yield
    finally:
        for pid in pids:
            os.kill(pid, signal.SIGCONT)


def _wait_stopped(pids: tuple[int, ...], timeout_s: float = 30.0) -> None:
    """Return once every thread of `pids` is stopped (Linux /proc state T): SIGSTOP is delivered
    asynchronously, and a thread still running (a loaded machine's) could answer one more step."""
    deadline = time.monotonic() + timeout_s
    while True:
        running = [f"{pid}/{task.name}" for pid in pids for task in Path(f"/proc/{pid}/task").iterdir()
                   if _state(task) not in ("T", "t", "X", "Z", None)]
        if not running:
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"threads not stopped {timeout_s:.0f} s after SIGSTOP: {running[:5]}")
        time.sleep(0.01)


def _state(task: Path) -> str | None:
    """A thread's state letter from /proc/PID/task/TID/stat, None when it is gone."""
    try:
        return task.joinpath("stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return None
