"""The fleet simulator against a real sidecar process, over every transport."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from insight_core.errors import InsightError
from insight_core.research.datasets import read_dataset
from insight_fleet.loadgen import FleetConfig, run_fleet

from .conftest import sidecar_process


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("transport", ["grpc", "stream", "zenoh"])
def test_fleet_replays_episodes_with_outcomes(checkpoint: Path, dataset: Path, transport: str) -> None:
    zenoh_port = _free_port()
    with sidecar_process(checkpoint, "--zenoh-endpoint", f"tcp/127.0.0.1:{zenoh_port}") as sidecar:
        address = f"tcp/127.0.0.1:{zenoh_port}" if transport == "zenoh" else sidecar.grpc_address
        report = run_fleet(
            FleetConfig(
                address=address,
                data=str(dataset),
                robots=4,
                rate_hz=20,
                duration_s=3,
                transport=transport,
                control_address=sidecar.grpc_address,
            )
        )
    assert report["error_count"] == 0, report["errors"]
    assert report["offered_steps"] > 0 and report["completed_steps"] == report["offered_steps"]
    episodes = report["episodes"]
    assert episodes["started"] == episodes.get("ended_success", 0) + episodes.get("ended_failure", 0)
    assert episodes.get("ended_success", 0) > 0 and episodes.get("ended_failure", 0) > 0
    lat = report["latency_ms"]
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    # The fixture model leans towards help and one step reports a decode failure.
    assert report["help_steps"] > 0


def test_fleet_counts_errors_by_status_code(checkpoint: Path, dataset: Path) -> None:
    with sidecar_process(checkpoint, "--max-queue", "1", "--max-batch", "1") as sidecar:
        report = run_fleet(
            FleetConfig(address=sidecar.grpc_address, data=str(dataset), robots=40, rate_hz=50, duration_s=3)
        )
    # 2000 steps/s against a queue of one step: overload is refused at once, and counted.
    assert report["errors"].get("RESOURCE_EXHAUSTED", 0) > 0
    assert report["completed_steps"] + report["error_count"] >= report["offered_steps"]


def test_fleet_cli_writes_a_json_report(checkpoint: Path, dataset: Path, tmp_path: Path) -> None:
    with sidecar_process(checkpoint) as sidecar:
        done = subprocess.run(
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
                "2",
                "--rate",
                "10",
                "--duration",
                "2",
                "--out",
                str(tmp_path / "report.json"),
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) == json.loads((tmp_path / "report.json").read_text())


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"address": "10.1.2.3:50051"}, "address"),  # never load a host that is not ours
        ({"robots": 0}, "robots"),
        ({"robots": 5000}, "robots"),
        ({"rate_hz": 0}, "rate_hz"),
        ({"duration_s": 1e6}, "duration_s"),
        ({"transport": "http"}, "transport"),
    ],
)
def test_fleet_config_is_bounded_and_loopback_only(changes: dict, field: str) -> None:
    with pytest.raises(InsightError, match=field):
        FleetConfig(**{"address": "127.0.0.1:1", "data": "x", **changes})


def test_fleet_refuses_a_run_shorter_than_an_episode(dataset: Path) -> None:
    longest = max(len(e.steps) for e in read_dataset(dataset).episodes)
    with pytest.raises(InsightError, match="duration_s"):
        run_fleet(FleetConfig(address="127.0.0.1:1", data=str(dataset), rate_hz=1, duration_s=longest - 1))
