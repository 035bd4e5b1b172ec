"""Real `insight desk serve` processes: a request survives a restart and a SIGKILL (SQLite and
PostgreSQL), two replicas on one PostgreSQL answer one queue (long polls and concurrent clicks
across them), readiness when the database goes away, and the command's start-up checks."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from insight_desk.store import Store
from tests.desk.deskutil import ADA, BOB, DeskProcess, DeskThread, Http, body, new_id, until

pytestmark = pytest.mark.slow


def test_a_request_survives_a_restart(db_url: str, tmp_path: Path) -> None:
    desk = DeskProcess(db_url, tmp_path).start()
    rid = new_id()
    assert desk.http.put(rid, body()).status == 201
    assert desk.stop(signal.SIGTERM) == 0  # a clean stop
    assert "listening on http://127.0.0.1:" in desk.log.read_text()
    desk = DeskProcess(db_url, tmp_path).start()
    try:
        assert desk.http.wait(rid).json["state"] == "open"
        assert desk.http.answer(rid, "take_over").status == 200
        assert desk.http.put(rid, body()).status == 200  # the robot's retry after the restart
    finally:
        desk.stop()


def test_a_desk_killed_between_raise_and_answer_loses_nothing(db_url: str, tmp_path: Path) -> None:
    desk = DeskProcess(db_url, tmp_path).start()
    rids = [new_id() for _ in range(20)]
    for i, rid in enumerate(rids):
        assert desk.http.put(rid, body(step=i, robot_id=f"robot-{i}")).status == 201  # acknowledged ...
    desk.stop(signal.SIGKILL)  # ... then the desk dies without a chance to flush anything
    desk = DeskProcess(db_url, tmp_path).start()
    try:
        listed = desk.http.call("GET", "/api/v1/requests?state=open", token=ADA).json["requests"]
        assert [r["request_id"] for r in listed] == rids
        assert [r["step"] for r in listed] == list(range(20))
        for rid in rids:
            assert desk.http.answer(rid, "resume").status == 200
    finally:
        desk.stop()


@pytest.fixture
def replicas(pg_url: str, tmp_path: Path):
    a = DeskProcess(pg_url, tmp_path).start()
    try:
        b = DeskProcess(pg_url, tmp_path).start()
    except BaseException:
        a.stop()
        raise
    yield a, b
    for d in (a, b):
        d.stop()


def test_two_replicas_on_one_postgresql_answer_one_queue(replicas: tuple[DeskProcess, DeskProcess]) -> None:
    a, b = replicas
    rid = new_id()
    assert a.http.put(rid, body()).status == 201
    assert b.http.put(rid, body()).status == 200  # the robot's retry landing on the other replica
    listed = b.http.call("GET", "/api/v1/requests", token=BOB).json["requests"]
    assert [r["request_id"] for r in listed] == [rid]
    got: list = []
    waiter = threading.Thread(target=lambda: got.append(a.http.wait(rid, wait_s=30)))
    waiter.start()
    until(lambda: "insight_desk_answer_waiters 1.0" in a.http.call("GET", "/metrics").raw.decode(),
          what="the robot's long poll waiting on replica a")
    assert b.http.answer(rid, "take_over", token=BOB, note="on b").status == 200
    waiter.join(60)
    answer = got[0].json
    assert (answer["state"], answer["answer"], answer["answered_by"], answer["note"]) == (
        "answered", "take_over", "bob", "on b")
    # one queue: both replicas' gauges read it from the database
    for d in (a, b):
        assert "insight_desk_open_requests 0.0" in d.http.call("GET", "/metrics").raw.decode()


def test_two_operators_on_two_replicas_click_at_once(replicas: tuple[DeskProcess, DeskProcess]) -> None:
    a, b = replicas
    for _ in range(20):
        rid = new_id()
        a.http.put(rid, body())
        barrier = threading.Barrier(2)
        statuses: list[int] = []

        def click(url: str, token: str, rid: str = rid, barrier: threading.Barrier = barrier,
                  statuses: list[int] = statuses) -> None:
            h = Http(url)
            barrier.wait()
            statuses.append(h.answer(rid, "resume", token=token).status)

        threads = [threading.Thread(target=click, args=args) for args in ((a.url, ADA), (b.url, BOB))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert sorted(statuses) == [200, 409]


def test_readyz_503_when_the_postgresql_database_is_gone(pg_url: str, postgres) -> None:
    store = Store(pg_url)
    with DeskThread(store) as d:
        rid = new_id()
        assert d.http.put(rid, body()).status == 201
        assert d.http.call("GET", "/readyz").status == 200
        postgres.drop_db(pg_url)  # every connection terminated, the database dropped
        until(lambda: d.http.call("GET", "/readyz").status == 503, what="readyz 503")
        r = d.http.put(new_id(), body())
        assert r.status == 503 and r.error_field == "database"  # never acknowledged
        assert "insight_desk_database_up 0.0" in d.http.call("GET", "/metrics").raw.decode()
        assert 'insight_desk_errors_total{cause="database"}' in d.http.call("GET", "/metrics").raw.decode()
        assert d.http.call("GET", "/livez").status == 200  # alive: the orchestrator should not kill it
    store.close()


def _serve(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "insight_cli.main", "desk", "serve", *args],
                          capture_output=True, text=True, timeout=120)


def test_the_command_refuses_unsafe_or_broken_settings(tmp_path: Path) -> None:
    db = f"sqlite:///{tmp_path / 'd.sqlite3'}"
    out = _serve("--db", db, "--host", "0.0.0.0", "--port", "0")
    assert out.returncode == 2 and "host: expected TLS and both token files" in out.stderr
    (tmp_path / "ops").write_text("ada:short\n")
    out = _serve("--db", db, "--operator-token-file", str(tmp_path / "ops"))
    assert out.returncode == 2 and "operator_token_file" in out.stderr
    out = _serve("--db", "mysql://x")
    assert out.returncode == 2 and "db: expected sqlite:///PATH" in out.stderr
    out = _serve("--db", db, "--max-body-bytes", "1000")
    assert out.returncode == 2 and "max_body_bytes" in out.stderr
    (tmp_path / "robot").write_text("same-token-0123456789\n")
    (tmp_path / "ops").write_text("ada:same-token-0123456789\n")
    out = _serve("--db", db, "--robot-token-file", str(tmp_path / "robot"),
                 "--operator-token-file", str(tmp_path / "ops"))
    assert out.returncode == 2 and "tokens other than the robots'" in out.stderr
    out = _serve("--db", db, "--tls-cert", "x.pem")
    assert out.returncode == 2 and "tls_key" in out.stderr
