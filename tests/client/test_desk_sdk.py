"""insight_client.desk.DeskClient against a real desk (insight_desk.app over a SQLite file, on
loopback): a request raised while the desk is down is acknowledged once it starts (retried and
counted, never raised into the caller), answers come back by long poll or by non-blocking poll,
a retried PUT is idempotent, a refused token is counted as rejected and never answers, bounds are
checked at raise time, and TLS with a CA file works."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

pytest.importorskip("aiohttp")

from insight_client.decision import HelpDecision  # noqa: E402
from insight_client.desk import DEFAULT_MAX_FRAME_BYTES, MAX_DECISIONS, DeskAnswer, DeskClient  # noqa: E402
from insight_core.errors import InsightError  # noqa: E402
from tests.client.conftest import free_port  # noqa: E402
from tests.client.desk_server import (  # noqa: E402
    OPERATOR,
    OPERATOR_TOKEN,
    ROBOT_TOKEN,
    DeskThread,
    answer,
    call,
    open_requests,
)
from tests.desk.deskutil import until  # noqa: E402

JPEG = b"\xff\xd8\xff\xe0" + b"\x00" * 60


def decision(step: int = 3, probability: float | None = 0.91, reason: str = "model", help_: bool = True):
    return HelpDecision(help=help_, scored=probability is not None, reason=reason, source="sidecar",
                        robot_id="arm-1", episode_id="ep-1", step_index=step, probability=probability,
                        model_version="v-test")


@pytest.fixture
def desk(tmp_path):
    with DeskThread(tmp_path / "desk.sqlite3") as d:
        yield d


@pytest.fixture
def client(desk):
    with DeskClient(desk.url, token=ROBOT_TOKEN, retry_s=0.05) as c:
        yield c


def test_desk_down_raise_returns_at_once_and_is_acknowledged_once_the_desk_starts(tmp_path):
    port = free_port()
    with DeskClient(f"http://127.0.0.1:{port}", token=ROBOT_TOKEN, retry_s=0.05) as c:
        request = c.raise_help(decision(), task="pick the cup", decisions=[[0, 0.1, 0], [3, 0.91, 1]],
                               frame_jpeg=JPEG)
        assert request.state == "pending" and not request.acknowledged  # returned with the desk down
        assert len(request.request_id) == 32 and int(request.request_id, 16) >= 0
        until(lambda: c.stats.unreachable >= 3, what="failed attempts")
        assert c.wait_for_answer(request, 0.2) is None  # the robot stays stopped
        assert c.poll_answer(request) is None
        with DeskThread(tmp_path / "desk.sqlite3", port) as desk:
            until(lambda: request.acknowledged, what="the acknowledgment")
            stats = c.stats
            assert (stats.raised, stats.acknowledged, stats.rejected, stats.dropped) == (1, 1, 0, 0)
            assert stats.retries >= 2 and stats.unreachable >= 3
            rows = open_requests(desk.url)
            assert [r["request_id"] for r in rows] == [request.request_id]
            row = rows[0]
            assert (row["robot_id"], row["episode_id"], row["step"], row["probability"], row["reason"],
                    row["task"], row["model_version"], row["has_frame"]) == (
                "arm-1", "ep-1", 3, 0.91, "model", "pick the cup", "v-test", True)
            assert row["decisions"] == [[0, 0.1, 0], [3, 0.91, 1]]


def test_wait_for_answer_times_out_with_none_then_returns_the_answer(desk, client):
    request = client.raise_help(decision())
    assert client.wait_for_answer(request, 0.3) is None  # unanswered: None, the request stays open
    assert request.state == "acknowledged"
    got: list = []
    waiter = threading.Thread(target=lambda: got.append(client.wait_for_answer(request, 60)))
    waiter.start()
    until(lambda: client.stats.acknowledged == 1)
    answered = answer(desk.url, request.request_id, "take_over", "gripper slipped")
    waiter.join(90)
    assert got == [DeskAnswer("take_over", "gripper slipped", OPERATOR, answered["answered_at"])]
    assert request.state == "answered" and client.stats.answered == 1
    assert client.wait_for_answer(request, 0) == got[0]  # kept


def test_poll_answer_never_blocks_and_returns_the_answer(desk, client):
    request = client.raise_help(decision(step=7))
    assert client.poll_answer(request) is None
    until(lambda: request.acknowledged)
    answer(desk.url, request.request_id, "resume")
    until(lambda: client.poll_answer(request) is not None, what="the polled answer")
    a = client.poll_answer(request)
    assert (a.answer, a.note, a.answered_by) == ("resume", "", OPERATOR)


def test_a_retried_put_is_idempotent_and_other_content_conflicts(desk, client):
    request = client.raise_help(decision(), frame_jpeg=JPEG)
    until(lambda: request.acknowledged)
    url = f"{desk.url}/api/v1/requests/{request.request_id}"
    body = json.loads(request.encoded())  # the very bytes the client sent, sent again (a lost reply)
    status, row = call(url, "PUT", body, token=ROBOT_TOKEN)
    assert status == 200 and row["request_id"] == request.request_id
    status, err = call(url, "PUT", {**body, "step": 4}, token=ROBOT_TOKEN)
    assert status == 409, err
    assert len(open_requests(desk.url)) == 1


def test_a_bad_token_is_counted_as_rejected_and_never_answers(desk):
    with DeskClient(desk.url, token="not-the-robot-token-000", retry_s=0.05) as c:
        request = c.raise_help(decision())
        until(lambda: request.state == "rejected", what="the refusal")
        assert "HTTP 401" in request.error and "authorization" in request.error
        assert c.wait_for_answer(request, 0.2) is None and c.poll_answer(request) is None
        time.sleep(0.3)  # give a (wrong) retry the chance to happen
        stats = c.stats
        assert (stats.rejected, stats.acknowledged, stats.retries, request.attempts) == (1, 0, 0, 1)
    with DeskClient(desk.url, token=OPERATOR_TOKEN, retry_s=0.05) as c:  # an operator's token: 403
        request = c.raise_help(decision())
        until(lambda: request.state == "rejected")
        assert "HTTP 403" in request.error
    assert open_requests(desk.url) == []


def test_frame_and_field_bounds_are_checked_at_raise_time(desk, client):
    biggest = JPEG[:4] + b"\x00" * (DEFAULT_MAX_FRAME_BYTES - 4)
    with pytest.raises(InsightError) as e:
        client.raise_help(decision(), frame_jpeg=biggest + b"\x00")
    assert e.value.field == "frame_jpeg" and f"at most {DEFAULT_MAX_FRAME_BYTES} bytes" in str(e.value)
    with pytest.raises(InsightError) as e:
        client.raise_help(decision(), frame_jpeg=b"\x89PNG\r\n\x1a\n")
    assert e.value.field == "frame_jpeg" and "FF D8 FF" in str(e.value)
    bad = [({"robot_id": "r" * 129}, "robot_id"), ({"episode_id": ""}, "episode_id"),
           ({"task": "t" * 257}, "task"), ({"model_version": "m" * 129}, "model_version"),
           ({"decisions": [[0, 0.5, 1]] * (MAX_DECISIONS + 1)}, "decisions"),
           ({"decisions": [[0, 1.5, 1]]}, "decisions[0].probability"),
           ({"decisions": [[0, 0.5]]}, "decisions[0]")]
    for kwargs, field in bad:
        with pytest.raises(InsightError) as e:
            client.raise_help(decision(), **kwargs)
        assert e.value.field == field, kwargs
    with pytest.raises(InsightError) as e:
        client.raise_help(decision(help_=False))
    assert e.value.field == "decision.help"
    assert client.stats.raised == 0
    request = client.raise_help(decision(probability=None, reason="fail_safe"), frame_jpeg=biggest,
                                decisions=[[0, None, 1]] * MAX_DECISIONS)  # the largest the desk takes
    until(lambda: request.acknowledged, what="the largest request's acknowledgment")
    status, row = call(f"{desk.url}/api/v1/requests/{request.request_id}")
    assert status == 200 and row["probability"] is None and row["reason"] == "fail_safe"
    req = urllib.request.Request(f"{desk.url}/api/v1/requests/{request.request_id}/frame.jpg",
                                 headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"})
    with urllib.request.urlopen(req, timeout=30) as resp:
        assert resp.read() == biggest


def test_over_max_pending_a_request_is_dropped_not_queued():
    with DeskClient(f"http://127.0.0.1:{free_port()}", retry_s=0.05, max_pending=2) as c:
        kept = [c.raise_help(decision(step=i)) for i in range(2)]
        dropped = c.raise_help(decision(step=2))
        assert [r.state for r in kept] == ["pending", "pending"]
        assert dropped.state == "dropped" and "max_pending" in dropped.error
        assert c.wait_for_answer(dropped, 0.1) is None
        assert (c.stats.raised, c.stats.dropped) == (2, 1)
    assert [r.state for r in kept] == ["closed", "closed"]  # never acknowledged: never answered


def test_an_acknowledged_request_survives_a_desk_restart(tmp_path):
    db = tmp_path / "desk.sqlite3"
    desk = DeskThread(db).start()
    port = desk.port
    with DeskClient(desk.url, token=ROBOT_TOKEN, retry_s=0.05) as c:
        request = c.raise_help(decision())
        until(lambda: request.acknowledged)
        desk.stop()
        assert c.wait_for_answer(request, 0.3) is None  # desk down: no answer, counted
        assert c.stats.unreachable >= 1
        with DeskThread(db, port) as again:
            answer(again.url, request.request_id, "abort", "wrong object")
            a = c.wait_for_answer(request, 60)
        assert a is not None and (a.answer, a.note) == ("abort", "wrong object")


def test_https_with_a_ca_file(tmp_path):
    pytest.importorskip("cryptography")
    from tests.server.certs import make_pki

    pki = make_pki(tmp_path / "pki")
    with DeskThread(tmp_path / "desk.sqlite3", tls=(pki.server_cert, pki.server_key)) as desk:
        assert desk.url.startswith("https://")
        with DeskClient(desk.url, token=ROBOT_TOKEN, ca_file=str(pki.ca), retry_s=0.05) as c:
            request = c.raise_help(decision())
            until(lambda: request.acknowledged)
        with DeskClient(desk.url, token=ROBOT_TOKEN, retry_s=0.05) as c:  # the system CAs: not trusted
            request = c.raise_help(decision())
            until(lambda: c.stats.unreachable >= 2, what="TLS failures")
            assert request.state == "pending"


def test_bad_settings_are_refused():
    for kwargs, field in [({"url": "ftp://desk"}, "url"), ({"url": "http://h:1", "retry_s": 0}, "retry_s"),
                          ({"url": "http://h:1", "max_pending": 0}, "max_pending"),
                          ({"url": "http://h:1", "ca_file": "ca.pem"}, "ca_file"),
                          ({"url": "http://h:1", "token": "two words"}, "token")]:
        with pytest.raises(InsightError) as e:
            DeskClient(**kwargs)
        assert e.value.field == field


def test_the_integration_doc_desk_loop_runs_as_pasted(sidecar, tmp_path):
    """docs/robot-integration.md's help-desk block, saved and run by a fresh Python against a real
    sidecar and desk (only the addresses change), while an operator resumes every request."""
    text = (Path(__file__).resolve().parents[2] / "docs" / "robot-integration.md").read_text()
    section = text[text.index("## Asking a person: the help desk"):]
    lang, code = re.search(r"```(\w*)\n(.*?)```", section, re.S).groups()
    assert lang == "python" and code.count('"127.0.0.1:50051"') == code.count('"http://127.0.0.1:8470"') == 1
    with DeskThread(tmp_path / "desk.sqlite3", robot_tokens=None) as desk:
        address = sidecar[0].grpc_address
        code = code.replace('"127.0.0.1:50051"', f'"{address}"')
        code = code.replace('"http://127.0.0.1:8470"', f'"{desk.url}"')
        (tmp_path / "loop.py").write_text(code)
        stop, answered = threading.Event(), []

        def operator() -> None:
            while not stop.is_set():
                for r in open_requests(desk.url):
                    answered.append(answer(desk.url, r["request_id"], "resume")["step"])
                stop.wait(0.05)

        t = threading.Thread(target=operator, daemon=True)
        t.start()
        try:
            done = subprocess.run([sys.executable, "loop.py"], capture_output=True, text=True, timeout=300,
                                  cwd=tmp_path)
        finally:
            stop.set()
            t.join(30)
    assert done.returncode == 0, done.stderr
    lines = re.findall(r"^step (\d+): (.*)$", done.stdout, re.M)
    assert [int(n) for n, _ in lines] == list(range(6)), done.stdout
    resumed = [int(n) for n, what in lines if what == f"resume by {OPERATOR}"]
    assert resumed == answered != []  # the sidecar asked for help at least once, and the desk answered
    assert all(what in ("proceed", f"resume by {OPERATOR}") for _, what in lines)
