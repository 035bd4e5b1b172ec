"""Run `insight serve` as a child process on ephemeral loopback ports (demos, benchmarks, tests).

The chosen ports are read from the sidecar's own JSON log line `sidecar serving`, so nothing
races for a port. The process is optionally pinned to one CPU and always stopped on exit.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

START_TIMEOUT_S = 60.0


@dataclass
class SidecarProcess:
    """A running child sidecar and what it logged."""

    proc: subprocess.Popen
    grpc_port: int
    metrics_port: int
    log: list[dict] = field(default_factory=list)

    @property
    def grpc_address(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    def rss_bytes(self) -> int:
        """Resident memory of the process (Linux /proc)."""
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        raise RuntimeError(f"no VmRSS for pid {self.proc.pid}")


@contextlib.contextmanager
def spawn_sidecar(model: str | Path | None, *flags: str, cpu: int | None = None) -> Iterator[SidecarProcess]:
    """`insight serve` on 127.0.0.1 port 0 (gRPC, metrics); Zenoh off unless flagged.

    `model` None serves the shipped default model (what `insight serve` alone does).
    """
    model_flag = [] if model is None else ["--model", str(model)]
    cmd = [sys.executable, "-m", "insight_core.cli.main", "serve", *model_flag,
           "--grpc-address", "127.0.0.1:0", "--metrics-address", "127.0.0.1:0", *flags]
    if "--zenoh-endpoint" not in flags:
        cmd += ["--zenoh-endpoint", "none"]
    pin = (lambda: os.sched_setaffinity(0, {cpu})) if cpu is not None else None
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                            preexec_fn=pin)
    log: list[dict] = []
    ready = threading.Event()

    def pump() -> None:  # keeps reading so the child never blocks on a full pipe
        for line in proc.stderr:
            with contextlib.suppress(json.JSONDecodeError):
                log.append(json.loads(line))
                if log[-1].get("msg") == "sidecar serving":
                    ready.set()
        ready.set()

    threading.Thread(target=pump, daemon=True, name="sidecar-log").start()
    try:
        if not ready.wait(START_TIMEOUT_S) or proc.poll() is not None:
            raise RuntimeError(f"sidecar did not start (exit {proc.poll()}): {log[-5:]}")
        serving = next(e for e in log if e.get("msg") == "sidecar serving")
        yield SidecarProcess(proc, serving["grpc_port"], serving["metrics_port"], log)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
