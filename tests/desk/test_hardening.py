"""The desk's answers to the issue 31 review, each against a real desk (in-process on port 0, or a real
`insight desk serve` / `insight desk prune` process) on real SQLite files and a real PostgreSQL:
DNS rebinding (Host and Origin), lone surrogates, long polls of clients that hung up, a robot token
on an operator route, the answer's one statement, a replaced SQLite file, PostgreSQL's timeouts and
keepalives, retention (prune, the per-robot bound), answers_of over many ids, and the bounds the
review listed without tests."""

from __future__ import annotations

import base64
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.parse
from pathlib import Path

import pytest

from insight_core.errors import InsightError
from insight_desk.store import MAX_ANSWERED_PAGE, DatabaseError, NotFound, Store
from insight_desk.validate import NewRequest
from tests.desk.deskutil import ADA, JPEG, ROBOT, DeskThread, Http, body, metric, new_id, until


@pytest.fixture
def open_desk(sqlite_url: str):
    """A loopback desk without any token files: every caller is the local operator."""
    store = Store(sqlite_url)
    with DeskThread(store, operators=None, robot_tokens=None) as d:
        yield d
    store.close()


# --- finding 5: DNS rebinding ------------------------------------------------------------------


def test_a_foreign_host_gets_no_local_session(open_desk: DeskThread) -> None:
    """Without operator tokens only a loopback name or address (or the bound host) is served: a page
    reached through a rebound name (Host evil.example) gets 403 naming host, and no session."""
    port = urllib.parse.urlsplit(open_desk.url).port
    h = Http(open_desk.url)
    for path in ("/", "/api/v1/requests", "/api/v1/session"):
        r = h.call("GET", path, headers={"Host": f"evil.example:{port}"})
        assert r.status == 403 and r.error_field == "host", path
        assert "Set-Cookie" not in r.headers
    rid = new_id()
    assert h.put(rid, body(), token=None, headers={"Host": f"evil.example:{port}"}).status == 403
    for good in (f"127.0.0.1:{port}", f"localhost:{port}", "localhost", f"app.localhost:{port}",
                 f"[::1]:{port}", f"LOCALHOST.:{port}"):
        assert h.call("GET", "/api/v1/requests", headers={"Host": good}).status == 200, good
    for path in ("/livez", "/readyz", "/metrics"):  # scrapers may use any name
        assert h.call("GET", path, headers={"Host": "desk.internal"}).status == 200, path


def test_an_allowed_host_is_served(sqlite_url: str) -> None:
    store = Store(sqlite_url)
    with DeskThread(store, operators=None, robot_tokens=None, allowed_hosts=("desk.lan",)) as d:
        assert d.http.call("GET", "/api/v1/requests", headers={"Host": "desk.lan:8470"}).status == 200
        assert d.http.call("GET", "/api/v1/requests", headers={"Host": "other.lan"}).status == 403
    store.close()


def test_a_cross_origin_write_is_refused(open_desk: DeskThread) -> None:
    """A session cookie and its CSRF token from the page, sent with another site's Origin: 403 naming
    origin, the request stays open; the desk's own Origin answers."""
    base = open_desk.url
    h = Http(base)
    rid = new_id()
    assert h.put(rid, body(), token=None).status == 201
    # same-origin: the page's own form POSTs carry its Origin (under no-referrer they would send null)
    assert h.call("GET", "/").headers["Referrer-Policy"] == "same-origin"
    csrf = h.call("GET", "/api/v1/session").json["csrf"]
    port = urllib.parse.urlsplit(base).port
    # (the scheme is not compared: behind a TLS-terminating proxy the desk itself sees http)
    for origin in (f"http://evil.example:{port}", "null", f"http://127.0.0.1:{port + 1}",
                   f"http://localhost:{port}", "garbage", f"ftp://127.0.0.1:{port}"):
        r = h.call("POST", f"/api/v1/requests/{rid}/answer", json_body={"answer": "resume"},
                   headers={"X-CSRF-Token": csrf, "Origin": origin})
        assert r.status == 403 and r.error_field == "origin", origin
    assert h.wait(rid, token=None).json["state"] == "open"
    r = h.put(new_id(), body(), token=None, headers={"Origin": "http://evil.example"})
    assert r.status == 403 and r.error_field == "origin"
    r = h.call("POST", f"/api/v1/requests/{rid}/answer", json_body={"answer": "resume"},
               headers={"X-CSRF-Token": csrf, "Origin": base})
    assert r.status == 200 and r.json["answered_by"] == "local"


def test_origin_is_checked_with_operator_tokens_too(desk: DeskThread) -> None:
    """With token files the Host is not restricted (a proxy may use any name), but a state-changing
    request whose Origin is not its Host is refused all the same."""
    h, rid = desk.http, new_id()
    assert h.put(rid, body(), headers={"Host": "desk.example.com"}).status == 201
    assert h.call("GET", "/api/v1/requests", token=ADA, headers={"Host": "desk.example.com"}).status == 200
    r = h.answer(rid, headers={"Host": "desk.example.com", "Origin": "https://evil.example"})
    assert r.status == 403 and r.error_field == "origin"
    r = h.answer(rid, headers={"Host": "desk.example.com", "Origin": "https://desk.example.com"})
    assert r.status == 200


# --- finding 15: a robot token on an operator route ---------------------------------------------


def test_a_robot_token_is_never_an_operator(sqlite_url: str) -> None:
    store = Store(sqlite_url)
    with DeskThread(store, operators=None) as d:  # robot tokens, no operator tokens
        h, rid = d.http, new_id()
        assert h.put(rid, body()).status == 201
        for call in (lambda: h.call("GET", "/api/v1/requests", token=ROBOT),
                     lambda: h.answer(rid, token=ROBOT),
                     lambda: h.call("GET", f"/api/v1/requests/{rid}", token=ROBOT),
                     lambda: h.call("GET", "/api/v1/answered", token=ROBOT)):
            r = call()
            assert r.status == 403 and r.error_field == "authorization"
        assert h.wait(rid).json["state"] == "open"
        r = h.answer(rid, token="some-operator-token-0123456789")  # any other bearer: the local operator
        assert r.status == 200 and r.json["answered_by"] == "local"
    store.close()


# --- finding 3: lone surrogates -----------------------------------------------------------------


@pytest.mark.parametrize("name", ["robot_id", "episode_id", "reason", "task", "model_version"])
def test_a_lone_surrogate_is_400_naming_the_field(desk: DeskThread, name: str) -> None:
    r = desk.http.put(new_id(), body(**{name: "cam \udcff"}))  # json.dumps writes "\udcff"
    assert r.status == 400 and r.error_field == name, r.raw
    assert "surrogate" in r.json["error"]["expected"]
    assert desk.http.put(new_id(), body()).status == 201  # and the desk serves on


def test_a_surrogate_note_and_the_stores_own_mapping(desk: DeskThread) -> None:
    h, rid = desk.http, new_id()
    h.put(rid, body())
    r = h.answer(rid, note="ok \ud800")
    assert r.status == 400 and r.error_field == "note"
    assert h.wait(rid).json["state"] == "open"
    # Text that reaches the store unchecked: the database's UnicodeEncodeError is a 400-kind error.
    raw = NewRequest(new_id(), "robot-1", "ep-1", 1, None, "threshold", "x \udcff", "", [], None)
    with pytest.raises(InsightError) as e:
        desk.store.raise_request(raw)
    assert not isinstance(e.value, DatabaseError) and e.value.field == "body"
    text = h.call("GET", "/metrics").raw.decode()
    assert metric(text, 'insight_desk_errors_total{cause="internal"}') == 0


def test_decisions_help_is_0_or_1_not_a_bool(desk: DeskThread) -> None:
    for bad in (True, False, 1.0, 2):
        r = desk.http.put(new_id(), body(decisions=[[1, 0.5, bad]]))
        assert r.status == 400 and r.error_field == "decisions[0][2]", bad


# --- finding 8: long polls of clients that hung up ----------------------------------------------


def test_hung_up_long_polls_free_their_slots(sqlite_url: str) -> None:
    """N long polls (wait_s=30) opened and closed by their clients: the waiters gauge returns to 0
    well before their 30 s, and a full desk (max_waiters=N) takes a new long poll again."""
    n = 5
    store = Store(sqlite_url)
    with DeskThread(store, max_waiters=n) as d:
        rid = new_id()
        d.http.put(rid, body())
        parts = urllib.parse.urlsplit(d.url)
        socks = []
        for _ in range(n):
            s = socket.create_connection((parts.hostname, parts.port), timeout=30)
            s.sendall(f"GET /api/v1/requests/{rid}/answer?wait_s=30 HTTP/1.1\r\nHost: {parts.netloc}\r\n"
                      f"Authorization: Bearer {ROBOT}\r\n\r\n".encode())
            socks.append(s)
        until(lambda: d.desk.watch._count == n, what=f"{n} long polls waiting")
        assert d.http.wait(rid, wait_s=1).status == 503  # full
        for s in socks:
            s.close()

        def gauge() -> float:
            return metric(d.http.call("GET", "/metrics").raw.decode(), "insight_desk_answer_waiters")

        until(lambda: gauge() == 0, timeout_s=15, what="the waiters gauge back at 0")
        assert d.desk.watch._count == 0
        got = d.http.wait(rid, wait_s=0.5)
        assert got.status == 200 and got.json["state"] == "open"
    store.close()


# --- finding 14: the answer in one statement ----------------------------------------------------


def test_the_answer_comes_back_from_its_update(sqlite_url: str) -> None:
    """The answered row is what UPDATE ... RETURNING gave: one statement, no read after the commit
    that could fail and report a committed answer as refused."""
    store = Store(sqlite_url)
    rid = new_id()
    store.raise_request(NewRequest(rid, "robot-1", "ep-1", 1, None, "threshold", "", "", [], JPEG))
    statements: list[str] = []
    store._conn().set_trace_callback(statements.append)
    row = store.answer(rid, "abort", "n", "ada")
    store._conn().set_trace_callback(None)
    assert [s.split()[0] for s in statements] == ["UPDATE"] and "RETURNING" in statements[0]
    assert (row["state"], row["answer"], row["answered_by"], row["has_frame"]) == ("answered", "abort",
                                                                                   "ada", True)
    with pytest.raises(InsightError, match="already answered abort by ada"):
        store.answer(rid, "resume", "", "bob")
    with pytest.raises(NotFound):
        store.answer(new_id(), "resume", "", "bob")
    store.close()


# --- finding 12: a replaced SQLite file ---------------------------------------------------------


def test_a_replaced_sqlite_file_refuses_every_write(desk: DeskThread, sqlite_url: str) -> None:
    """Threads already connected must not commit into the unlinked file: every call checks first."""
    path = Path(sqlite_url[len("sqlite:///"):])
    h = desk.http
    for _ in range(20):  # connect the pool's threads
        assert h.put(new_id(), body(robot_id=f"r-{new_id()[:6]}")).status == 201
    desk.store.raise_request(NewRequest(new_id(), "robot-x", "ep-1", 1, None, "threshold", "", "", [], None))
    copy = path.with_name("copy.sqlite3")
    shutil.copy(path, copy)
    os.replace(copy, path)  # a new inode under the same name
    for _ in range(10):
        r = h.put(new_id(), body(robot_id=f"r-{new_id()[:6]}"))
        assert r.status == 503 and "replaced" in r.json["error"]["got"]
    with pytest.raises(DatabaseError, match="replaced"):
        desk.store.raise_request(NewRequest(new_id(), "robot-y", "ep-1", 1, None, "threshold", "", "", [],
                                            None))


# --- finding 10: PostgreSQL timeouts ------------------------------------------------------------


def test_postgres_connections_have_timeouts_and_keepalives(pg_url: str) -> None:
    store = Store(pg_url + "?options=-c%20application_name%3Ddesk-test", statement_timeout_s=0.5)
    conn = store._conn()
    params = conn.info.get_parameters()
    assert (params["keepalives"], params["keepalives_idle"], params["connect_timeout"]) == ("1", "30", "5")
    assert conn.execute("SHOW statement_timeout").fetchone()[0] == "500ms"
    assert conn.execute("SHOW application_name").fetchone()[0] == "desk-test"  # the URL's options kept
    with pytest.raises(DatabaseError, match="cancel"):
        store._run(lambda c: c.execute("SELECT pg_sleep(5)").fetchone())  # test-only: a slow statement
    store.ping()  # the connection serves on
    store.close()


# --- finding 9: retention -----------------------------------------------------------------------


def test_prune_deletes_old_answered_requests_only(db_url: str, tmp_path: Path) -> None:
    now = [time.time() - 30 * 86400]
    store = Store(db_url, clock=lambda: now[0])
    old, old_open, recent = new_id(), new_id(), new_id()
    for rid, frame in ((old, JPEG), (old_open, JPEG), (recent, None)):
        store.raise_request(NewRequest(rid, "robot-1", "ep-1", 1, None, "threshold", "", "", [], frame))
    store.answer(old, "abort", "", "ada")  # answered 30 days ago
    now[0] = time.time()
    store.answer(recent, "resume", "", "ada")
    cmd = [sys.executable, "-m", "insight_cli.main", "desk", "prune", "--db", db_url]
    out = subprocess.run([*cmd, "--answered-before-days", "7"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "deleted 1 answered requests (1 with frames)" in out.stdout
    assert "kept 1 answered and 1 open" in out.stdout
    with pytest.raises(NotFound):
        store.get(old)
    assert store.get(old_open)["state"] == "open" and store.frame(old_open) == JPEG
    assert store.get(recent)["state"] == "answered"
    again = subprocess.run([*cmd, "--answered-before-days", "0"], capture_output=True, text=True,
                           timeout=120)
    assert "deleted 1 answered requests (0 with frames)" in again.stdout
    assert store.get(old_open)["state"] == "open"  # never an open one
    for bad in ("-1", "nan", "1e9"):
        out = subprocess.run([*cmd, "--answered-before-days", bad], capture_output=True, text=True,
                             timeout=120)
        assert out.returncode != 0 and "answered_before_days" in out.stderr, bad
    store.close()


def test_open_requests_per_robot_are_bounded(sqlite_url: str) -> None:
    store = Store(sqlite_url, max_open_per_robot=2)
    with DeskThread(store) as d:
        h = d.http
        a, b, c = new_id(), new_id(), new_id()
        assert h.put(a, body()).status == 201 and h.put(b, body()).status == 201
        r = h.put(c, body())
        assert r.status == 429 and r.error_field == "robot_id" and r.headers["Retry-After"] == "1"
        assert "robot-1" in r.json["error"]["got"] and "at most 2" in r.json["error"]["expected"]
        assert h.put(a, body()).status == 200  # a retry of a held one still answers
        assert h.put(new_id(), body(robot_id="robot-2")).status == 201  # another robot
        h.answer(a, "resume")
        assert h.put(c, body()).status == 201
        text = h.call("GET", "/metrics").raw.decode()
        assert metric(text, 'insight_desk_errors_total{cause="too_many"}') == 1
    store.close()
    with pytest.raises(InsightError, match="^max_open_per_robot"):
        Store(sqlite_url, max_open_per_robot=0)


# --- finding 13: answers_of over many ids -------------------------------------------------------


def test_answers_of_reads_any_number_of_ids(store: Store) -> None:
    """More ids than any database takes bound variables in one statement (SQLite 32766, or 250000 in
    Debian's build; PostgreSQL 65535): read in chunks."""
    rid = new_id()
    store.raise_request(NewRequest(rid, "robot-1", "ep-1", 1, None, "threshold", "", "", [], None))
    store.answer(rid, "take_over", "", "ada")
    ids = [new_id() for _ in range(260_000)] + [rid]
    assert list(store.answers_of(ids)) == [rid]
    assert store.answers_of([]) == {}


# --- finding 11: bounds -------------------------------------------------------------------------


def test_session_and_login_nonce_expire() -> None:
    from insight_desk.auth import LOGIN_MAX_AGE_S, SESSION_MAX_AGE_S, Signer

    now = [1_000_000.0]
    signer = Signer(b"k" * 32, clock=lambda: now[0])
    value, s = signer.session("ada")
    cookie, nonce = signer.login_nonce()
    now[0] += LOGIN_MAX_AGE_S
    assert signer.login_ok(cookie, nonce)
    now[0] += 1
    assert not signer.login_ok(cookie, nonce)
    now[0] = 1_000_000.0 + SESSION_MAX_AGE_S
    assert signer.open_session(value) == s
    now[0] += 1
    assert signer.open_session(value) is None
    now[0] = 1_000_000.0 - 10  # issued in the future: refused too
    assert signer.open_session(value) is None


def test_a_short_session_key_is_refused(tmp_path: Path) -> None:
    from insight_desk.auth import read_session_key

    key = tmp_path / "key"
    key.write_bytes(b"s" * 31)
    with pytest.raises(InsightError, match="^session_key_file"):
        read_session_key(str(key))
    key.write_bytes(b"s" * 32)
    assert read_session_key(str(key)) == b"s" * 32


def test_the_answered_export_is_bounded(desk: DeskThread) -> None:
    h = desk.http
    assert h.call("GET", f"/api/v1/answered?limit={MAX_ANSWERED_PAGE}", token=ADA).status == 200
    for query, name in ((f"limit={MAX_ANSWERED_PAGE + 1}", "limit"), ("limit=0", "limit"),
                        ("since=-1", "since"), ("since=1e12", "since"), ("since=nan", "since"),
                        ("since=1&after_id=XYZ", "request_id")):
        r = h.call("GET", f"/api/v1/answered?{query}", token=ADA)
        assert r.status == 400 and r.error_field == name, query
    with pytest.raises(InsightError, match="^limit"):
        desk.store.answered(None, "", MAX_ANSWERED_PAGE + 1)


def test_config_ranges() -> None:
    from insight_desk.app import MAX_WAITERS, DeskConfig

    DeskConfig(max_waiters=MAX_WAITERS).check()
    for name, value in (("max_waiters", 0), ("max_waiters", MAX_WAITERS + 1), ("max_frame_bytes", 1023),
                        ("max_frame_bytes", (64 << 20) + 1), ("max_open_per_robot", 0),
                        ("statement_timeout_s", 0.0), ("port", 65536)):
        with pytest.raises(InsightError, match=f"^{name}"):
            DeskConfig(**{name: value}).check()


# --- finding 16: cookies, the fallback login page ----------------------------------------------


def test_cookie_secure_behind_a_tls_proxy(sqlite_url: str) -> None:
    store = Store(sqlite_url)
    for secure in (False, True):
        with DeskThread(store, cookie_secure=secure) as d:
            r = d.http.call("GET", "/login")
            assert r.status == 200 and ("Secure" in r.headers["Set-Cookie"]) == secure
    store.close()


def test_the_fallback_login_page_links_the_stylesheet(sqlite_url: str, tmp_path: Path) -> None:
    from insight_desk.app import PAGE_DIR

    page = tmp_path / "page"
    page.mkdir()
    store = Store(sqlite_url)
    with DeskThread(store, page_dir=page) as d:
        text = d.http.call("GET", "/login").raw.decode()
        links = re.findall(r'href="/static/([\w.-]+)"', text)
        assert links and all((PAGE_DIR / name).is_file() for name in links), links
    store.close()


def test_frames_survive_until_pruned(sqlite_url: str) -> None:
    """A frame is stored with its request and read back as sent (what prune deletes with the row)."""
    store = Store(sqlite_url)
    with DeskThread(store) as d:
        rid = new_id()
        d.http.put(rid, body(frame_jpeg_b64=base64.b64encode(JPEG).decode()))
        assert d.http.call("GET", f"/api/v1/requests/{rid}/frame.jpg", token=ADA).raw == JPEG
    store.close()


def test_the_serve_flags_reach_the_desk(sqlite_url: str, tmp_path: Path) -> None:
    """`insight desk serve --max-open-per-robot 1 --cookie-secure --allowed-host ...`, a real process."""
    from tests.desk.deskutil import DeskProcess

    desk = DeskProcess(sqlite_url, tmp_path, args=["--max-open-per-robot", "1", "--cookie-secure",
                                                   "--statement-timeout-s", "5"]).start()
    try:
        assert desk.http.put(new_id(), body()).status == 201
        r = desk.http.put(new_id(), body())
        assert r.status == 429 and r.error_field == "robot_id"
        assert "Secure" in desk.http.call("GET", "/login").headers["Set-Cookie"]
    finally:
        desk.stop()
    bad = subprocess.run([sys.executable, "-m", "insight_cli.main", "desk", "serve", "--db", sqlite_url,
                          "--port", "0", "--max-waiters", "100001"], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode != 0 and "max_waiters" in bad.stderr
