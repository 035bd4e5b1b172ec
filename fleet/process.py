"""Run `insight serve` as a child process on ephemeral loopback ports (demos, benchmarks, tests).

The chosen ports are read from the sidecar's own JSON log line `sidecar serving`, so nothing
races for a port. The process is optionally pinned to one CPU and always stopped on exit.
`v1_tree` runs another checkout's sidecar instead (benchmarks compare engines in one run): its
folder must hold insight_core/, server/ and client/ (e.g. `git worktree add /tmp/v1 d1b54d3`), and
insight_cli/ if it is a checkout from after the package split (its entry point is then insight_cli.main).
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

START_TIMEOUT_S = 180.0  # a first start compiles the model (about 45 s on 2 busy cores)


@dataclass
class SidecarProcess:
    """A running child sidecar and what it logged."""

    proc: subprocess.Popen
    grpc_port: int
    metrics_port: int
    log: list[dict] = field(default_factory=list)
    started_s: float = 0.0  # from the start of the process to its "sidecar serving" line
    worker_pids: list[int] = field(default_factory=list)  # the worker processes (several workers)

    @property
    def grpc_address(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    def rss_bytes(self, pid: int | None = None) -> int:
        """Resident memory of the process, or of `pid` (Linux /proc)."""
        pid = self.proc.pid if pid is None else pid
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        raise RuntimeError(f"no VmRSS for pid {pid}")

    def total_rss_bytes(self) -> int:
        """The parent's and every worker's resident memory (shared pages counted in each)."""
        return sum(self.rss_bytes(p) for p in (self.proc.pid, *self.worker_pids))

    def total_pss_bytes(self) -> int:
        """Proportional set size of the parent and its workers: shared pages (torch's libraries)
        split between the processes that map them, so the sum is the memory they really take."""
        total = 0
        for pid in (self.proc.pid, *self.worker_pids):
            for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total += int(line.split()[1]) * 1024
        return total

    def metric_samples(self) -> dict[str, float]:
        """The unlabelled samples of the sidecar's /metrics (counters, histograms' _sum and _count)
        plus the histograms' buckets as `name_bucket:le` (e.g. `insight_batch_size_bucket:16.0`)."""
        from prometheus_client.parser import text_string_to_metric_families

        url = f"http://127.0.0.1:{self.metrics_port}/metrics"
        text = urllib.request.urlopen(url, timeout=10).read().decode()
        out: dict[str, float] = {}
        for family in text_string_to_metric_families(text):
            for s in family.samples:
                if not s.labels:
                    out[s.name] = s.value
                elif set(s.labels) == {"le"}:
                    out[f"{s.name}:{s.labels['le']}"] = s.value
        return out


def cpu_seconds(pids: list[int]) -> float:
    """User + system CPU time so far of these processes, their threads included (Linux /proc):
    a sidecar's (parent and workers) CPU per step, as the benchmarks read it."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for pid in pids:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14 and 15 of stat)
    return total / tick


def machine_ticks() -> tuple[int, int]:
    """(steal, total) ticks of all CPUs so far (Linux /proc/stat): the difference over a run,
    steal / total, is the share of the run a virtual machine's host gave to others. A benchmark
    records it beside its figures, so a run on a crowded host is read as one."""
    fields = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


@contextlib.contextmanager
def spawn_sidecar(model: str | Path | None, *flags: str, cpu: int | None = None,
                  v1_tree: str | Path | None = None) -> Iterator[SidecarProcess]:
    """`insight serve` on 127.0.0.1 port 0 (gRPC, metrics); Zenoh off unless flagged.

    `model` None serves the shipped default model (what `insight serve` alone does).
    """
    if v1_tree is not None and model is not None:
        model = _v1_model(Path(model))
    model_flag = [] if model is None else ["--model", str(model)]
    entry = "insight_cli.main" if v1_tree is None else _v1_entry(Path(v1_tree))
    cmd = [sys.executable, "-m", entry, "serve", *model_flag,
           "--grpc-address", "127.0.0.1:0", "--metrics-address", "127.0.0.1:0", *flags]
    if "--zenoh-endpoint" not in flags:
        cmd += ["--zenoh-endpoint", "none"]
    pin = (lambda: os.sched_setaffinity(0, {cpu})) if cpu is not None else None
    env, cwd = None, None
    if v1_tree is not None:
        cwd, env = str(v1_tree), {**os.environ, "PYTHONPATH": _v1_path(Path(v1_tree))}
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                            preexec_fn=pin, env=env, cwd=cwd)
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
        yield SidecarProcess(proc, serving["grpc_port"], serving["metrics_port"], log,
                             time.monotonic() - t0, serving.get("worker_pids", []))
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _v1_entry(tree: Path) -> str:
    """`tree`'s entry point: insight_cli.main since the package split, insight_core.cli.main before."""
    return "insight_cli.main" if (tree / "insight_cli" / "main.py").exists() else "insight_core.cli.main"


def _v1_model(model: Path) -> Path:
    """A copy of checkpoint `model` that the previous engine reads: the same weights, without the
    provenance keys added since (`token_range`), which its strict loader refuses."""
    meta = json.loads((model / "insight.json").read_text())
    meta["provenance"].pop("token_range", None)
    copy = Path(tempfile.mkdtemp(prefix="insight-v1-model-"))
    (copy / "model.safetensors").symlink_to((model / "model.safetensors").resolve())
    (copy / "insight.json").write_text(json.dumps(meta, indent=2))
    return copy


def _v1_path(tree: Path) -> str:
    """A PYTHONPATH under which `tree`'s server/ and client/ import as insight_server and
    insight_client (insight_core, and insight_cli where it has one, come from the working
    directory, `tree`)."""
    links = Path(tempfile.mkdtemp(prefix="insight-v1-path-"))
    for name, folder in (("insight_server", "server"), ("insight_client", "client")):
        (links / name).symlink_to(tree / folder)
    return str(links)
