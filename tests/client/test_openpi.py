"""openpi integration: HelpGatedPolicy against a real sidecar, our openpi-style websocket server
(metadata first, msgpack-numpy frames, /healthz, timing fields, errors as a text frame), and the
REAL `openpi-client` package from PyPI in its own venv (it needs numpy < 2) driving
`insight openpi-serve` (the policy behind it is a scripted stand-in, `scripted_policy.py`)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import urllib.request
import venv
from pathlib import Path

import numpy as np
import pytest

from insight_client.grpc_client import HelpClient
from insight_client.openpi.msgpack import packb, unpackb
from insight_client.openpi.policy import HELP_FIELDS, HelpGatedPolicy
from insight_client.openpi.server import PolicyServer
from insight_core.errors import InsightError
from tests.client.conftest import free_port
from tests.client.scripted_policy import make

pytest.importorskip("msgpack")
websockets_sync = pytest.importorskip("websockets.sync.client")
from websockets.exceptions import ConnectionClosed  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
OBS = {"state": np.array([0.1, 0.2, 0.3, 0.4], np.float32), "prompt": "reach"}


@pytest.mark.parametrize("form", ["openpi", "top_k"])
def test_gated_policy_adds_scalars_and_drops_token_arrays(sidecar, form):
    with HelpClient(sidecar[0].grpc_address, deadline_s=5.0) as c:
        policy = HelpGatedPolicy(make(form=form), c, robot_id="gate")
        out = policy.infer({**OBS, "insight_episode_id": f"ep-{form}"})
        again = policy.infer({**OBS, "insight_episode_id": f"ep-{form}"})
        failed = policy.infer({**OBS, "state": np.array([-1, 0, 0, 0], np.float32),
                               "insight_episode_id": f"ep-{form}"})
    assert set(out) == {"actions", "policy_timing", *HELP_FIELDS}  # no per-token arrays left
    assert out["actions"].shape == (10, 4)
    assert all(not isinstance(out[k], np.ndarray) for k in HELP_FIELDS)
    assert out["insight_scored"] and out["insight_reason"] == "model" and out["insight_model_version"]
    assert 0 <= out["insight_probability"] <= 1 and out["insight_episode_id"] == f"ep-{form}"
    assert (out["insight_step_index"], again["insight_step_index"]) == (0, 1)
    assert failed["insight_help"] and failed["insight_reason"] == "decode_failure"
    assert "insight_help_fields" in policy.metadata and policy.metadata["action_horizon"] == 10


def test_gated_policy_answers_help_when_the_sidecar_refuses(sidecar):
    """A refusal reaches the robot as help (reason rejected), never as a closed socket or proceed;
    and the reply carries the episode's state for the robot's EndEpisode."""
    with HelpClient(sidecar[0].grpc_address, deadline_s=5.0) as c:
        policy = HelpGatedPolicy(make(), c, robot_id="gate")
        refused = policy.infer({**OBS, "insight_robot_id": "not/an/id"})
        ok = policy.infer({**OBS, "insight_episode_id": "ep-end"})
        summary = c.end_episode("gate", "ep-end", "success", episode_state=ok["insight_episode_state"])
    assert refused["insight_help"] and not refused["insight_scored"]
    assert refused["insight_reason"] == "rejected"
    assert refused["insight_error"].startswith("INVALID_ARGUMENT: robot_id")
    assert refused["insight_episode_state"] == b"" and summary.episode.steps == 1


def test_gated_policy_over_zenoh(sidecar):
    pytest.importorskip("zenoh")
    from insight_client.zenoh_client import ZenohHelpClient

    with ZenohHelpClient(sidecar[1], deadline_s=5.0) as z:
        z.wait_ready(10)
        out = HelpGatedPolicy(make(form="top_k"), z, robot_id="gate-zenoh").infer(OBS)
    assert out["insight_scored"] and out["insight_reason"] == "model" and out["insight_model_version"]


def test_gated_policy_fail_safe_when_sidecar_is_down():
    with HelpClient(f"127.0.0.1:{free_port()}", deadline_s=0.1, fail_safe="proceed") as c:
        out = HelpGatedPolicy(make(), c).infer(OBS)
    assert not out["insight_scored"] and out["insight_reason"] == "fail_safe" and not out["insight_help"]
    assert math.isnan(out["insight_probability"]) and out["insight_error"].startswith("UNAVAILABLE")


def test_gated_policy_refuses_an_output_without_tokens(sidecar):
    class NoTokens:
        def infer(self, obs: dict) -> dict:
            return {"actions": np.zeros((2, 4))}

    with HelpClient(sidecar[0].grpc_address) as c, pytest.raises(InsightError, match="policy output"):
        HelpGatedPolicy(NoTokens(), c).infer(OBS)


def test_codec_refuses_object_arrays_and_bad_sizes():
    with pytest.raises(InsightError, match="array: expected a numpy dtype"):
        packb({"x": np.array([object()])})
    frame = bytearray(packb({"x": np.zeros(4, np.float32)}))
    assert unpackb(bytes(frame))["x"].shape == (4,)
    import msgpack

    bad = msgpack.packb({"x": {b"__ndarray__": True, b"data": b"\0" * 15, b"dtype": "<f4", b"shape": [4]}})
    with pytest.raises(InsightError, match="expected 16 bytes"):
        unpackb(bad)
    obj = msgpack.packb({"x": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}})
    with pytest.raises(InsightError, match="dtype"):
        unpackb(obj)


def test_policy_server_protocol(sidecar):
    with HelpClient(sidecar[0].grpc_address, deadline_s=5.0) as c, \
            PolicyServer(HelpGatedPolicy(make(), c), "127.0.0.1", 0).running() as port:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as r:
            assert (r.status, r.read()) == (200, b"OK\n")
        with websockets_sync.connect(f"ws://127.0.0.1:{port}", compression=None) as ws:
            meta = unpackb(ws.recv())  # metadata first
            assert meta["action_horizon"] == 10
            replies = []
            for _ in range(2):
                ws.send(packb(OBS))
                replies.append(unpackb(ws.recv()))
            assert "prev_total_ms" not in replies[0]["server_timing"]
            assert set(replies[1]["server_timing"]) == {"infer_ms", "prev_total_ms"}
            assert replies[1]["insight_scored"] and replies[1]["actions"].dtype == np.float32
            ws.send(packb({"no_state": 1}))  # the policy raises: a text frame, then close 1011
            err = ws.recv()
            assert isinstance(err, str) and err.startswith("KeyError")
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv()
            assert closed.value.rcvd.code == 1011


def _openpi_venv() -> Path:
    """A cached venv with the real openpi-client (created once, reused). openpi-client 0.1.2
    imports typing_extensions without declaring it, so that is installed beside it."""
    root = Path(os.environ.get("INSIGHT_OPENPI_VENV",
                               Path.home() / ".cache" / "insight-tests" / "openpi-venv"))
    py = root / "bin" / "python"
    probe = [str(py), "-c", "import openpi_client.action_chunk_broker, openpi_client.websocket_client_policy"]
    if py.exists() and subprocess.run(probe, capture_output=True).returncode == 0:
        return py
    venv.create(root, with_pip=True, clear=True)
    done = subprocess.run([str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check",
                           "openpi-client", "typing-extensions"], capture_output=True, text=True, timeout=900)
    if done.returncode != 0:
        pytest.skip(f"could not install openpi-client from the package index: {done.stderr[-500:]}")
    return py


@pytest.mark.slow
def test_real_openpi_client_against_insight_openpi_serve(sidecar):
    py = _openpi_venv()
    cmd = [sys.executable, "-m", "insight_cli.main", "openpi-serve",
           "--policy", "tests.client.scripted_policy:make", "--policy-arg", "horizon=5",
           "--port", "0", "--sidecar", sidecar[0].grpc_address, "--deadline", "5"]
    server = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        line = server.stdout.readline()
        assert line, f"insight openpi-serve exited with {server.wait(5)}"
        port = json.loads(line)["port"]
        done = subprocess.run([str(py), str(HERE / "openpi_client_probe.py"), "127.0.0.1", str(port)],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr[-3000:]
        got = json.loads(done.stdout.strip().splitlines()[-1])
        example = subprocess.run([str(py), str(ROOT / "examples" / "openpi_robot.py"), "--port", str(port)],
                                 capture_output=True, text=True, timeout=120)
        assert example.returncode == 0, example.stderr[-3000:]
        example_rows = [json.loads(line) for line in example.stdout.splitlines()]
    finally:
        server.terminate()
        server.wait(20)
    assert got["numpy"].startswith("1.")  # the client really ran on its own numpy < 2
    assert got["health"] == [200, "OK"]
    assert got["metadata"]["action_horizon"] == 5 and "insight_help_fields" in got["metadata"]
    assert got["keys"] == sorted({"actions", "policy_timing", "server_timing", *HELP_FIELDS})
    assert got["actions_shape"] == [5, 4] and got["actions_dtype"] == "float32"
    assert got["help_types"]["insight_help"] == "bool" and got["help_types"]["insight_reason"] == "str"
    assert got["scored"] and got["reason"] == "model" and got["model_version"]
    assert got["failed_reason"] == "decode_failure" and got["failed_help"]
    assert got["server_timing"] == ["infer_ms"] and got["policy_timing"] == ["infer_ms"]
    # ActionChunkBroker sliced actions per step and left the scalar help fields alone
    assert got["broker_action_shapes"] == [[4]] * 10
    assert got["broker_step_indices"] == [0] * 5 + [1] * 5
    assert [r["step"] for r in example_rows] == list(range(5))  # examples/openpi_robot.py ran too
