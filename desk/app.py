"""The desk's HTTP service (aiohttp): the robot API, the operator API and page, health and metrics
(docs/desk.md, "HTTP API").

Every database call runs on a small thread pool (`DeskConfig.db_threads`), never on the event loop.
A long poll for an answer registers with one AnswerWatch per process, which rereads the states of
all waited-for requests in one query every `poll_s` (0.2 s), so an answer given on another replica
reaches the robot within a poll; an answer given here wakes its waiters at once. The number of
concurrent long polls is bounded (`max_waiters`): one more gets 503 with Retry-After.

A client that hangs up has its handler cancelled (aiohttp's handler_cancellation), so a dropped
long poll frees its slot at once; the writes shield what follows their commit.

Other sites (`request_problem`): where the caller's identity is implicit (no operator tokens, or
no robot tokens) the Host must be a loopback name, an address, the bound host or an allowed one
(DNS rebinding); every state-changing request's Origin, when present, must match its Host.

Error mapping, in one place (`_errors`): InsightError 400, TooLarge 413, Unauthorized 401,
Forbidden 403, NotFound 404, Conflict 409, TooMany 429, DatabaseError and Overloaded 503; each
counted in insight_desk_errors_total{cause}. The body is always `{"error": {"field", "expected",
"got"}}`.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import html
import ipaddress
import json
import logging
import math
import re
import ssl
import urllib.parse
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aiohttp import web

from insight_client.desk_contract import MAX_WAIT_S
from insight_client.net import bearer
from insight_core.errors import InsightError
from insight_desk import auth, validate
from insight_desk.auth import Forbidden, Signer, Unauthorized
from insight_desk.metrics import DeskMetrics
from insight_desk.store import (
    DEFAULT_LIST,
    DEFAULT_MAX_OPEN_PER_ROBOT,
    DEFAULT_STATEMENT_TIMEOUT_S,
    MAX_ANSWERED_PAGE,
    MAX_LIST,
    Conflict,
    DatabaseError,
    NotFound,
    Store,
    TooMany,
)
from insight_desk.validate import TooLarge

log = logging.getLogger("insight_desk")

PAGE_DIR = Path(__file__).resolve().parent / "page"
DEFAULT_PORT = 8470
DEFAULT_MAX_BODY_BYTES = 1 << 20
DEFAULT_MAX_WAITERS = 1024
MAX_WAITERS = 100_000  # the ceiling of --max-waiters
# Health and metrics carry no secret and change nothing: the Host check leaves them to scrapers.
UNGUARDED = frozenset({"/livez", "/readyz", "/metrics"})
CSP = ("default-src 'self'; img-src 'self' data:; object-src 'none'; frame-ancestors 'none'; "
       "base-uri 'none'; form-action 'self'")
STATIC_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,127}")
CONTENT_TYPES = {".js": "text/javascript", ".css": "text/css", ".html": "text/html", ".svg": "image/svg+xml",
                 ".png": "image/png", ".ico": "image/x-icon", ".json": "application/json",
                 ".jpg": "image/jpeg", ".txt": "text/plain"}


class Overloaded(InsightError):
    """Too many long polls at once (HTTP 503, Retry-After)."""


@dataclass
class DeskConfig:
    """What `insight desk serve` runs with (its flags, one to one; tokens already read)."""

    db: str = "sqlite:///insight-desk.sqlite3"
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    robot_tokens: tuple[str, ...] | None = None  # None: any robot (loopback, or --allow-insecure)
    operators: dict[str, str] | None = None  # token -> name; None: every caller is "local"
    session_key: bytes | None = None  # None: random per process
    tls_cert: str | None = None
    tls_key: str | None = None
    allow_insecure: bool = False
    max_frame_bytes: int = validate.DEFAULT_MAX_FRAME_BYTES
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES
    max_waiters: int = DEFAULT_MAX_WAITERS
    page_dir: Path = field(default=PAGE_DIR)
    poll_s: float = 0.2
    db_threads: int = 8
    max_open_per_robot: int = DEFAULT_MAX_OPEN_PER_ROBOT
    statement_timeout_s: float = DEFAULT_STATEMENT_TIMEOUT_S
    cookie_secure: bool = False  # Secure cookies over http (a desk behind a TLS-terminating proxy)
    allowed_hosts: tuple[str, ...] = ()  # Host names accepted besides loopback ones (no tokens)

    @property
    def tls(self) -> bool:
        return self.tls_cert is not None

    def check(self) -> None:
        """InsightError (one line) for a setting that cannot work or an unprotected exposure."""
        if (self.tls_cert is None) != (self.tls_key is None):
            raise InsightError("tls_key" if self.tls_key is None else "tls_cert",
                               "--tls-cert and --tls-key given together", "only one of them")
        validate.integer("max_frame_bytes", self.max_frame_bytes, 1024, 64 << 20)
        # A body must hold the largest frame (base64: 4/3) and a full decisions list.
        least = 4 * ((self.max_frame_bytes + 2) // 3) + 256 * 1024
        validate.integer("max_body_bytes", self.max_body_bytes, least, 256 << 20)
        validate.integer("max_waiters", self.max_waiters, 1, MAX_WAITERS)
        validate.integer("max_open_per_robot", self.max_open_per_robot, 1, 1_000_000)
        if not 0.01 <= self.statement_timeout_s <= 3600:
            raise InsightError("statement_timeout_s", "seconds in [0.01, 3600]", self.statement_timeout_s)
        validate.integer("port", self.port, 0, 65535)
        shared = set(self.robot_tokens or ()) & set(self.operators or {})
        if shared:
            raise InsightError("operator_token_file", "tokens other than the robots'",
                               f"{len(shared)} token(s) in both --robot-token-file and --operator-token-file")
        problem = auth.exposure_problem(self.host, tls=self.tls, robot_tokens=self.robot_tokens is not None,
                                        operator_tokens=self.operators is not None,
                                        allow_insecure=self.allow_insecure)
        if problem is not None:
            raise problem


def _error_body(e: InsightError, **extra: Any) -> dict[str, Any]:
    return {"error": {"field": e.field, "expected": e.expected, "got": str(e.got), **extra}}


class AnswerWatch:
    """Long polls waiting for answers: woken at once by an answer given here, and within `poll_s`
    by one given on any replica (one query for all waited-for ids)."""

    def __init__(self, db: Callable[..., Awaitable[Any]], store: Store, poll_s: float, max_waiters: int,
                 metrics: DeskMetrics):
        self.db = db
        self.store = store
        self.poll_s = poll_s
        self.max_waiters = max_waiters
        self.metrics = metrics
        self._waiters: dict[str, set[asyncio.Future]] = {}
        self._count = 0
        self.closing = False
        self._warned_at = -1e9

    def notify(self, row: dict[str, Any]) -> None:
        for fut in self._waiters.get(row["request_id"], ()):
            if not fut.done():
                fut.set_result(row)

    async def wait(self, rid: str, timeout_s: float) -> dict[str, Any] | None:
        """The answered row, or None when `timeout_s` passes (or the desk stops) first."""
        if self._count >= self.max_waiters:
            raise Overloaded("wait_s", f"at most {self.max_waiters} concurrent long polls on this desk "
                             "(retry, or poll with wait_s=0)", f"{self._count} waiting")
        fut = asyncio.get_running_loop().create_future()
        self._waiters.setdefault(rid, set()).add(fut)
        self._count += 1
        self.metrics.waiters.set(self._count)
        try:
            return await asyncio.wait_for(fut, timeout_s)
        except TimeoutError:
            return None
        finally:
            self._count -= 1
            self.metrics.waiters.set(self._count)
            waiting = self._waiters.get(rid)
            if waiting is not None:
                waiting.discard(fut)
                if not waiting:
                    del self._waiters[rid]

    def stop(self) -> None:
        """Release every long poll now (they answer `open`: the robot stays stopped and polls again)."""
        self.closing = True
        for futs in self._waiters.values():
            for fut in futs:
                if not fut.done():
                    fut.set_result(None)

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        while not self.closing:
            await asyncio.sleep(self.poll_s)
            if not self._waiters:
                continue
            try:
                rows = await self.db(self.store.answers_of, list(self._waiters))
            except DatabaseError as e:
                if loop.time() - self._warned_at > 10:
                    self._warned_at = loop.time()
                    log.warning("answer watch: %s", e)
                continue
            for row in rows.values():
                self.notify(row)


class Desk:
    """The handlers and what they share."""

    def __init__(self, store: Store, config: DeskConfig):
        self.store = store
        self.config = config
        self.metrics = DeskMetrics(self._queue)
        self.signer = Signer(config.session_key or auth.read_session_key(None))
        self.pool = ThreadPoolExecutor(max_workers=config.db_threads, thread_name_prefix="desk-db")
        self.watch = AnswerWatch(self.db, store, config.poll_s, config.max_waiters, self.metrics)
        self._watch_task: asyncio.Task | None = None

    def _queue(self) -> tuple[int, float | None]:
        """What the metrics collector reads at scrape: the database checked as /readyz does, then
        the open requests."""
        self.store.ping()
        return self.store.open_stats()

    async def db(self, fn: Callable[..., Any], *args: Any) -> Any:
        return await asyncio.get_running_loop().run_in_executor(self.pool, fn, *args)

    # --- auth -----------------------------------------------------------------------------------

    def _cookie_args(self) -> dict[str, Any]:
        secure = self.config.tls or self.config.cookie_secure
        return {"httponly": True, "samesite": "Strict", "secure": secure, "path": "/"}

    def robot(self, request: web.Request) -> None:
        token = bearer(request.headers.get("Authorization"))
        if auth.robot_ok(self.config.robot_tokens, token):
            return
        if self.config.operators and auth.operator_of_token(self.config.operators, token):
            raise Forbidden("authorization", "a robot token (this is the robot API)", "an operator token")
        raise Unauthorized("authorization", "'Bearer <robot token>'",
                           "a wrong token" if token else "no bearer token")

    def session(self, request: web.Request) -> auth.Session | None:
        s = self.signer.open_session(request.cookies.get(auth.SESSION_COOKIE))
        if s is None:
            return None
        if self.config.operators is not None and s.operator not in self.config.operators.values():
            return None
        return s

    def operator(self, request: web.Request, csrf: str | None = None, *, changes: bool = False) -> str:
        """The operator making this request. Bearer operator token: no CSRF. A session cookie: a
        request that `changes` state must carry the session's CSRF token (`csrf` form field, or the
        X-CSRF-Token header)."""
        token = bearer(request.headers.get("Authorization"))
        if token is not None:
            # A robot token is never an operator's, with or without operator tokens configured.
            if self.config.robot_tokens and auth.robot_ok(self.config.robot_tokens, token):
                raise Forbidden("authorization", "an operator token (this is the operator API)",
                                "a robot token")
            if self.config.operators is None:
                return auth.LOCAL_OPERATOR
            name = auth.operator_of_token(self.config.operators, token)
            if name is not None:
                return name
            raise Unauthorized("authorization", "'Bearer <operator token>' or a login session",
                               "a wrong token")
        s = self.session(request)
        if s is None:
            if self.config.operators is None and not changes:
                return auth.LOCAL_OPERATOR
            if self.config.operators is None and request.cookies.get(auth.SESSION_COOKIE) is None:
                raise Forbidden("csrf", "the session's CSRF token (load the page first)", "no session")
            raise Unauthorized("authorization", "'Bearer <operator token>' or a login session (/login)",
                               "neither")
        if changes:
            given = csrf or request.headers.get("X-CSRF-Token")
            if not given or not hmac.compare_digest(given.encode(), s.csrf.encode()):
                raise Forbidden("csrf", "the session's CSRF token (form field csrf or header X-CSRF-Token)",
                                "a wrong one" if given else "none")
        return s.operator

    # --- helpers --------------------------------------------------------------------------------

    async def body_bytes(self, request: web.Request) -> bytes:
        limit = self.config.max_body_bytes
        if request.content_length is not None and request.content_length > limit:
            raise TooLarge("body", f"at most {limit} bytes", f"{request.content_length} bytes")
        try:
            return await request.read()
        except web.HTTPRequestEntityTooLarge:
            raise TooLarge("body", f"at most {limit} bytes", "more") from None

    async def json_body(self, request: web.Request) -> Any:
        raw = await self.body_bytes(request)
        try:
            return json.loads(raw)
        except (ValueError, UnicodeDecodeError) as e:
            raise InsightError("body", "a JSON object", f"invalid JSON: {e}") from None

    @staticmethod
    def public(row: dict[str, Any], now: float) -> dict[str, Any]:
        return {**row, "age_s": max(0.0, now - row["raised_at"])}

    # --- robots ---------------------------------------------------------------------------------

    async def put_request(self, request: web.Request) -> web.Response:
        self.robot(request)
        body = await self.json_body(request)
        req = validate.new_request(request.match_info["rid"], body, self.config.max_frame_bytes)
        # Shielded: a robot hanging up (handler cancellation) must not skip what follows a commit.
        row, created = await asyncio.shield(self._raise(req))
        return web.json_response(self.public(row, self.store.clock()), status=201 if created else 200)

    async def _raise(self, req: validate.NewRequest) -> tuple[dict[str, Any], bool]:
        row, created = await self.db(self.store.raise_request, req)
        if created:
            self.metrics.raised.inc()
        return row, created

    async def get_answer(self, request: web.Request) -> web.Response:
        self.robot(request)
        rid = validate.request_id(request.match_info["rid"])
        wait_s = _number("wait_s", request.query.get("wait_s", "0"), 0.0, MAX_WAIT_S)
        row = await self.db(self.store.get, rid)
        if row["state"] == "open" and wait_s > 0 and not self.watch.closing:
            found = await self.watch.wait(rid, wait_s)
            row = found or await self.db(self.store.get, rid)
        return web.json_response(_answer_of(row))

    # --- operators ------------------------------------------------------------------------------

    async def list_requests(self, request: web.Request) -> web.Response:
        """The list, with a weak ETag over its rows' (request_id, state) in order; a request whose
        If-None-Match holds it gets 304 with no body (the page polls every 500 ms, and the open
        requests' decisions are up to 4096 entries each), read from the keys alone."""
        self.operator(request)
        state = validate.state(request.query.get("state", "open"))
        limit = int(_number("limit", request.query.get("limit", str(DEFAULT_LIST)), 1, MAX_LIST,
                            integer=True))
        given = request.headers.get("If-None-Match")
        if given is not None:
            keys, total = await self.db(self._keys_and_total, state, limit)
            tag = list_etag(state, limit, keys, total)
            if etag_matches(given, tag):
                return web.Response(status=304, headers={"ETag": tag})
        rows, total = await self.db(self._rows_and_total, state, limit)
        now = self.store.clock()
        tag = list_etag(state, limit, [(r["request_id"], r["state"]) for r in rows], total)  # of what is sent
        return web.json_response({"requests": [self.public(r, now) for r in rows], "open_total": total},
                                 headers={"ETag": tag})

    def _keys_and_total(self, state: str, limit: int) -> tuple[list[tuple[str, str]], int]:
        return self.store.list_keys(state, limit), self.store.open_stats()[0]

    def _rows_and_total(self, state: str, limit: int) -> tuple[list[dict[str, Any]], int]:
        return self.store.list(state, limit), self.store.open_stats()[0]

    async def get_request(self, request: web.Request) -> web.Response:
        self.operator(request)
        row = await self.db(self.store.get, request.match_info["rid"])
        return web.json_response(self.public(row, self.store.clock()))

    async def get_frame(self, request: web.Request) -> web.Response:
        self.operator(request)
        data = await self.db(self.store.frame, request.match_info["rid"])
        if data is None:
            raise NotFound("frame", "a request raised with a frame", "a request without one")
        return web.Response(body=data, content_type="image/jpeg")

    async def post_answer(self, request: web.Request) -> web.Response:
        form = request.content_type == "application/x-www-form-urlencoded"
        if form:
            await self.body_bytes(request)
            data = dict(await request.post())
            body = {k: data[k] for k in ("answer", "note") if k in data}
            operator = self.operator(request, data.get("csrf"), changes=True)
        else:
            operator = self.operator(request, changes=True)
            body = await self.json_body(request)
        kind, note = validate.answer(body)
        # Shielded: an operator's browser hanging up must not skip the metrics and the waiters' wake-up
        # of an answer that committed.
        row = await asyncio.shield(self._answer(request.match_info["rid"], kind, note, operator))
        if form:
            raise web.HTTPSeeOther("/")
        return web.json_response(self.public(row, self.store.clock()))

    async def _answer(self, rid: str, kind: str, note: str, operator: str) -> dict[str, Any]:
        row = await self.db(self.store.answer, rid, kind, note, operator)
        self.metrics.answered(row)
        self.watch.notify(row)
        log.info("answered", extra={"request_id": row["request_id"], "answer": kind, "operator": operator})
        return row

    async def answered(self, request: web.Request) -> web.Response:
        """GET /api/v1/answered?since=T&after_id=ID&limit=N: answered requests in answer order (label
        export): `next` is the cursor of the last row."""
        self.operator(request)
        since = request.query.get("since")
        since_f = None if since is None else _number("since", since, 0.0, 1e11)
        after_id = request.query.get("after_id", "")
        if after_id:
            validate.request_id(after_id)
        limit = int(_number("limit", request.query.get("limit", "1000"), 1, MAX_ANSWERED_PAGE, integer=True))
        rows = await self.db(self.store.answered, since_f, after_id, limit)
        last = rows[-1] if rows else None
        cursor = None if last is None else {"since": last["answered_at"], "after_id": last["request_id"]}
        return web.json_response({"requests": rows, "next": cursor})

    async def session_info(self, request: web.Request) -> web.Response:
        s = self.session(request)
        if s is not None:
            return web.json_response({"operator": s.operator, "csrf": s.csrf})
        return web.json_response({"operator": self.operator(request), "csrf": None})

    # --- page and login -------------------------------------------------------------------------

    def _new_session(self, response: web.StreamResponse, operator: str) -> auth.Session:
        value, s = self.signer.session(operator)
        response.set_cookie(auth.SESSION_COOKIE, value, max_age=auth.SESSION_MAX_AGE_S, **self._cookie_args())
        return s

    async def index(self, request: web.Request) -> web.Response:
        s = self.session(request)
        fresh = None
        if s is None:
            if self.config.operators is not None:
                raise web.HTTPSeeOther("/login")
            fresh = web.Response()
            s = self._new_session(fresh, auth.LOCAL_OPERATOR)  # no operator tokens: one local operator
        path = self.config.page_dir / "index.html"
        try:
            page = path.read_text()
        except OSError:
            raise NotFound("page", f"the operator page at {path}", "no such file") from None
        page = page.replace("{{csrf}}", html.escape(s.csrf))
        page = page.replace("{{operator}}", html.escape(s.operator))
        response = web.Response(text=page, content_type="text/html")
        if fresh is not None:
            response.cookies.update(fresh.cookies)
        return response

    async def static(self, request: web.Request) -> web.StreamResponse:
        name = request.match_info["name"]
        path = self.config.page_dir / name
        if not STATIC_NAME.fullmatch(name) or not path.is_file():
            raise NotFound("static", "a file of the operator page", name[:80])
        response = web.FileResponse(path)
        response.content_type = CONTENT_TYPES.get(path.suffix, "application/octet-stream")
        return response

    async def login_form(self, request: web.Request) -> web.Response:
        if self.config.operators is None:
            raise web.HTTPSeeOther("/")
        return self._login_page()

    def _login_page(self, message: str = "", status: int = 200) -> web.Response:
        cookie, nonce = self.signer.login_nonce()
        path = self.config.page_dir / "login.html"
        try:
            page = path.read_text()
        except OSError:
            page = LOGIN_PAGE
        page = page.replace("{{csrf}}", html.escape(nonce)).replace("{{error}}", html.escape(message))
        response = web.Response(text=page, content_type="text/html", status=status)
        response.set_cookie(auth.LOGIN_COOKIE, cookie, max_age=auth.LOGIN_MAX_AGE_S, **self._cookie_args())
        return response

    async def form(self, request: web.Request) -> Any:
        if request.content_type != "application/x-www-form-urlencoded":
            raise InsightError("content-type", "application/x-www-form-urlencoded (a form post)",
                               request.content_type)
        await self.body_bytes(request)
        return await request.post()

    async def login(self, request: web.Request) -> web.Response:
        data = await self.form(request)
        if not self.signer.login_ok(request.cookies.get(auth.LOGIN_COOKIE), data.get("csrf")):
            self.metrics.error("forbidden")
            return self._login_page("The login form expired; try again.", status=403)
        name = auth.operator_of_token(self.config.operators or {}, data.get("token") or None)
        if self.config.operators is None:
            name = auth.LOCAL_OPERATOR
        if name is None:
            self.metrics.error("unauthorized")
            return self._login_page("Unknown token.", status=401)
        response = web.HTTPSeeOther("/")
        self._new_session(response, name)
        response.del_cookie(auth.LOGIN_COOKIE, path="/")
        log.info("operator logged in", extra={"operator": name})
        raise response

    async def logout(self, request: web.Request) -> web.Response:
        data = await self.form(request)
        self.operator(request, data.get("csrf"), changes=True)
        response = web.HTTPSeeOther("/login")
        response.del_cookie(auth.SESSION_COOKIE, path="/")
        raise response

    # --- health and metrics ---------------------------------------------------------------------

    async def livez(self, request: web.Request) -> web.Response:
        return web.Response(text="ok\n")

    async def readyz(self, request: web.Request) -> web.Response:
        try:
            await asyncio.wait_for(self.db(self.store.ping), 5.0)
        except (TimeoutError, DatabaseError) as e:
            return web.Response(text=f"database not answering: {e}\n", status=503)
        return web.Response(text="ready\n")

    async def metrics_page(self, request: web.Request) -> web.Response:
        body = await self.db(self.metrics.render)
        return web.Response(body=body, headers={"Content-Type": "text/plain; version=0.0.4; charset=utf-8"})

    # --- lifecycle ------------------------------------------------------------------------------

    async def on_startup(self, app: web.Application) -> None:
        self._watch_task = asyncio.create_task(self.watch.run())

    async def on_shutdown(self, app: web.Application) -> None:
        self.watch.stop()

    async def on_cleanup(self, app: web.Application) -> None:
        if self._watch_task is not None:
            self._watch_task.cancel()
            await asyncio.gather(self._watch_task, return_exceptions=True)
        self.pool.shutdown(wait=True)


def _number(name: str, text: str, lo: float, hi: float, *, integer: bool = False) -> float:
    try:
        value = int(text) if integer else float(text)
    except ValueError:
        raise InsightError(name, f"{'an integer' if integer else 'a number'} in [{lo:g}, {hi:g}]",
                           text[:40]) from None
    if not math.isfinite(value) or not lo <= value <= hi:
        raise InsightError(name, f"{'an integer' if integer else 'a number'} in [{lo:g}, {hi:g}]", text[:40])
    return value


def list_etag(state: str, limit: int, keys: list[tuple[str, str]], total: int) -> str:
    """The weak ETag of a request list: its query, the open total and its rows' (request_id, state)
    in order. Weak: two bodies with one tag differ only in `age_s`, which the page counts on by itself."""
    h = hashlib.sha256(f"{state}\n{limit}\n{total}\n".encode())
    for rid, row_state in keys:
        h.update(f"{rid} {row_state}\n".encode())
    return f'W/"{h.hexdigest()[:32]}"'


def etag_matches(header: str, tag: str) -> bool:
    """If-None-Match's weak comparison (RFC 9110 13.1.2): `*`, or any listed tag equal to `tag`
    with any W/ prefix ignored."""
    if header.strip() == "*":
        return True
    bare = tag.removeprefix("W/")
    return any(t.strip().removeprefix("W/") == bare for t in header.split(","))


def _answer_of(row: dict[str, Any]) -> dict[str, Any]:
    if row["state"] != "answered":
        return {"state": "open", "request_id": row["request_id"]}
    return {"state": "answered", "request_id": row["request_id"], "answer": row["answer"],
            "note": row["note"], "answered_by": row["answered_by"], "answered_at": row["answered_at"]}


_STATUS = ((TooLarge, 413, "too_large"), (Unauthorized, 401, "unauthorized"), (Forbidden, 403, "forbidden"),
           (NotFound, 404, "not_found"), (Conflict, 409, "conflict"), (DatabaseError, 503, "database"),
           (Overloaded, 503, "overloaded"), (TooMany, 429, "too_many"), (InsightError, 400, "bad_request"))


def _errors(desk: Desk) -> Callable:
    @web.middleware
    async def middleware(request: web.Request, handler: Callable) -> web.StreamResponse:
        try:
            return await handler(request)
        except web.HTTPException as e:
            if e.status == 413:
                desk.metrics.error("too_large")
            raise
        except InsightError as e:
            status, cause = next((s, c) for cls, s, c in _STATUS if isinstance(e, cls))
            desk.metrics.error(cause)
            extra = {}
            if isinstance(e, Conflict) and e.row is not None and e.row["state"] == "answered":
                extra = {"answered_by": e.row["answered_by"], "answer": e.row["answer"]}
            headers = {}
            if status == 401:
                headers["WWW-Authenticate"] = 'Bearer realm="insight-desk"'
            if status in (429, 503):
                headers["Retry-After"] = "1"
            if status >= 500:
                log.warning("%s %s: %s", request.method, request.path, e)
            return web.json_response(_error_body(e, **extra), status=status, headers=headers)
        except Exception:
            desk.metrics.error("internal")
            log.exception("%s %s failed", request.method, request.path)
            return web.json_response({"error": {"field": "server", "expected": "no internal error",
                                                "got": "an internal error (logged)"}}, status=500)

    return middleware


async def _security_headers(request: web.Request, response: web.StreamResponse) -> None:
    h = response.headers
    h.setdefault("Content-Security-Policy", CSP)
    h.setdefault("X-Content-Type-Options", "nosniff")
    h.setdefault("X-Frame-Options", "DENY")
    # same-origin, not no-referrer: under no-referrer a browser's own form POSTs carry Origin: null,
    # which the Origin check must refuse (another site can send null too); nothing leaves for others.
    h.setdefault("Referrer-Policy", "same-origin")
    if not request.path.startswith("/static/"):
        h.setdefault("Cache-Control", "no-store")
    if request.secure:
        h.setdefault("Strict-Transport-Security", "max-age=31536000")


ROBOT_ROUTE = re.compile(r"/api/v1/requests/[^/]+(/answer)?")
DEFAULT_PORTS = {"http": 80, "https": 443}


def _split_host(value: str, default_port: int | None) -> tuple[str, int | None]:
    """(hostname lowercased without brackets, port or `default_port`) of a Host header value."""
    host, port = value.strip().lower(), default_port
    m = re.fullmatch(r"(\[[^\]]*\]|[^:]*)(?::(\d{1,5}))?", host)
    if m is None:
        return host, port
    if m.group(2):
        port = int(m.group(2))
    return m.group(1).strip("[]").rstrip("."), port


def host_allowed(config: DeskConfig, hostname: str) -> bool:
    """A Host a browser can only send for this desk: a loopback name, an address (DNS rebinding
    needs a name of the attacker's), the host the desk is bound to, or one of --allowed-host."""
    if hostname in ("localhost", config.host.lower().strip("[]")) or hostname.endswith(".localhost"):
        return True
    if hostname in (h.lower() for h in config.allowed_hosts):
        return True
    try:
        ipaddress.ip_address(hostname)
    except ValueError:
        return False
    return True


def request_problem(config: DeskConfig, request: web.Request) -> InsightError | None:
    """Forbidden for a request DNS rebinding or another site could have sent: a Host that is not
    this desk's where the caller's identity is implicit (no operator tokens: the page and operator
    API; no robot tokens: the robot API), or a state-changing request whose Origin (when present)
    is not the Host it was sent to."""
    host_header = request.headers.get("Host")
    if request.method not in ("GET", "HEAD", "OPTIONS") and "Origin" in request.headers:
        origin = request.headers["Origin"]
        parts = urllib.parse.urlsplit(origin)
        scheme = parts.scheme.lower()
        want = _split_host(host_header or "", DEFAULT_PORTS.get(scheme))
        try:
            got = (parts.hostname or "", parts.port or DEFAULT_PORTS.get(scheme))
        except ValueError:
            got = ("", None)
        if origin == "null" or scheme not in DEFAULT_PORTS or got != want:
            return Forbidden("origin", f"this desk's own origin (Host {host_header!s:.80})", origin[:80])
    if request.path in UNGUARDED or host_header is None:
        return None
    robot = ROBOT_ROUTE.fullmatch(request.path) is not None and (
        request.method == "PUT" or request.path.endswith("/answer") and request.method == "GET")
    implicit = config.robot_tokens is None if robot else config.operators is None
    if implicit and not host_allowed(config, _split_host(host_header, None)[0]):
        return Forbidden("host", "a loopback name or address, the desk's --host or an --allowed-host "
                         "(no tokens configured: DNS rebinding guard)", host_header[:80])
    return None


def _origin_guard(desk: Desk) -> Callable:
    @web.middleware
    async def middleware(request: web.Request, handler: Callable) -> web.StreamResponse:
        problem = request_problem(desk.config, request)
        if problem is not None:
            raise problem
        return await handler(request)

    return middleware


DESK: web.AppKey[Desk] = web.AppKey("desk", Desk)


def make_app(store: Store, config: DeskConfig) -> web.Application:
    """The desk's aiohttp application over `store` (which the caller closes)."""
    desk = Desk(store, config)
    # aiohttp's own bound backs up Desk.body_bytes (a body without Content-Length).
    app = web.Application(middlewares=[_errors(desk), _origin_guard(desk)],
                          client_max_size=config.max_body_bytes)
    app[DESK] = desk
    rid = "{rid}"
    app.add_routes([
        web.put(f"/api/v1/requests/{rid}", desk.put_request),
        web.get(f"/api/v1/requests/{rid}/answer", desk.get_answer),
        web.post(f"/api/v1/requests/{rid}/answer", desk.post_answer),
        web.get(f"/api/v1/requests/{rid}/frame.jpg", desk.get_frame),
        web.get(f"/api/v1/requests/{rid}", desk.get_request),
        web.get("/api/v1/requests", desk.list_requests),
        web.get("/api/v1/answered", desk.answered),
        web.get("/api/v1/session", desk.session_info),
        web.get("/", desk.index),
        web.get("/static/{name}", desk.static),
        web.get("/login", desk.login_form),
        web.post("/login", desk.login),
        web.post("/logout", desk.logout),
        web.get("/livez", desk.livez),
        web.get("/readyz", desk.readyz),
        web.get("/metrics", desk.metrics_page),
    ])
    app.on_response_prepare.append(_security_headers)
    app.on_startup.append(desk.on_startup)
    app.on_shutdown.append(desk.on_shutdown)
    app.on_cleanup.append(desk.on_cleanup)
    return app


def ssl_context(config: DeskConfig) -> ssl.SSLContext | None:
    if not config.tls:
        return None
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(config.tls_cert, config.tls_key)
    except (OSError, ssl.SSLError) as e:
        raise InsightError("tls_cert", "a readable PEM certificate chain and its key", f"{e}") from None
    return ctx


async def start(store: Store, config: DeskConfig) -> tuple[web.AppRunner, str]:
    """Serve `make_app(store, config)` on config.host:config.port (0: a free port): (runner, base URL).
    Stop with `await runner.cleanup()`."""
    app = make_app(store, config)
    # handler_cancellation: a long poll whose robot hung up is cancelled at once and frees its slot
    # (aiohttp 3.9+ no longer cancels by default); writes shield what follows their commit.
    runner = web.AppRunner(app, access_log=None, shutdown_timeout=5.0, handler_cancellation=True)
    await runner.setup()
    site = web.TCPSite(runner, config.host, config.port, ssl_context=ssl_context(config))
    await site.start()
    sock = site._server.sockets[0]  # the bound port when config.port is 0
    port = sock.getsockname()[1]
    host = f"[{config.host}]" if ":" in config.host else config.host
    return runner, f"{'https' if config.tls else 'http'}://{host}:{port}"


LOGIN_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>INSIGHT desk: log in</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<link rel="stylesheet" href="/static/desk.css"></head>
<body class="login"><main><h1>INSIGHT help desk</h1>
<form method="post" action="/login">
<input type="hidden" name="csrf" value="{{csrf}}">
<label>Operator token <input type="password" name="token" autocomplete="current-password" autofocus required>
</label>
<button type="submit">Log in</button>
<p class="message" role="alert">{{error}}</p>
</form></main></body></html>
"""


def run(config: DeskConfig, ready: Callable[[str], None] | None = None) -> int:
    """`insight desk serve`: open the store (migrating it), serve until SIGTERM or SIGINT, then stop
    cleanly (long polls released, the database closed). Logs one line with the URL once listening."""
    import signal

    config.check()
    store = Store(config.db, max_frame_bytes=config.max_frame_bytes,
                  max_open_per_robot=config.max_open_per_robot,
                  statement_timeout_s=config.statement_timeout_s)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        runner, url = await start(store, config)
        from insight_desk.store import redact

        log.info("insight desk: listening on %s (database %s, schema version %d)", url,
                    redact(config.db), store.schema_version())
        if ready is not None:
            ready(url)
        try:
            await stop.wait()
        finally:
            log.info("insight desk: stopping")
            await runner.cleanup()

    try:
        asyncio.run(main())
    finally:
        store.close()
    return 0
