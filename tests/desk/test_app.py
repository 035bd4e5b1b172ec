"""The desk's HTTP API served in-process on port 0 (SQLite): raising, answering, long polls, auth and
CSRF, bad inputs and sizes, security headers, the page and login, metrics."""

from __future__ import annotations

import base64
import re
import threading
from pathlib import Path

import pytest

from insight_core.errors import InsightError
from insight_desk.store import Store
from tests.desk.deskutil import ADA, BOB, JPEG, ROBOT, DeskThread, Http, body, metric, new_id, until


def test_raise_retry_conflict_and_answer(desk: DeskThread) -> None:
    h, rid = desk.http, new_id()
    r = h.put(rid, body())
    assert r.status == 201 and r.json["state"] == "open" and "frame" not in r.json
    assert h.put(rid, body()).status == 200  # a retry
    r = h.put(rid, body(step=9))
    assert r.status == 409 and r.error_field == "request_id"
    assert h.wait(rid).json == {"state": "open", "request_id": rid}
    r = h.answer(rid, "abort", note="fell over")
    assert r.status == 200 and r.json["answered_by"] == "ada"
    r = h.answer(rid, "resume", token=BOB)
    assert r.status == 409 and (r.json["error"]["answered_by"], r.json["error"]["answer"]) == ("ada", "abort")
    got = h.wait(rid).json
    assert (got["state"], got["answer"], got["note"], got["answered_by"]) == (
        "answered", "abort", "fell over", "ada")
    assert h.call("GET", f"/api/v1/requests/{new_id()}/answer", token=ROBOT).status == 404


def test_operator_views(desk: DeskThread) -> None:
    h = desk.http
    a, b = new_id(), new_id()
    h.put(a, body(frame_jpeg_b64=base64.b64encode(JPEG).decode(), task="<script>alert(1)</script>"))
    h.put(b, body(robot_id="robot-2"))
    open_ = h.call("GET", "/api/v1/requests?state=open", token=ADA).json["requests"]
    assert [r["request_id"] for r in open_] == [a, b]
    assert open_[0]["has_frame"] and not open_[1]["has_frame"] and open_[0]["age_s"] >= 0
    assert open_[0]["task"] == "<script>alert(1)</script>"  # stored as sent; the page renders text
    frame = h.call("GET", f"/api/v1/requests/{a}/frame.jpg", token=ADA)
    assert frame.status == 200 and frame.raw == JPEG and frame.headers["Content-Type"] == "image/jpeg"
    assert h.call("GET", f"/api/v1/requests/{b}/frame.jpg", token=ADA).status == 404
    assert h.call("GET", f"/api/v1/requests/{b}", token=ADA).json["robot_id"] == "robot-2"
    h.answer(b, "take_over")
    answered = h.call("GET", "/api/v1/requests?state=answered", token=ADA).json["requests"]
    assert [r["request_id"] for r in answered] == [b]
    export = h.call("GET", "/api/v1/answered", token=ADA).json
    assert [r["request_id"] for r in export["requests"]] == [b] and export["next"]["after_id"] == b
    nxt = export["next"]
    later = h.call("GET", f"/api/v1/answered?since={nxt['since']}&after_id={b}", token=ADA)
    assert later.json["requests"] == []
    for bad in ("state=closed", "limit=0", "limit=x"):
        r = h.call("GET", f"/api/v1/requests?{bad}", token=ADA)
        assert r.status == 400 and r.error_field == bad.split("=")[0]


def test_the_list_answers_304_while_unchanged(desk: DeskThread) -> None:
    """The list's weak ETag covers its rows' (request_id, state) in order: If-None-Match with it is a
    304 with no body until a request is raised or answered; `*` and lists of tags match as RFC
    9110 says; another query (state, limit) has another tag."""
    h = desk.http

    def listed(query: str = "state=open", tag: str | None = None):
        return h.call("GET", f"/api/v1/requests?{query}", token=ADA,
                      headers=None if tag is None else {"If-None-Match": tag})

    empty = listed()
    assert empty.status == 200 and empty.json == {"requests": [], "open_total": 0}
    assert re.fullmatch(r'W/"[0-9a-f]{32}"', empty.headers["ETag"])
    a = new_id()
    h.put(a, body())
    first = listed(tag=empty.headers["ETag"])  # a new request: the old tag no longer matches
    assert first.status == 200 and [r["request_id"] for r in first.json["requests"]] == [a]
    tag = first.headers["ETag"]
    assert tag != empty.headers["ETag"]
    for given in (tag, tag.removeprefix("W/"), f'"other", {tag}', "*"):
        r = listed(tag=given)
        assert (r.status, r.raw, r.headers["ETag"]) == (304, b"", tag), given
    assert listed(tag='W/"0123"').status == 200
    assert h.put(a, body()).status == 200  # a retry changes nothing
    assert listed(tag=tag).status == 304
    assert listed("state=open&limit=1", tag=tag).status == 200  # another query, another tag
    b = new_id()
    h.put(b, body(robot_id="robot-2"))
    two = listed(tag=tag)
    assert two.status == 200 and [r["request_id"] for r in two.json["requests"]] == [a, b]
    every = listed("state=all")
    h.answer(a, "resume")  # the same ids in `all`, one state changed: a new tag
    assert listed("state=all", tag=every.headers["ETag"]).status == 200
    after = listed(tag=two.headers["ETag"])
    assert after.status == 200 and [r["request_id"] for r in after.json["requests"]] == [b]
    assert listed(tag=after.headers["ETag"]).status == 304
    assert h.call("GET", "/api/v1/requests?state=open", headers={"If-None-Match": "*"}).status == 401


def test_the_list_is_bounded(desk: DeskThread) -> None:
    """At most `limit` rows (default 200, at most 1000); past the maximum a 400 naming limit."""
    from insight_desk.store import MAX_LIST

    h = desk.http
    ids = [new_id() for _ in range(3)]
    for n, rid in enumerate(ids):
        h.put(rid, body(step=n))
    r = h.call("GET", "/api/v1/requests?state=open&limit=2", token=ADA)
    assert [x["request_id"] for x in r.json["requests"]] == ids[:2]  # the oldest two
    assert len(h.call("GET", f"/api/v1/requests?limit={MAX_LIST}", token=ADA).json["requests"]) == 3
    for bad in (MAX_LIST + 1, 10**12, -1):
        r = h.call("GET", f"/api/v1/requests?state=open&limit={bad}", token=ADA)
        assert r.status == 400 and r.error_field == "limit"
        assert r.json["error"]["expected"] == f"an integer in [1, {MAX_LIST}]"
    with pytest.raises(InsightError, match="^limit"):
        desk.store.list("open", MAX_LIST + 1)
    with pytest.raises(InsightError, match="^limit"):
        desk.store.list_keys("open", MAX_LIST + 1)
    capped = h.call("GET", "/api/v1/requests?state=open&limit=2", token=ADA)
    assert len(capped.json["requests"]) == 2 and capped.json["open_total"] == 3  # the page: "2 of 3"
    tag = capped.headers["ETag"]
    h.put(new_id(), body(robot_id="robot-2"))  # past the cap: the rows are the same, the total is not
    again = h.call("GET", "/api/v1/requests?state=open&limit=2", token=ADA, headers={"If-None-Match": tag})
    assert again.status == 200 and again.json["open_total"] == 4


def test_long_poll_returns_when_answered(desk: DeskThread) -> None:
    h, rid = desk.http, new_id()
    h.put(rid, body())
    got: list = []
    waiter = threading.Thread(target=lambda: got.append(h.wait(rid, wait_s=30)))
    waiter.start()
    until(lambda: desk.desk.watch._count == 1, what="the long poll waiting")
    h.answer(rid, "resume")
    waiter.join(60)
    assert got[0].status == 200 and got[0].json["answer"] == "resume"
    r = h.wait(new_id(), wait_s=1)
    assert r.status == 404
    for bad in ("31", "-1", "nan", "x"):
        r = h.call("GET", f"/api/v1/requests/{rid}/answer?wait_s={bad}", token=ROBOT)
        assert r.status == 400 and r.error_field == "wait_s"


def test_long_poll_sees_an_answer_written_by_another_replica(desk: DeskThread, sqlite_url: str) -> None:
    h, rid = desk.http, new_id()
    h.put(rid, body())
    got: list = []
    waiter = threading.Thread(target=lambda: got.append(h.wait(rid, wait_s=30)))
    waiter.start()
    until(lambda: desk.desk.watch._count == 1, what="the long poll waiting")
    other = Store(sqlite_url)  # another desk process's store on the same database
    other.answer(rid, "take_over", "", "bob")
    other.close()
    waiter.join(60)
    assert got[0].json["answer"] == "take_over" and got[0].json["answered_by"] == "bob"


def test_waiters_are_bounded(sqlite_url: str) -> None:
    store = Store(sqlite_url)
    with DeskThread(store, max_waiters=2) as d:
        rid = new_id()
        d.http.put(rid, body())
        threads = [threading.Thread(target=d.http.wait, args=(rid, 30)) for _ in range(2)]
        for t in threads:
            t.start()
        until(lambda: d.desk.watch._count == 2, what="two long polls waiting")
        r = d.http.wait(rid, wait_s=5)
        assert r.status == 503 and r.error_field == "wait_s" and r.headers["Retry-After"] == "1"
        assert d.http.wait(rid, wait_s=0).status == 200  # a plain poll still answers
        d.http.answer(rid, "resume")
        for t in threads:
            t.join(60)
        assert d.desk.watch._count == 0
    store.close()


def test_concurrent_operator_clicks_one_200_one_409(desk: DeskThread) -> None:
    for _ in range(15):
        rid = new_id()
        desk.http.put(rid, body())
        barrier = threading.Barrier(2)
        statuses: list[int] = []

        def click(token: str, rid: str = rid, barrier: threading.Barrier = barrier,
                  statuses: list[int] = statuses) -> None:
            h = Http(desk.url)
            barrier.wait()
            statuses.append(h.answer(rid, "resume", token=token).status)

        threads = [threading.Thread(target=click, args=(t,)) for t in (ADA, BOB)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert sorted(statuses) == [200, 409]


BAD_HTTP = [("robot_id", ""), ("step", -3), ("probability", 2), ("reason", "r" * 65), ("task", ["x"]),
            ("model_version", 5), ("decisions", [[1, 0.5]]),
            ("frame_jpeg_b64", base64.b64encode(b"GIF89a").decode()),
            ("frame_jpeg_b64", "@@@"), ("colour", "red")]


@pytest.mark.parametrize(("name", "value"), BAD_HTTP, ids=[n for n, _ in BAD_HTTP])
def test_bad_fields_are_400_naming_the_field(desk: DeskThread, name: str, value: object) -> None:
    r = desk.http.put(new_id(), body(**{name: value}))
    assert r.status == 400 and r.error_field.split("[")[0] == name
    assert set(r.json["error"]) == {"field", "expected", "got"}


def test_bad_bodies_ids_and_answers(desk: DeskThread) -> None:
    h = desk.http
    assert h.put("XYZ", body()).error_field == "request_id"
    r = h.call("PUT", f"/api/v1/requests/{new_id()}", token=ROBOT, data=b"{not json",
               headers={"Content-Type": "application/json"})
    assert r.status == 400 and r.error_field == "body"
    rid = new_id()
    h.put(rid, body())
    r = h.answer(rid, "proceed")
    assert r.status == 400 and r.error_field == "answer"
    r = h.answer(rid, "resume", note="n" * 2001)
    assert r.status == 400 and r.error_field == "note"
    assert h.answer(new_id(), "resume").status == 404
    assert h.wait(rid).json["state"] == "open"  # nothing bad turned it into an answer


def test_sizes_are_413(sqlite_url: str) -> None:
    store = Store(sqlite_url, max_frame_bytes=2048)
    with DeskThread(store, max_frame_bytes=2048, max_body_bytes=300_000) as d:
        frame = base64.b64encode(JPEG + bytes(2048)).decode()
        r = d.http.put(new_id(), body(frame_jpeg_b64=frame))
        assert r.status == 413 and r.error_field == "frame_jpeg_b64"
        r = d.http.put(new_id(), body(task="t" * 400_000))
        assert r.status == 413 and r.error_field == "body"
        r = d.http.put(new_id(), body(decisions=[[1, 0.5, 1]] * 4097))
        assert r.status == 413 and r.error_field == "decisions"
        ok = d.http.put(new_id(), body(frame_jpeg_b64=base64.b64encode(JPEG).decode()))
        assert ok.status == 201
    store.close()


def test_auth_401_and_403(desk: DeskThread) -> None:
    h, rid = desk.http, new_id()
    for token in (None, "wrong-token-0123456789"):
        r = h.put(rid, body(), token=token)
        assert r.status == 401 and r.error_field == "authorization"
        assert "Bearer" in r.headers["WWW-Authenticate"]
        assert h.wait(rid, token=token).status == 401
        assert h.call("GET", "/api/v1/requests", token=token).status == 401
        assert h.answer(rid, token=token).status == 401
    assert h.put(rid, body(), token=ADA).status == 403  # an operator is not a robot
    assert h.put(rid, body()).status == 201
    assert h.call("GET", "/api/v1/requests", token=ROBOT).status == 403  # a robot is not an operator
    assert h.answer(rid, token=ROBOT).status == 403
    assert h.call("GET", f"/api/v1/requests/{rid}/frame.jpg", token=ROBOT).status == 403
    assert h.wait(rid).json["state"] == "open"


def login(h: Http, token: str) -> str:
    """Log in through the form; the page's CSRF token."""
    form = h.call("GET", "/login")
    assert form.status == 200
    csrf = re.search(r'name="csrf" value="([^"]+)"', form.raw.decode()).group(1)
    r = h.call("POST", "/login", form={"token": token, "csrf": csrf})
    assert r.status == 303 and r.headers["Location"] == "/"
    page = h.call("GET", "/api/v1/session")
    return page.json["csrf"]


def test_login_session_and_csrf(desk: DeskThread, tmp_path: Path) -> None:
    h, rid = Http(desk.url), new_id()
    desk.http.put(rid, body())
    assert h.call("GET", "/").status == 303  # no session: to /login
    # the login form's own CSRF check
    h.call("GET", "/login")
    r = h.call("POST", "/login", form={"token": ADA, "csrf": "forged"})
    assert r.status == 403
    form = Http(desk.url).call("GET", "/login")  # a nonce from another browser's form
    forged = re.search(r'name="csrf" value="([^"]+)"', form.raw.decode()).group(1)
    assert h.call("POST", "/login", form={"token": ADA, "csrf": forged}).status == 403
    csrf = login(h, ADA)
    cookie = next(c for c in h.jar if c.name == "insight_desk_session")
    assert cookie.has_nonstandard_attr("HttpOnly")
    assert h.call("GET", "/api/v1/requests").status == 200  # reads need no CSRF
    r = h.call("POST", f"/api/v1/requests/{rid}/answer", json_body={"answer": "resume"})
    assert r.status == 403 and r.error_field == "csrf"
    r = h.call("POST", f"/api/v1/requests/{rid}/answer", json_body={"answer": "resume"},
               headers={"X-CSRF-Token": "wrong"})
    assert r.status == 403 and r.error_field == "csrf"
    r = h.call("POST", f"/api/v1/requests/{rid}/answer", form={"answer": "resume"})
    assert r.status == 403
    r = h.call("POST", f"/api/v1/requests/{rid}/answer", form={"answer": "resume", "csrf": csrf})
    assert r.status == 303
    assert desk.http.wait(rid).json["answered_by"] == "ada"
    assert h.call("POST", "/logout", form={}).status == 403
    assert h.call("POST", "/logout", form={"csrf": csrf}).status == 303
    assert h.call("GET", "/api/v1/requests").status == 401
    bad = Http(desk.url)
    bad.call("GET", "/login")
    form = bad.call("GET", "/login").raw.decode()
    nonce = re.search(r'name="csrf" value="([^"]+)"', form).group(1)
    assert bad.call("POST", "/login", form={"token": "nope-0123456789abcdef", "csrf": nonce}).status == 401


def test_page_static_and_security_headers(sqlite_url: str, tmp_path: Path) -> None:
    page = tmp_path / "page"
    page.mkdir()
    (page / "index.html").write_text('<meta name="csrf-token" content="{{csrf}}"><p>{{operator}}</p>')
    (page / "desk.js").write_text("console.log(1)")
    store = Store(sqlite_url)
    with DeskThread(store, page_dir=page) as d:
        h = Http(d.url)
        login(h, BOB)
        r = h.call("GET", "/")
        assert r.status == 200 and "<p>bob</p>" in r.raw.decode()
        csrf = re.search(r'content="([^"]+)"', r.raw.decode()).group(1)
        assert csrf == h.call("GET", "/api/v1/session").json["csrf"]
        others = [h.call("GET", path).headers for path in ("/livez", "/api/v1/requests", "/nowhere")]
        for headers in (r.headers, *others):
            assert headers["Content-Security-Policy"].startswith("default-src 'self'")
            assert "frame-ancestors 'none'" in headers["Content-Security-Policy"]
            assert headers["X-Content-Type-Options"] == "nosniff"
        js = h.call("GET", "/static/desk.js")
        assert js.status == 200 and js.headers["Content-Type"].startswith("text/javascript")
        for name in ("..%2Fsecret", ".hidden", "missing.js"):
            assert h.call("GET", f"/static/{name}").status == 404
    store.close()


def test_the_shipped_page_is_served(desk: DeskThread) -> None:
    from insight_desk.app import PAGE_DIR

    if not (PAGE_DIR / "index.html").exists():
        pytest.skip("the operator page (desk/page/index.html) is not there yet")
    h = Http(desk.url)
    login(h, ADA)
    r = h.call("GET", "/")
    assert r.status == 200 and "{{csrf}}" not in r.raw.decode()
    for name in re.findall(r'/static/([\w.-]+)', r.raw.decode()):
        assert h.call("GET", f"/static/{name}").status == 200, name


def test_no_operator_tokens_one_local_operator(sqlite_url: str) -> None:
    store = Store(sqlite_url)
    with DeskThread(store, operators=None, robot_tokens=None) as d:
        h, rid = Http(d.url), new_id()
        assert h.put(rid, body(), token=None).status == 201
        assert h.call("GET", "/login").status == 303
        assert h.answer(rid, token=None).status == 403  # a cookie-less write: no CSRF, refused
        assert h.call("GET", "/api/v1/requests").status == 200
        h.call("GET", "/")  # the page hands out a session for the local operator
        csrf = h.call("GET", "/api/v1/session").json["csrf"]
        r = h.call("POST", f"/api/v1/requests/{rid}/answer", json_body={"answer": "resume"},
                   headers={"X-CSRF-Token": csrf})
        assert r.status == 200 and r.json["answered_by"] == "local"
    store.close()


def test_metrics_after_raise_and_answer(desk: DeskThread) -> None:
    h = desk.http
    text = h.call("GET", "/metrics").raw.decode()
    assert metric(text, "insight_desk_open_requests") == 0
    assert metric(text, "insight_desk_oldest_open_request_age_seconds") == 0
    assert metric(text, "insight_desk_database_up") == 1
    a, b = new_id(), new_id()
    h.put(a, body(model_version="m-1"))
    h.put(a, body(model_version="m-1"))  # a retry is not a second raise
    h.put(b, body(model_version="m-2"))
    text = h.call("GET", "/metrics").raw.decode()
    assert metric(text, "insight_desk_requests_raised_total") == 2
    assert metric(text, "insight_desk_open_requests") == 2
    assert metric(text, "insight_desk_oldest_open_request_age_seconds") >= 0
    h.answer(a, "resume")
    h.answer(a, "resume", token=BOB)  # 409
    h.put(new_id(), body(step=-1))  # 400
    h.put(new_id(), body(), token=None)  # 401
    text = h.call("GET", "/metrics").raw.decode()
    assert metric(text, "insight_desk_open_requests") == 1
    assert metric(text, 'insight_desk_answers_total{answer="resume",model_version="m-1"}') == 1
    assert metric(text, "insight_desk_time_to_answer_seconds_count") == 1
    for cause, n in (("conflict", 1), ("bad_request", 1), ("unauthorized", 1), ("database", 0)):
        assert metric(text, f'insight_desk_errors_total{{cause="{cause}"}}') == n


def test_model_version_labels_are_bounded(desk: DeskThread) -> None:
    from insight_desk.metrics import MAX_MODEL_VERSIONS

    m = desk.desk.metrics
    labels = {m.model_version_label(f"v{i}") for i in range(MAX_MODEL_VERSIONS + 10)}
    assert len(labels) == MAX_MODEL_VERSIONS + 1 and "other" in labels
    assert m.model_version_label("v0") == "v0" and m.model_version_label("") in ("unknown", "other")


def test_readyz_when_the_sqlite_file_is_gone(desk: DeskThread, sqlite_url: str) -> None:
    h = desk.http
    assert h.call("GET", "/readyz").status == 200 and h.call("GET", "/livez").raw == b"ok\n"
    Path(sqlite_url[len("sqlite:///"):]).rename(sqlite_url[len("sqlite:///"):] + ".moved")
    assert h.call("GET", "/readyz").status == 503
    assert h.call("GET", "/livez").status == 200
    text = h.call("GET", "/metrics").raw.decode()
    assert metric(text, "insight_desk_database_up") == 0
