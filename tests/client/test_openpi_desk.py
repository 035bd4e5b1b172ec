"""openpi-serve with a help desk: the real openpi websocket server (`PolicyServer` over
`HelpGatedPolicy`, and `insight openpi-serve --desk-url` as a child process), a real sidecar and a
real desk. A help decision raises one request per help streak; while it is open every reply
withholds the chunk and names it; the answer reaches the robot in a reply; the next help step
raises a new request; the observation's camera frame goes with the request."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("aiohttp")
pytest.importorskip("msgpack")
websockets_sync = pytest.importorskip("websockets.sync.client")

from insight_client.desk import DeskClient  # noqa: E402
from insight_client.grpc_client import HelpClient  # noqa: E402
from insight_client.openpi.desk_gate import DESK_FIELDS  # noqa: E402
from insight_client.openpi.msgpack import packb, unpackb  # noqa: E402
from insight_client.openpi.policy import HELP_FIELDS, HelpGatedPolicy  # noqa: E402
from insight_client.openpi.server import PolicyServer  # noqa: E402
from tests.client.desk_server import OPERATOR, ROBOT_TOKEN, DeskThread, answer, call, open_requests  # noqa: E402
from tests.client.scripted_policy import make  # noqa: E402
from tests.desk.deskutil import until  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
JPEG = b"\xff\xd8\xff\xe0" + bytes(range(200))
OK = np.array([0.1, 0.2, 0.3, 0.4], np.float32)
FAILED = np.array([-1.0, 0.2, 0.3, 0.4], np.float32)  # the scripted policy reports decode_failed: help


def obs(state: np.ndarray, episode: str = "ep-desk", **extra) -> dict:
    return {"state": state, "prompt": "reach", "insight_robot_id": "arm-7", "insight_episode_id": episode,
            "insight_task": "reach the cup", **extra}


@pytest.fixture
def desk(tmp_path):
    with DeskThread(tmp_path / "desk.sqlite3") as d:
        yield d


def test_openpi_replies_carry_the_request_and_the_answer(sidecar, desk):
    with HelpClient(sidecar[0].grpc_address, deadline_s=5.0) as sc, \
            DeskClient(desk.url, token=ROBOT_TOKEN, retry_s=0.05) as dc:
        server = PolicyServer(HelpGatedPolicy(make(), sc, robot_id="gate", desk=dc), port=0)
        with server.running() as port, \
                websockets_sync.connect(f"ws://127.0.0.1:{port}", compression=None) as ws:
            meta = unpackb(ws.recv())
            assert meta["insight_help_fields"] == [*HELP_FIELDS, *DESK_FIELDS]

            def step(state, **extra) -> dict:
                ws.send(packb(obs(state, **extra)))
                return unpackb(ws.recv())

            first = step(FAILED, insight_frame_jpeg=JPEG)  # help: a request is raised
            rid = first["insight_desk_request"]
            assert first["insight_help"] and first["insight_reason"] == "decode_failure"
            assert len(rid) == 32 and first["insight_desk_state"] in ("pending", "acknowledged")
            assert first["insight_desk_answer"] == "" and "insight_frame_jpeg" not in first
            assert all(not isinstance(first[k], np.ndarray) for k in DESK_FIELDS)
            until(lambda: dc.stats.acknowledged == 1, what="the acknowledgment")
            # while it is open: the same request, the chunk withheld whatever the step's decision
            for state in (OK, FAILED, OK):
                r = step(state)
                got = (r["insight_desk_request"], r["insight_help"], r["insight_desk_answer"])
                assert got == (rid, True, "")
            rows = open_requests(desk.url)
            assert [row["request_id"] for row in rows] == [rid]  # one request for the whole streak
            assert (rows[0]["robot_id"], rows[0]["episode_id"], rows[0]["step"], rows[0]["task"]) == (
                "arm-7", "ep-desk", 0, "reach the cup")
            assert rows[0]["reason"] == "decode_failure" and rows[0]["has_frame"]
            assert rows[0]["decisions"][0][0] == 0 and rows[0]["decisions"][0][2] == 1
            status, got = call(f"{desk.url}/api/v1/requests/{rid}")
            assert status == 200 and got["model_version"]
            answer(desk.url, rid, "resume", "false alarm")
            replies = []
            until(lambda: replies.append(step(OK)) or replies[-1]["insight_desk_answer"] != "",
                  what="the answer in a reply")
            answered = replies[-1]
            want = [rid, "answered", "resume", "false alarm", OPERATOR, ""]
            assert [answered[k] for k in DESK_FIELDS] == want
            assert all(r["insight_help"] for r in replies[:-1])  # withheld until the answer came
            again = step(FAILED)  # a new help streak: a new request
            assert again["insight_desk_request"] not in ("", rid) and again["insight_help"]
            other = step(FAILED, episode="ep-other")  # another episode: its own request
            assert other["insight_desk_request"] not in ("", rid, again["insight_desk_request"])
            until(lambda: len(open_requests(desk.url)) == 2, what="two open requests")


def test_insight_openpi_serve_with_desk_flags(sidecar, desk, tmp_path):
    token = tmp_path / "robot.token"
    token.write_text(ROBOT_TOKEN + "\n")
    cmd = [sys.executable, "-m", "insight_cli.main", "openpi-serve",
           "--policy", "tests.client.scripted_policy:make", "--port", "0", "--sidecar",
           sidecar[0].grpc_address, "--deadline", "5", "--desk-url", desk.url,
           "--desk-token-file", str(token), "--desk-retry", "0.05"]
    server = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        line = server.stdout.readline()
        assert line, f"insight openpi-serve exited with {server.wait(5)}"
        port = json.loads(line)["port"]
        with websockets_sync.connect(f"ws://127.0.0.1:{port}", compression=None) as ws:
            ws.recv()
            ws.send(packb(obs(FAILED, episode="ep-cli")))
            reply = unpackb(ws.recv())
        until(lambda: [r["request_id"] for r in open_requests(desk.url)] == [reply["insight_desk_request"]],
              what="the request at the desk")
    finally:
        server.terminate()
        server.wait(20)
    bad = subprocess.run([*cmd[:9], "none", "--desk-url", desk.url], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode != 0 and "--desk-url" in bad.stderr
