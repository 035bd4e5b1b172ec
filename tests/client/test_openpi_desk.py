"""openpi-serve with a help desk: the real openpi websocket server (`PolicyServer` over
`HelpGatedPolicy`, and `insight openpi-serve --desk-url` as a child process), a real sidecar and a
real desk. A help decision raises one request per help streak; while it is open every reply
withholds the chunk and names it; the answer reaches the robot in a reply; the next help step
raises a new request; the observation's camera frame goes with the request. Fail safe: abort and
take_over keep the episode withheld, resume releases the chunk of the step that delivers it, a
reconnect keeps withholding, a refused request keeps withholding, a task or id over the desk's
bounds is truncated (the socket stays open), and the episode state is bounded."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("aiohttp")
pytest.importorskip("msgpack")
websockets_sync = pytest.importorskip("websockets.sync.client")

from insight_client.decision import HelpDecision  # noqa: E402
from insight_client.desk import DeskClient  # noqa: E402
from insight_client.grpc_client import HelpClient  # noqa: E402
from insight_client.openpi.desk_gate import DESK_FIELDS, DeskGate, DeskGates  # noqa: E402
from insight_client.openpi.msgpack import packb, unpackb  # noqa: E402
from insight_client.openpi.policy import HELP_FIELDS, HelpGatedPolicy  # noqa: E402
from insight_client.openpi.server import PolicyServer  # noqa: E402
from insight_core.errors import InsightError  # noqa: E402
from tests.client.conftest import free_port  # noqa: E402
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


@contextlib.contextmanager
def served(sidecar, desk, token: str = ROBOT_TOKEN) -> Iterator[tuple[DeskClient, int]]:
    """openpi-serve over a real sidecar and desk: (the DeskClient, the websocket port)."""
    with HelpClient(sidecar[0].grpc_address, deadline_s=5.0) as sc, \
            DeskClient(desk.url, token=token, retry_s=0.05) as dc:
        server = PolicyServer(HelpGatedPolicy(make(), sc, robot_id="gate", desk=dc), port=0)
        with server.running() as port:
            yield dc, port


@contextlib.contextmanager
def connected(port: int) -> Iterator[Callable[..., dict]]:
    """One websocket connection: step(state, **obs extras) -> the reply."""
    with websockets_sync.connect(f"ws://127.0.0.1:{port}", compression=None) as ws:
        ws.recv()

        def step(state: np.ndarray, **extra) -> dict:
            ws.send(packb(obs(state, **extra)))
            return unpackb(ws.recv())

        yield step


def delivered(step: Callable[..., dict], state: np.ndarray, **extra) -> tuple[dict, list[dict]]:
    """Step until a reply carries the answer: (that reply, the replies before it)."""
    replies: list[dict] = []
    until(lambda: replies.append(step(state, **extra)) or replies[-1]["insight_desk_answer"] != "",
          what="the answer in a reply")
    return replies[-1], replies[:-1]


def test_abort_and_take_over_keep_withholding_the_episode(sidecar, desk):
    with served(sidecar, desk) as (dc, port), connected(port) as step:
        rid = step(FAILED)["insight_desk_request"]
        until(lambda: dc.stats.acknowledged == 1, what="the acknowledgment")
        answer(desk.url, rid, "abort", "wrong cup")
        got, before = delivered(step, OK)  # delivered on a step the model (mostly) calls fine
        assert all(r["insight_help"] for r in before)
        assert (got["insight_help"], got["insight_desk_answer"], got["insight_desk_note"]) == (
            True, "abort", "wrong cup")
        for state in (OK, FAILED, OK):  # the episode is over: withheld, nothing raised
            r = step(state)
            assert (r["insight_help"], r["insight_desk_request"], r["insight_desk_answer"]) == (
                True, rid, "abort")
        assert open_requests(desk.url) == []
        rid2 = step(FAILED, episode="ep-2")["insight_desk_request"]
        until(lambda: dc.stats.acknowledged == 2, what="the second acknowledgment")
        answer(desk.url, rid2, "take_over")
        got, _ = delivered(step, OK, episode="ep-2")
        assert (got["insight_help"], got["insight_desk_answer"]) == (True, "take_over")
        r = step(OK, episode="ep-2")  # a person drives: the policy's chunks stay withheld
        assert (r["insight_help"], r["insight_desk_request"], r["insight_desk_answer"]) == (
            True, rid2, "take_over")


def test_resume_on_a_help_step_releases_that_chunk_once(sidecar, desk):
    with served(sidecar, desk) as (dc, port), connected(port) as step:
        rid = step(FAILED)["insight_desk_request"]
        until(lambda: dc.stats.acknowledged == 1, what="the acknowledgment")
        answer(desk.url, rid, "resume")
        got, before = delivered(step, FAILED)  # the step itself still asks for help
        assert all(r["insight_help"] and r["insight_desk_request"] == rid for r in before)
        assert (got["insight_help"], got["insight_desk_answer"], got["insight_reason"]) == (
            False, "resume", "decode_failure")  # released: this one chunk
        again = step(FAILED)  # the next help decision: a new request, withheld
        assert again["insight_help"] and again["insight_desk_request"] not in ("", rid)
        until(lambda: [r["request_id"] for r in open_requests(desk.url)] == [again["insight_desk_request"]],
              what="the new request at the desk")


def test_a_reconnect_mid_wait_keeps_withholding_then_gets_the_answer(sidecar, desk):
    with served(sidecar, desk) as (dc, port):
        with connected(port) as step:
            rid = step(FAILED)["insight_desk_request"]
        until(lambda: dc.stats.acknowledged == 1, what="the acknowledgment")
        with connected(port) as step:  # the same robot and episode on a new connection
            r = step(OK)
            assert (r["insight_help"], r["insight_desk_request"], r["insight_desk_answer"]) == (True, rid, "")
            answer(desk.url, rid, "resume")
            got, before = delivered(step, OK)
            assert all(r["insight_help"] for r in before)
            assert (got["insight_desk_request"], got["insight_desk_answer"], got["insight_help"]) == (
                rid, "resume", False)


def test_a_rejected_request_keeps_withholding_with_the_reason(sidecar, desk):
    with served(sidecar, desk, token="not-the-robot-token-000") as (dc, port), connected(port) as step:
        rid = step(FAILED)["insight_desk_request"]
        replies: list[dict] = []
        until(lambda: replies.append(step(OK)) or replies[-1]["insight_desk_state"] == "rejected",
              what="the refusal in a reply")
        assert all(r["insight_help"] and r["insight_desk_request"] == rid for r in replies)
        r = step(OK)  # refused is not "proceed"
        assert (r["insight_help"], r["insight_desk_state"]) == (True, "rejected")
        assert "HTTP 401" in r["insight_desk_error"]
        again = step(FAILED)  # the next help step raises again
        assert again["insight_help"] and again["insight_desk_request"] not in ("", rid)


def test_a_task_and_episode_id_over_the_desks_bounds_never_close_the_socket(sidecar, desk):
    with served(sidecar, desk) as (dc, port), connected(port) as step:
        long_episode = "e" * 200
        r = step(FAILED, insight_task="t" * 300, episode=long_episode)
        assert r["insight_help"] and r["insight_desk_error"] == "" and r["insight_desk_request"]
        until(lambda: dc.stats.acknowledged == 1, what="the acknowledgment")
        assert step(OK, episode=long_episode)["insight_help"]  # the socket is open; still withheld
        (row,) = open_requests(desk.url)
        assert (row["task"], row["episode_id"]) == ("t" * 256, "e" * 128)


def gate_decision(help_: bool, robot: str, episode: str) -> HelpDecision:
    return HelpDecision(help=help_, scored=True, reason="model", source="sidecar", robot_id=robot,
                        episode_id=episode, step_index=0, probability=0.9 if help_ else 0.1,
                        model_version="v-test")


def test_the_gate_on_decisions_of_either_kind(desk):
    """DeskGates over a real desk with decisions whose help is set here (the sidecar's OK steps sit
    near its threshold): abort and take_over on non-help steps withhold the rest of the episode,
    resume on a help step releases that one chunk, and a new episode starts afresh."""
    with DeskClient(desk.url, token=ROBOT_TOKEN, retry_s=0.05) as dc:
        gate = DeskGate(DeskGates(dc))

        def step(help_: bool, episode: str = "e1") -> dict:
            return gate.step(gate_decision(help_, "arm", episode), "arm", episode, "task", None)

        def answered(help_: bool, episode: str) -> dict:
            replies: list[dict] = []
            until(lambda: replies.append(step(help_, episode)) or replies[-1]["insight_desk_answer"],
                  what="the answer in a reply")
            assert all(r["insight_help"] for r in replies[:-1])
            return replies[-1]

        for kind, episode in (("abort", "e1"), ("take_over", "e2")):
            assert "insight_help" not in step(False, episode)  # nothing unresolved: the decision stands
            rid = step(True, episode)["insight_desk_request"]
            until(lambda: open_requests(desk.url) != [], what="the request at the desk")
            answer(desk.url, rid, kind)
            got = answered(False, episode)
            assert (got["insight_help"], got["insight_desk_answer"]) == (True, kind)
            for help_ in (False, True, False):  # the episode stays withheld, nothing raised
                r = step(help_, episode)
                assert (r["insight_help"], r["insight_desk_request"], r["insight_desk_answer"]) == (
                    True, rid, kind)
            assert open_requests(desk.url) == []
        rid = step(True, "e3")["insight_desk_request"]
        until(lambda: open_requests(desk.url) != [], what="the request at the desk")
        answer(desk.url, rid, "resume")
        got = answered(True, "e3")  # the step itself asks for help: released all the same
        assert (got["insight_help"], got["insight_desk_answer"]) == (False, "resume")
        assert "insight_help" not in step(False, "e3")  # resolved: the decision stands
        again = step(True, "e3")
        assert again["insight_help"] and again["insight_desk_request"] not in ("", rid)


def test_the_gate_keeps_withholding_a_refused_request(desk):
    with DeskClient(desk.url, token="not-the-robot-token-000", retry_s=0.05) as dc:
        gate = DeskGate(DeskGates(dc))

        def step(help_: bool, episode: str = "e1") -> dict:
            return gate.step(gate_decision(help_, "arm", episode), "arm", episode, "task", None)

        rid = step(True)["insight_desk_request"]
        until(lambda: step(False)["insight_desk_state"] == "rejected", what="the refusal")
        r = step(False)
        assert (r["insight_help"], r["insight_desk_request"]) == (True, rid)
        assert "HTTP 401" in r["insight_desk_error"]
        again = step(True)  # a help step raises again
        assert again["insight_help"] and again["insight_desk_request"] not in ("", rid)
        assert "insight_help" not in step(False, "e2")  # a new episode: nothing unresolved


def test_the_gates_are_bounded_and_never_evict_an_unresolved_episode():
    """max_episodes=2 over a desk that is down (requests stay pending): a resolved episode is
    evicted for a new one; unresolved ones are not: the new episode is withheld, said why, until
    one ends (reset, or a new episode on its connection: its request forgotten by the client)."""
    with DeskClient(f"http://127.0.0.1:{free_port()}", token=ROBOT_TOKEN, retry_s=0.05) as dc:
        gates = DeskGates(dc, max_episodes=2)
        a, b, c, d = (DeskGate(gates) for _ in range(4))

        def step(gate: DeskGate, help_: bool, robot: str, episode: str) -> dict:
            return gate.step(gate_decision(help_, robot, episode), robot, episode, "task", None)

        assert step(a, True, "r1", "a")["insight_help"] is True  # pending: unresolved
        assert "insight_help" not in step(b, False, "r2", "b")  # resolved: the decision stands
        assert "insight_help" not in step(c, False, "r3", "c")  # b evicted for c
        assert len(gates) == 2
        step(c, True, "r3", "c")  # c unresolved too
        full = step(d, False, "r4", "d")
        assert full["insight_help"] is True and "max_episodes" in full["insight_desk_error"]
        request_a = a.gates._episodes[("r1", "a")].request
        a.reset()  # a's episode is over: its request forgotten (never sent)
        assert request_a.state == "closed" and "forgotten" in request_a.error
        assert "insight_help" not in step(d, False, "r4", "d")
        request_c = gates._episodes[("r3", "c")].request
        step(c, False, "r3", "c-next")  # c's connection moved on: c ended
        assert request_c.state == "closed" and ("r3", "c") not in gates._episodes
        with pytest.raises(InsightError):
            DeskGates(dc, max_episodes=0)


def test_a_request_the_client_refuses_is_withheld_with_the_reason():
    """An episode id the desk cannot take (a lone surrogate: no database stores it) raises
    nothing: every step of the episode is withheld, `insight_desk_error` naming the field."""
    with DeskClient(f"http://127.0.0.1:{free_port()}", token=ROBOT_TOKEN, retry_s=0.05) as dc:
        gate = DeskGate(DeskGates(dc))
        episode = "ep-\udcff"
        for help_ in (True, False, True):
            r = gate.step(gate_decision(help_, "arm", episode), "arm", episode, "task", None)
            got = (r["insight_help"], r["insight_desk_state"], r["insight_desk_request"])
            assert got == (True, "rejected", ""), r
            error = r["insight_desk_error"]
            assert error.startswith("not raised: episode_id") and "surrogate" in error
        assert dc.stats.raised == 0
