"""The examples a user copies run against a real sidecar (openpi_robot.py runs in the openpi
test, in the openpi-client venv), and so does the loop docs/robot-integration.md opens with."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from insight_client.grpc_client import HelpClient
from insight_client.logits import top_k_payload

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"
INTEGRATION_DOC = ROOT / "docs" / "robot-integration.md"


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


def test_robot_integration_doc_opens_with_a_loop_that_runs_as_pasted(sidecar, tmp_path):
    """The first code block of docs/robot-integration.md, saved as a file and run by a fresh Python
    against a real sidecar: only its address changes (the doc's 127.0.0.1:50051 -> the test's)."""
    text = INTEGRATION_DOC.read_text()
    lang, code = re.search(r"```(\w*)\n(.*?)```", text, re.S).groups()
    assert lang == "python" and code.count('"127.0.0.1:50051"') == 1, code
    address = sidecar[0].grpc_address
    with HelpClient(address, deadline_s=30.0) as warm:  # the model's first call outside the loop's 50 ms
        warm.score(top_k_payload(np.zeros((30, 2048), np.float32)).request("warm-up", "w", 0))
    (tmp_path / "loop.py").write_text(code.replace('"127.0.0.1:50051"', f'"{address}"'))
    done = subprocess.run([sys.executable, "loop.py"], capture_output=True, text=True, timeout=120,
                          cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    steps = re.findall(r"^step (\d+): (help|proceed) \((\w+)\)$", done.stdout, re.M)
    assert [int(s[0]) for s in steps] == list(range(10)), done.stdout
    assert any(reason == "model" for _, _, reason in steps), done.stdout  # the sidecar scored
    executed = done.stdout.count("    executed ")
    assert executed == sum(what == "proceed" for _, what, _ in steps), done.stdout
