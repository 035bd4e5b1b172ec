"""`insight demo` end to end: a real sidecar with the shipped model, the Meta-World policy (a tiny
one trained here, `insight_sim.build.SMALL`) behind our openpi-style server, and the robot on the
real openpi-client in its own venv (created once under ~/.cache/insight-demo/robot-venv)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytest.importorskip("metaworld", reason="the sim extra is not installed")
pytest.importorskip("websockets")

from insight_core.default_model import shipped_checkpoint  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def small_policy(tmp_path_factory):
    from insight_sim.build import SMALL, build_policy

    folder = tmp_path_factory.mktemp("demo") / "policy"
    build_policy(SMALL, folder)
    return folder


@pytest.mark.parametrize("mode", ["gate", "observe"])
def test_insight_demo_prints_one_json_line_per_episode(small_policy, mode):
    if shipped_checkpoint() is None:
        pytest.skip("no shipped default model in this checkout")
    try:
        from insight_cli.demo import CACHE, robot_python

        robot_python(CACHE / "robot-venv")
    except subprocess.CalledProcessError as e:
        pytest.skip(f"could not build the robot venv from the package index: {e}")
    done = subprocess.run([sys.executable, "-m", "insight_cli.main", "demo", "--episodes", "2",
                           "--policy", str(small_policy), "--mode", mode, "--deadline", "2"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = [json.loads(line) for line in done.stdout.splitlines()]
    assert len(rows) == 2 and len({r["episode"] for r in rows}) == 2
    assert [r["task"] for r in rows] == ["push-v3", "pick-place-v3"]  # the training tasks in turn
    for r in rows:
        assert r["outcome"] in ("success", "failure") and r["mode"] == mode
        assert r["steps"] >= 1 and 0 <= r["help_steps"] <= r["steps"]
        assert r["sidecar_flags"] == r["help_steps"]  # the sidecar counted what the robot saw
        assert r["fail_safe_steps"] == 0  # a 2 s deadline on loopback
        if mode == "observe":
            assert r["operator_chunks"] == 0 and r["label_help_and_asked"] <= r["label_help_steps"]
        else:
            assert r["operator_chunks"] == r["help_steps"]
