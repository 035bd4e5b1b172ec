"""The examples a user copies run against a real sidecar (openpi_robot.py runs in the openpi
test, in the openpi-client venv)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_robot_loop_example(sidecar, capsys):
    rows = _load("robot_loop").main(sidecar[0].grpc_address, steps=6, deadline_s=5.0)
    assert [r["step"] for r in rows] == list(range(6))
    assert all(r["scored"] and r["executed"] == (not r["help"]) for r in rows)
    assert '"steps": 6' in capsys.readouterr().out  # the episode summary from EndEpisode


def test_transformers_example(sidecar):
    pytest.importorskip("transformers")
    rows = _load("transformers_generate").main(sidecar[0].grpc_address, steps=2, deadline_s=5.0)
    assert len(rows) == 2 and all(r["scored"] and r["reason"] == "model" for r in rows)
