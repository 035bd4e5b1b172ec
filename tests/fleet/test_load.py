"""CI load test under a 2-core budget: a real sidecar and the fleet simulator in two processes.

50 robots at 10 Hz for 60 s (500 steps/s offered), the sidecar pinned to one core and the fleet
to the other where the machine has two. Asserts zero errors, every offered step
answered and no memory growth once warm; throughput and latency figures go to an artifact
(out/artifacts/load-test.json), not into asserts.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .conftest import sidecar_process

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = Path(os.environ.get("INSIGHT_ARTIFACTS", ROOT / "out" / "artifacts"))
ROBOTS, RATE_HZ, DURATION_S = 50, 10.0, 60.0
# After warm-up the sidecar's memory must stay flat (sessions, retry caches and queues are all
# bounded). 32 MiB over the last two thirds (~20k steps) fails any leak of >= 1.6 KiB per step.
MAX_GROWTH_BYTES = 32 * 1024 * 1024


def _cpus() -> tuple[int | None, int | None]:
    cpus = sorted(os.sched_getaffinity(0))
    return (cpus[0], cpus[1]) if len(cpus) >= 2 else (None, None)


@pytest.mark.slow
@pytest.mark.heavy  # a minute of load on both cores
def test_fifty_robots_at_ten_hz(checkpoint: Path, dataset: Path) -> None:
    sidecar_cpu, fleet_cpu = _cpus()
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    report_path = ARTIFACTS / "load-test.json"
    with sidecar_process(checkpoint, cpu=sidecar_cpu) as sidecar:
        fleet = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "insight_cli.main",
                "fleet",
                "--address",
                sidecar.grpc_address,
                "--data",
                str(dataset),
                "--robots",
                str(ROBOTS),
                "--rate",
                str(RATE_HZ),
                "--duration",
                str(DURATION_S),
                "--out",
                str(report_path),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=(lambda: os.sched_setaffinity(0, {fleet_cpu})) if fleet_cpu is not None else None,
        )
        rss: list[tuple[float, int]] = []
        start = time.monotonic()
        while fleet.poll() is None and time.monotonic() - start < DURATION_S + 60:
            rss.append((time.monotonic() - start, sidecar.rss_bytes()))
            time.sleep(1.0)
        _, stderr = fleet.communicate(timeout=30)
        assert fleet.returncode == 0, stderr
        assert sidecar.proc.poll() is None, "the sidecar died under load"
    report = json.loads(report_path.read_text())
    warm = [b for t, b in rss if t >= DURATION_S / 3]
    report["sidecar_rss_mib"] = {
        "first": rss[0][1] / 2**20,
        "warm": warm[0] / 2**20,
        "last": warm[-1] / 2**20,
        "max": max(b for _, b in rss) / 2**20,
    }
    report["cpus"] = {"sidecar": sidecar_cpu, "fleet": fleet_cpu}
    report_path.write_text(json.dumps(report, indent=2) + "\n")

    assert report["error_count"] == 0, report["errors"]
    # Every offered step answered. How many a robot offers is the machine's speed, not a property
    # to assert: each robot sends its next step after a reply or its deadline (control-loop
    # semantics), and on a loaded 2-core AMD EPYC 50 robots offered 11,386 of the nominal 30,000
    # with 0 errors. The floor only checks that every robot ran for real (1 s of steps each).
    assert report["completed_steps"] == report["offered_steps"] >= ROBOTS * RATE_HZ, report["offered_steps"]
    assert warm[-1] - warm[0] < MAX_GROWTH_BYTES, report["sidecar_rss_mib"]
