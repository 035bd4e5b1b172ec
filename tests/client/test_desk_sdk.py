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


def returns(fn, timeout_s: float = 60.0):
    """fn()'s result, asserting it returned well within timeout_s (not after a long wait of its own)."""
    got: list = []
    t = threading.Thread(target=lambda: got.append(fn()), daemon=True)
    t.start()
    t.join(timeout_s)
    assert not t.is_alive() and got, "it did not return"
    return got[0]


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
        assert returns(lambda: c.wait_for_answer(request, 600)) is None  # at once: no answer will come
        assert c.poll_answer(request) is None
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
                          ({"url": "http://h:1", "max_pending_bytes": 0}, "max_pending_bytes"),
                          ({"url": "http://h:1", "max_watched": True}, "max_watched"),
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


def test_a_lone_surrogate_is_refused_at_raise_time_naming_the_field(client):
    for kwargs, field in [({"task": "cam \udcff"}, "task"), ({"robot_id": "arm-\ud800"}, "robot_id"),
                          ({"episode_id": "\udcff"}, "episode_id"),
                          ({"model_version": "v\udcff"}, "model_version")]:
        with pytest.raises(InsightError) as e:
            client.raise_help(decision(), **kwargs)
        assert e.value.field == field and "surrogate" in str(e.value), kwargs
    assert client.stats.raised == 0


def test_a_request_the_desk_keeps_putting_off_does_not_hold_up_the_next(tmp_path):
    """arm-1 holds its one open request (max_open_per_robot=1): its next one gets 429 on every
    attempt; arm-2's request, queued behind it, is acknowledged all the same."""
    with DeskThread(tmp_path / "desk.sqlite3", max_open_per_robot=1) as desk, \
            DeskClient(desk.url, token=ROBOT_TOKEN, retry_s=0.05) as c:
        first = c.raise_help(decision(step=1))
        until(lambda: first.acknowledged, what="the first request")
        stuck = c.raise_help(decision(step=2))
        until(lambda: stuck.attempts >= 2, what="the stuck request's retries")
        other = c.raise_help(decision(step=3), robot_id="arm-2")
        until(lambda: other.acknowledged, what="the next request, past the stuck one")
        assert stuck.state == "pending" and c.stats.unreachable >= 2 and c.stats.rejected == 0
        answer(desk.url, first.request_id, "resume")
        until(lambda: stuck.acknowledged, what="the stuck request once its robot's slot is free")
        assert {r["request_id"] for r in open_requests(desk.url)} == {stuck.request_id, other.request_id}


def test_the_watched_set_is_capped_and_asking_again_watches_again(desk):
    with DeskClient(desk.url, token=ROBOT_TOKEN, retry_s=0.05, max_watched=2) as c:
        rs = [c.raise_help(decision(step=i)) for i in range(3)]
        until(lambda: all(r.acknowledged for r in rs), what="three acknowledgments")
        assert [c.poll_answer(r) for r in rs] == [None, None, None]
        assert c.stats.unwatched == 1 and set(c._watched) == {rs[1].request_id, rs[2].request_id}
        answer(desk.url, rs[0].request_id, "abort")
        until(lambda: c.poll_answer(rs[0]) is not None, what="the answer of the request asked about again")
        assert c.stats.unwatched == 2 and rs[1].request_id not in c._watched
        c.forget(rs[2])  # the robot no longer waits for it: not polled any more, still at the desk
        assert c._watched == {} and rs[2].state == "acknowledged"
        assert len(open_requests(desk.url)) == 2


def test_forget_a_pending_request_and_it_is_never_sent(tmp_path):
    port = free_port()
    with DeskClient(f"http://127.0.0.1:{port}", token=ROBOT_TOKEN, retry_s=0.05) as c:
        gone = c.raise_help(decision(step=1))
        c.forget(gone)
        assert gone.state == "closed" and "forgotten" in gone.error
        assert returns(lambda: c.wait_for_answer(gone, 600)) is None
        kept = c.raise_help(decision(step=2))
        with DeskThread(tmp_path / "desk.sqlite3", port) as desk:
            until(lambda: kept.acknowledged, what="the kept request")
            assert [r["request_id"] for r in open_requests(desk.url)] == [kept.request_id]


def test_over_max_pending_bytes_a_request_is_dropped():
    frame = JPEG[:4] + b"\x00" * 100_000  # ~134 KB as base64
    with DeskClient(f"http://127.0.0.1:{free_port()}", retry_s=0.05, max_pending_bytes=200_000) as c:
        kept = c.raise_help(decision(step=0), frame_jpeg=frame)
        dropped = c.raise_help(decision(step=1), frame_jpeg=frame)
        small = c.raise_help(decision(step=2))  # a frameless request still fits
        assert (kept.state, dropped.state, small.state) == ("pending", "dropped", "pending")
        assert "max_pending_bytes" in dropped.error and c.stats.dropped == 1
        assert returns(lambda: c.wait_for_answer(dropped, 600)) is None


def test_a_request_the_desk_lost_is_raised_again_only_within_max_pending(tmp_path):
    """The desk restarts on a new database (it lost the request: 404): the client raises it again,
    unless max_pending unacknowledged requests are queued already: then it is dropped."""
    first = DeskThread(tmp_path / "one.sqlite3").start()
    port = first.port
    with DeskClient(first.url, token=ROBOT_TOKEN, retry_s=0.05, max_pending=1) as c:
        lost = c.raise_help(decision(step=1))
        until(lambda: lost.acknowledged, what="the acknowledgment")
        first.stop()
        with DeskThread(tmp_path / "two.sqlite3", port, max_open_per_robot=1) as desk:
            held = c.raise_help(decision(step=2))
            until(lambda: held.acknowledged, what="arm-1's one open request on the new desk")
            stuck = c.raise_help(decision(step=3))  # 429 on every attempt: the queue is full
            until(lambda: stuck.attempts >= 1, what="an attempt")
            assert returns(lambda: c.wait_for_answer(lost, 600)) is None
            assert lost.state == "dropped" and "max_pending" in lost.error
            assert stuck.state == "pending"
            assert [r["request_id"] for r in open_requests(desk.url)] == [held.request_id]


def test_a_long_poll_refused_for_too_many_waiters_falls_back_to_plain_polls(tmp_path):
    """max_waiters=1 and another robot's long poll holds the slot: the client's long poll gets 503
    (wait_s), it polls plainly and gets the answer while that long poll still holds the slot."""
    with DeskThread(tmp_path / "desk.sqlite3", max_waiters=1) as desk, \
            DeskClient(desk.url, token=ROBOT_TOKEN, retry_s=0.05) as c:
        held, mine = c.raise_help(decision(step=1)), c.raise_help(decision(step=2))
        until(lambda: held.acknowledged and mine.acknowledged, what="two acknowledgments")
        def hold() -> None:  # until this long poll holds the slot (a probe may hold it a moment)
            while call(f"{desk.url}/api/v1/requests/{held.request_id}/answer?wait_s=30",
                       token=ROBOT_TOKEN)[0] == 503:
                pass

        slot = threading.Thread(target=hold, daemon=True)
        slot.start()
        probe = f"{desk.url}/api/v1/requests/{mine.request_id}/answer?wait_s=0.1"
        until(lambda: call(probe, token=ROBOT_TOKEN)[0] == 503, what="the only long-poll slot taken")
        got: list = []
        waiter = threading.Thread(target=lambda: got.append(c.wait_for_answer(mine, 60)), daemon=True)
        waiter.start()
        until(lambda: c.stats.plain_polls >= 1, what="the refused long poll")
        answer(desk.url, mine.request_id, "resume", "plain")
        waiter.join(60)
        assert got and got[0] is not None and (got[0].answer, got[0].note) == ("resume", "plain")
        assert slot.is_alive()  # the answer came by a plain poll, not after the slot freed
        answer(desk.url, held.request_id, "abort")
        slot.join(60)


def test_a_reply_about_another_request_is_never_taken():
    """A server on loopback (a misrouting proxy, say) that acknowledges and answers naming another
    request id: the acknowledgment is not taken while it names another id, and neither is the
    answer: the robot stays stopped."""
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    seen: dict[str, str] = {}

    class Misrouting(BaseHTTPRequestHandler):
        def reply(self, body: dict) -> None:
            data = json.dumps(body).encode()
            self.send_response(201 if self.command == "PUT" else 200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def do_PUT(self) -> None:
            self.rfile.read(int(self.headers["Content-Length"]))
            rid = self.path.rsplit("/", 1)[1]
            puts = seen.setdefault(rid, "")
            seen[rid] = puts + "p"
            self.reply({"request_id": rid if len(seen[rid]) > 2 else "f" * 32, "state": "open"})

        def do_GET(self) -> None:
            self.reply({"state": "answered", "request_id": "f" * 32, "answer": "resume", "note": "",
                        "answered_by": "someone", "answered_at": 1.0})

        def log_message(self, *args: object) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Misrouting)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        with DeskClient(f"http://127.0.0.1:{server.server_port}", retry_s=0.05) as c:
            request = c.raise_help(decision())
            until(lambda: request.acknowledged, what="the acknowledgment naming the request")
            assert request.attempts == 3 and c.stats.unreachable >= 2
            assert c.wait_for_answer(request, 0.5) is None and c.poll_answer(request) is None
            assert request.state == "acknowledged" and c.stats.answered == 0
    finally:
        server.shutdown()
        server.server_close()
