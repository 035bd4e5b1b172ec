"""`insight fleet --slo`: service-level objectives as a CI gate, against a real sidecar process.

A run that meets every objective exits 0, one that misses any exits 1 and says which (stderr and
the report's `slo` section); a misspelt objective is a one-line error, exit 2, before any load.
The objectives that must pass cannot fail on a loaded machine (nothing tighter than "no errors
with a 10 s deadline"); the one that must fail cannot pass (a billion steps per second).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from insight_core.errors import InsightError
from insight_fleet.loadgen import FleetConfig, check_objectives, parse_objective

from .conftest import sidecar_process

MUST_PASS = ["errors==0", "error_rate<=0", "answered >= 0.5", "steps_per_s>0", "p99_ms<=60000", "late<=1"]
MUST_FAIL = "steps_per_s>=1e9"


def _fleet(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "insight_cli.main", "fleet", *args],
                          capture_output=True, text=True, timeout=timeout)


def _slo_args(objectives: list[str]) -> list[str]:
    return [a for o in objectives for a in ("--slo", o)]


def test_fleet_slo_gate_passes_and_fails(checkpoint: Path, dataset: Path, tmp_path: Path) -> None:
    with sidecar_process(checkpoint) as sidecar:
        run = ["--address", sidecar.grpc_address, "--data", str(dataset), "--robots", "2", "--rate", "10",
               "--duration", "2", "--timeout", "10"]
        passed = _fleet(*run, *_slo_args(MUST_PASS))
        missed = _fleet(*run, *_slo_args([*MUST_PASS, MUST_FAIL]), "--out", str(tmp_path / "r.json"))
    assert passed.returncode == 0, passed.stderr
    report = json.loads(passed.stdout)
    assert report["slo"]["pass"] is True
    assert [o["objective"] for o in report["slo"]["objectives"]] == [o.replace(" ", "") for o in MUST_PASS]
    assert all(o["pass"] and o["value"] is not None for o in report["slo"]["objectives"])
    assert passed.stderr.count("insight fleet: slo pass: ") == len(MUST_PASS)

    assert missed.returncode == 1, missed.stderr
    report = json.loads(missed.stdout)
    assert report == json.loads((tmp_path / "r.json").read_text())  # the report is written all the same
    verdicts = {o["objective"]: o for o in report["slo"]["objectives"]}
    assert report["slo"]["pass"] is False
    assert verdicts[MUST_FAIL]["pass"] is False and 0 < verdicts[MUST_FAIL]["value"] < 1e9
    assert verdicts[MUST_FAIL]["value"] == report["achieved_rate_hz"]
    assert all(verdicts[o.replace(" ", "")]["pass"] for o in MUST_PASS)
    missed_lines = [line for line in missed.stderr.splitlines() if "slo MISSED" in line]
    assert missed_lines == [f"insight fleet: slo MISSED: {MUST_FAIL} (measured {report['achieved_rate_hz']})"]


@pytest.mark.parametrize(
    ("objective", "says"),
    [
        ("p99<=50", "a metric of"),  # not a metric
        ("p99_ms=<50", "a finite number"),  # `=` then `<50`
        ("p99_ms~50", "an operator of"),
        ("p99_ms", "an operator of"),
        ("answered>=high", "a finite number"),
        ("answered>=nan", "a finite number"),
        ("", "METRIC OP NUMBER"),
    ],
)
def test_a_bad_objective_is_a_one_line_error_before_any_load(objective: str, says: str, tmp_path) -> None:
    # nothing listens at port 1 and there is no dataset: the objective is refused first
    done = _fleet("--address", "127.0.0.1:1", "--data", str(tmp_path / "none"), "--duration", "1",
                  "--slo", "errors==0", "--slo", objective, timeout=60)
    assert done.returncode == 2 and done.stdout == ""
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and says in lines[0]
    assert lines[0].startswith("insight fleet: error: --slo: expected ")
    with pytest.raises(InsightError, match="--slo"):
        FleetConfig(address="127.0.0.1:1", data="x", slo=("errors==0", objective))


def test_objectives_read_the_report() -> None:
    report = {
        "offered_steps": 200, "completed_steps": 190, "late_steps": 20, "achieved_rate_hz": 95.0,
        "errors": {"DEADLINE_EXCEEDED": 10, "EndEpisode:UNAVAILABLE": 2}, "error_count": 12,
        "latency_ms": {"p50": 4.0, "p90": 8.0, "p99": 20.0, "p99_9": 30.0, "max": 31.0, "mean": 5.0},
    }
    expect = {
        "errors": 12, "error_rate": 0.05, "answered": 0.95, "late": 0.1, "steps_per_s": 95.0,
        "p50_ms": 4.0, "p90_ms": 8.0, "p99_ms": 20.0, "p999_ms": 30.0, "max_ms": 31.0, "mean_ms": 5.0,
    }
    for metric, value in expect.items():
        assert parse_objective(f"{metric}<=1e6").check(report)["value"] == pytest.approx(value)
    slo = check_objectives(report, [parse_objective(o) for o in ("errors=12", "p99_ms<20", "answered>0.9")])
    assert [o["pass"] for o in slo["objectives"]] == [True, False, True] and slo["pass"] is False
    assert slo["objectives"][0] == {"objective": "errors=12", "metric": "errors", "op": "==",
                                    "threshold": 12.0, "value": 12, "pass": True}
    nothing = {**report, "offered_steps": 0, "completed_steps": 0,
               "latency_ms": dict.fromkeys(report["latency_ms"])}
    slo = check_objectives(nothing, [parse_objective(o) for o in ("p99_ms<=1e9", "answered>=0", "errors>=0")])
    assert [(o["value"], o["pass"]) for o in slo["objectives"]] == [(None, False), (None, False), (12, True)]
    assert check_objectives(report, []) == {"pass": True, "objectives": []}
