"""The desk's database: help requests on SQLite (one file, the default) or PostgreSQL (several
desk replicas), behind one Store chosen by the `--db` URL (docs/desk.md, "Database").

Why a real database: a request, once acknowledged to the robot, must survive a restart or a
SIGKILL of the desk, and several replicas must share one queue. So every write is one committed
statement before the caller returns (SQLite: WAL, synchronous=FULL; PostgreSQL: autocommit), and
answering is one conditional UPDATE (`... WHERE state = 'open'`): of two operators clicking at
once, exactly one wins.

The Store is blocking and thread-safe (one connection per thread); the aiohttp app calls it from
a thread pool, never on its event loop. Schema migrations are numbered (`schema_migrations`) and
applied in one transaction on open; on PostgreSQL under `pg_advisory_xact_lock`, so replicas
starting together migrate once. `Store(url, migrate=False)` is the open of a reader that must not
change the database (`insight label import --desk`): it creates nothing (no SQLite file, folder or
table), migrates nothing, takes no write lock, and refuses a database that does not hold this
desk's schema at the current version (InsightError, field `db`).

Errors: InsightError (bad input, from insight_desk.validate; text the database cannot encode
too), NotFound (404), Conflict (409), TooMany (a robot's open-request bound: 429), DatabaseError
(the database did not answer, a statement over the PostgreSQL statement_timeout, or a SQLite file
replaced under the desk: 503).
"""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from insight_core.errors import InsightError
from insight_desk import validate
from insight_desk.validate import NewRequest

DEFAULT_DB = "sqlite:///insight-desk.sqlite3"
DEFAULT_LIST, MAX_LIST = 200, 1000  # rows of one GET /api/v1/requests (past MAX_LIST: 400, field limit)
# Rows of one page of answered requests (GET /api/v1/answered, Store.answered, label import --desk).
MAX_ANSWERED_PAGE = 10_000
DEFAULT_MAX_OPEN_PER_ROBOT = 8  # open requests one robot_id may hold (one more: 429)
DEFAULT_STATEMENT_TIMEOUT_S = 30.0  # PostgreSQL: a statement running longer fails (DatabaseError)
ANSWERS_CHUNK = 500  # ids per IN list of answers_of (SQLite's oldest builds allow 999 variables)
MIN_SQLITE = (3, 35, 0)  # UPDATE ... RETURNING
# Any constant of our own: replicas migrating at once serialise on it.
MIGRATION_LOCK_KEY = 0x1D35C0DE

# Columns but the frame, in the order of the rows' dicts.
COLUMNS = ("request_id", "robot_id", "episode_id", "step", "probability", "reason", "task",
           "model_version", "decisions", "raised_at", "state", "answer", "note", "answered_by",
           "answered_at")
_SELECT = ", ".join(COLUMNS) + ", frame IS NOT NULL AS has_frame"
# The content that makes a raise a retry (same) or a conflict (different).
_CONTENT = ("robot_id", "episode_id", "step", "probability", "reason", "task", "model_version", "decisions")

# (version, what it does, SQL statements with {real} / {blob} for the dialect's types)
MIGRATIONS: tuple[tuple[int, str, tuple[str, ...]], ...] = (
    (1, "the requests table", (
        """CREATE TABLE requests (
            request_id TEXT PRIMARY KEY,
            robot_id TEXT NOT NULL,
            episode_id TEXT NOT NULL,
            step INTEGER NOT NULL,
            probability {real},
            reason TEXT NOT NULL,
            task TEXT NOT NULL,
            model_version TEXT NOT NULL,
            decisions TEXT NOT NULL,
            frame {blob},
            raised_at {real} NOT NULL,
            state TEXT NOT NULL CHECK (state IN ('open', 'answered')),
            answer TEXT CHECK (answer IN ('take_over', 'resume', 'abort')),
            note TEXT NOT NULL DEFAULT '',
            answered_by TEXT,
            answered_at {real}
        )""",
        "CREATE INDEX requests_open ON requests (state, raised_at)",
        "CREATE INDEX requests_answered ON requests (answered_at, request_id)",
    )),
)


class NotFound(InsightError):
    """No request with this id (HTTP 404)."""


class Conflict(InsightError):
    """The id holds different content, or the request is already answered (HTTP 409).
    `row`: the request as stored."""

    def __init__(self, field: str, expected: str, got: object, row: dict[str, Any] | None = None):
        super().__init__(field, expected, got)
        self.row = row


class DatabaseError(InsightError):
    """The database did not answer (HTTP 503); nothing was acknowledged."""


class TooMany(InsightError):
    """A robot already holds its bound of open requests (HTTP 429)."""


def _row(values: Iterable[Any]) -> dict[str, Any]:
    row = dict(zip((*COLUMNS, "has_frame"), values))
    row["decisions"] = json.loads(row["decisions"])
    row["has_frame"] = bool(row["has_frame"])
    return row


class _Sqlite:
    name = "sqlite"
    real, blob = "REAL", "BLOB"
    errors: tuple[type[BaseException], ...] = (sqlite3.Error,)

    def __init__(self, path: str, create: bool = True):
        if sqlite3.sqlite_version_info < MIN_SQLITE:
            raise InsightError("db", f"SQLite >= {'.'.join(map(str, MIN_SQLITE))} (UPDATE ... RETURNING)",
                               f"SQLite {sqlite3.sqlite_version}")
        if path in ("", ":memory:"):
            raise InsightError("db", "sqlite:///PATH of a file (every thread opens it)", f"sqlite:///{path}")
        self.path = Path(path)
        self.create = create
        if create:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        elif not self.path.is_file():
            raise InsightError("db", schema_expected(), f"sqlite:///{path}: no such file")
        self.inode: tuple[int, int] | None = None

    def connect(self) -> Any:
        if self.create:
            conn = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
            conn.execute("PRAGMA journal_mode=WAL")  # persistent: a desk database is always WAL
        else:  # mode=rw: never creates the file; no journal_mode change (a write)
            conn = sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=rw", uri=True, timeout=30.0,
                                   isolation_level=None, check_same_thread=False)
        conn.execute("PRAGMA synchronous=FULL")  # a commit is on disk before the robot hears 201
        conn.execute("PRAGMA busy_timeout=30000")
        try:
            self.guard()
        except sqlite3.Error:
            conn.close()  # a new thread would otherwise write into a fresh, empty file
            raise
        return conn

    def guard(self) -> None:
        """Before every call: the file must still be the one the desk opened first (a stat). A thread
        connected before the file was replaced or deleted would commit into the unlinked inode and
        answer 201 for a request nobody will ever see."""
        try:
            st = os.stat(self.path)
        except OSError as e:
            raise sqlite3.OperationalError(f"{self.path}: {e.strerror}") from None
        if self.inode is not None and (st.st_dev, st.st_ino) != self.inode:
            raise sqlite3.OperationalError(f"{self.path} was replaced under the desk")
        self.inode = self.inode or (st.st_dev, st.st_ino)

    def sql(self, text: str) -> str:
        return text

    def begin_migration(self, conn: Any) -> None:
        conn.execute("BEGIN IMMEDIATE")  # one writer: a second desk waits, then sees the new version

    def has_table(self, conn: Any, name: str) -> bool:
        return conn.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?",
                            (name,)).fetchone() is not None

    def ping(self, conn: Any) -> None:
        conn.execute("SELECT 1").fetchone()  # _run has checked the file (guard)

    def broken(self, exc: BaseException) -> bool:
        return False


class _Postgres:
    name = "postgresql"
    real, blob = "DOUBLE PRECISION", "BYTEA"

    def __init__(self, url: str, statement_timeout_s: float = DEFAULT_STATEMENT_TIMEOUT_S):
        import psycopg

        self.psycopg = psycopg
        self.url = url
        self.statement_timeout_s = statement_timeout_s
        self.errors = (psycopg.Error,)

    def connect(self) -> Any:
        """A connection that cannot hang a desk thread for ever: a connect timeout, TCP keepalives (a
        partitioned server is noticed in about a minute), a statement timeout (server side). Options
        the URL sets itself are kept, ours appended."""
        from psycopg.conninfo import conninfo_to_dict

        given = conninfo_to_dict(self.url)
        options = f"{given.get('options', '')} -c statement_timeout={round(self.statement_timeout_s * 1000)}"
        return self.psycopg.connect(self.url, autocommit=True, connect_timeout=5, options=options.strip(),
                                    keepalives=1, keepalives_idle=30, keepalives_interval=10,
                                    keepalives_count=3)

    def guard(self) -> None:
        pass

    def sql(self, text: str) -> str:
        return text.replace("?", "%s")

    def begin_migration(self, conn: Any) -> None:
        conn.execute("BEGIN")
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (MIGRATION_LOCK_KEY,))

    def has_table(self, conn: Any, name: str) -> bool:
        return conn.execute("SELECT to_regclass(%s) IS NOT NULL", (name,)).fetchone()[0]

    def ping(self, conn: Any) -> None:
        conn.execute("SELECT 1").fetchone()

    def broken(self, exc: BaseException) -> bool:
        return isinstance(exc, self.psycopg.OperationalError | self.psycopg.InterfaceError)


def schema_expected() -> str:
    """What a Store opened with migrate=False expects to find."""
    return (f"a desk database (schema version {MIGRATIONS[-1][0]}, as `insight desk serve --db` creates "
            "and migrates it)")


def _dialect(url: str, create: bool = True,
             statement_timeout_s: float = DEFAULT_STATEMENT_TIMEOUT_S) -> _Sqlite | _Postgres:
    if url.startswith("sqlite:///"):
        return _Sqlite(url[len("sqlite:///"):], create)
    if url.startswith(("postgresql://", "postgres://")):
        return _Postgres(url, statement_timeout_s)
    raise InsightError("db", "sqlite:///PATH or postgresql://user@host:port/db", url)


def redact(url: str) -> str:
    """`url` with any password replaced by ***, for logs and errors."""
    scheme, sep, rest = url.partition("://")
    creds, at, host = rest.rpartition("@")
    if not at or ":" not in creds:
        return url
    return f"{scheme}{sep}{creds.split(':', 1)[0]}:***@{host}"


class Store:
    """Help requests in a database; every method commits before it returns.

    `migrate` True (the desk): create the database and apply the migrations it lacks. False (a
    reader such as label import): create and migrate nothing; refuse (InsightError, field `db`,
    naming the URL, its password redacted) a database without this desk's schema at the current
    version; a database that does not answer is a DatabaseError as always.

    `max_open_per_robot`: open requests one robot_id may hold; one more is TooMany (429).
    `statement_timeout_s` (PostgreSQL): a statement running longer fails as DatabaseError."""

    def __init__(self, url: str = DEFAULT_DB, *, max_frame_bytes: int = validate.DEFAULT_MAX_FRAME_BYTES,
                 clock: Callable[[], float] = time.time, migrate: bool = True,
                 max_open_per_robot: int = DEFAULT_MAX_OPEN_PER_ROBOT,
                 statement_timeout_s: float = DEFAULT_STATEMENT_TIMEOUT_S):
        self.url = url
        self.max_frame_bytes = max_frame_bytes
        self.max_open_per_robot = validate.integer("max_open_per_robot", max_open_per_robot, 1, 1_000_000)
        if not 0.01 <= statement_timeout_s <= 3600:
            raise InsightError("statement_timeout_s", "seconds in [0.01, 3600]", statement_timeout_s)
        self.clock = clock
        try:
            self._db = _dialect(url, create=migrate, statement_timeout_s=statement_timeout_s)
        except InsightError as e:
            raise InsightError(e.field, e.expected, redact(str(e.got))) from None
        self._local = threading.local()
        self._all: list[Any] = []
        self._lock = threading.Lock()
        self._closed = False
        if migrate:
            self.migrate()
        else:
            try:
                self.check_schema()
            except BaseException:
                self.close()
                raise

    @property
    def dialect(self) -> str:
        return self._db.name

    # --- connections ----------------------------------------------------------------------------

    def _conn(self) -> Any:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            if self._closed:
                raise DatabaseError("database", "an open store", "closed")
            conn = self._db.connect()
            self._local.conn = conn
            with self._lock:
                self._all.append(conn)
        return conn

    def _drop(self) -> None:
        conn = getattr(self._local, "conn", None)
        self._local.conn = None
        if conn is not None:
            with self._lock:
                if conn in self._all:
                    self._all.remove(conn)
            with contextlib.suppress(Exception):  # already broken
                conn.close()

    def _run(self, fn: Callable[[Any], Any]) -> Any:
        """fn(connection), with a database failure as DatabaseError (and a broken connection dropped,
        so the next call reconnects)."""
        try:
            conn = self._conn()
            self._db.guard()
            return fn(conn)
        except InsightError:
            raise
        except UnicodeError as e:  # text the database cannot encode: the caller's input, not a fault
            raise InsightError("body", "valid Unicode text (no lone surrogates)",
                               f"{type(e).__name__}: {e}") from None
        except self._db.errors as e:
            if self._db.broken(e):
                self._drop()
            raise DatabaseError("database", f"{self._db.name} answering",
                                f"{type(e).__name__}: {str(e).strip().splitlines()[0] if str(e) else ''}"
                                ) from None
        except OSError as e:
            self._drop()
            raise DatabaseError("database", f"{self._db.name} answering", f"{e}") from None

    def _q(self, conn: Any, sql: str, params: tuple[Any, ...] = ()) -> Any:
        return conn.execute(self._db.sql(sql), params)

    def close(self) -> None:
        self._closed = True
        with self._lock:
            conns, self._all = self._all, []
        for conn in conns:
            with contextlib.suppress(Exception):
                conn.close()
        self._local = threading.local()

    # --- schema ---------------------------------------------------------------------------------

    def migrate(self) -> list[int]:
        """Apply the migrations this database lacks, in one transaction; the versions applied."""

        def go(conn: Any) -> list[int]:
            self._db.begin_migration(conn)
            try:
                self._q(conn, "CREATE TABLE IF NOT EXISTS schema_migrations (version INTEGER PRIMARY KEY, "
                              f"description TEXT NOT NULL, applied_at {self._db.real} NOT NULL)")
                have = {r[0] for r in self._q(conn, "SELECT version FROM schema_migrations").fetchall()}
                applied = []
                for version, description, statements in MIGRATIONS:
                    if version in have:
                        continue
                    for statement in statements:
                        self._q(conn, statement.format(real=self._db.real, blob=self._db.blob))
                    self._q(conn, "INSERT INTO schema_migrations (version, description, applied_at) "
                                  "VALUES (?, ?, ?)", (version, description, self.clock()))
                    applied.append(version)
                conn.execute("COMMIT")
                return applied
            except BaseException:
                conn.execute("ROLLBACK")
                raise

        return self._run(go)

    def check_schema(self) -> int:
        """The schema version, when this database holds the desk's schema at the current version;
        else InsightError (field `db`) saying what was found. Reads only."""
        want = MIGRATIONS[-1][0]

        def go(conn: Any) -> tuple[bool, int | None, bool]:
            if not self._db.has_table(conn, "schema_migrations"):
                return False, None, False
            have = self._q(conn, "SELECT max(version) FROM schema_migrations").fetchone()[0]
            return True, have, self._db.has_table(conn, "requests")

        where = redact(self.url)
        try:
            table, have, requests = self._run(go)
        except DatabaseError as e:
            if self._db.name != "sqlite":
                raise  # a server that does not answer: try again later
            # a file that is not an SQLite database, or not readable
            raise InsightError("db", schema_expected(), f"{where}: {e.got}") from None
        if not table:
            got = "no schema_migrations table (not a desk database, or one never started)"
        elif have is None:
            got = "an empty schema_migrations table (no migration applied)"
        elif have < want:
            got = f"schema version {have} (start `insight desk serve --db` on it once to migrate it)"
        elif have > want:
            got = f"schema version {have}, newer than this insight's {want} (upgrade insight)"
        elif not requests:
            got = "no requests table"
        else:
            return int(have)
        raise InsightError("db", schema_expected(), f"{where}: {got}")

    def schema_version(self) -> int:
        return self._run(lambda c: self._q(c, "SELECT max(version) FROM schema_migrations").fetchone()[0])

    # --- robots ---------------------------------------------------------------------------------

    def raise_request(self, req: NewRequest) -> tuple[dict[str, Any], bool]:
        """Commit a new request: (the row, True); the same id with the same content again (a retry):
        (the stored row, False); the same id with different content: Conflict; a new request of a
        robot_id that holds `max_open_per_robot` open ones already: TooMany (a retry of one of them
        still answers). The count and the insert are two statements: replicas raising for one robot
        at the same instant may pass the bound by one each (a robot raises one request at a time)."""
        if req.frame is not None:
            validate.jpeg(req.frame, self.max_frame_bytes)
        values = (req.request_id, req.robot_id, req.episode_id, req.step, req.probability, req.reason,
                  req.task, req.model_version, req.decisions_json, req.frame, self.clock())

        def go(conn: Any) -> tuple[dict[str, Any], bool, bytes | None]:
            if self._get(conn, req.request_id) is None:
                held = self._q(conn, "SELECT count(*) FROM requests WHERE state = 'open' AND robot_id = ?",
                               (req.robot_id,)).fetchone()[0]
                if held >= self.max_open_per_robot:
                    raise TooMany("robot_id", f"at most {self.max_open_per_robot} open requests per robot "
                                  "(answer or wait for the open ones)",
                                  f"{req.robot_id[:80]!r} holds {held} open")
            cur = self._q(conn, "INSERT INTO requests (request_id, robot_id, episode_id, step, probability, "
                                "reason, task, model_version, decisions, frame, raised_at, state, note) "
                                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 'open', '') "
                                "ON CONFLICT (request_id) DO NOTHING", values)
            created = cur.rowcount == 1
            row = self._get(conn, req.request_id)
            frame = self._q(conn, "SELECT frame FROM requests WHERE request_id = ?",
                            (req.request_id,)).fetchone()[0]
            return row, created, (bytes(frame) if frame is not None else None)

        row, created, frame = self._run(go)
        if not created:
            same = {k: row[k] for k in _CONTENT} == {
                **{k: getattr(req, k) for k in _CONTENT if k != "decisions"}, "decisions": req.decisions}
            if not same or frame != req.frame:
                differ = next((k for k in _CONTENT if row[k] != (req.decisions if k == "decisions"
                                                                 else getattr(req, k))), "frame_jpeg_b64")
                raise Conflict("request_id", "a new id, or a retry with the same content",
                               f"{req.request_id} already raised with a different {differ}", row)
        return row, created

    def _get(self, conn: Any, rid: str) -> dict[str, Any] | None:
        r = self._q(conn, f"SELECT {_SELECT} FROM requests WHERE request_id = ?", (rid,)).fetchone()
        return None if r is None else _row(r)

    def get(self, rid: str) -> dict[str, Any]:
        """One request (no frame); NotFound when unknown."""
        rid = validate.request_id(rid)
        row = self._run(lambda c: self._get(c, rid))
        if row is None:
            raise NotFound("request_id", "the id of a raised request", rid)
        return row

    def answers_of(self, rids: Iterable[str]) -> dict[str, dict[str, Any]]:
        """The answered requests among `rids` (what the long-poll watcher rereads): one query per
        ANSWERS_CHUNK ids, under every database's bound on bound variables."""
        rids = list(rids)
        out: dict[str, dict[str, Any]] = {}
        for i in range(0, len(rids), ANSWERS_CHUNK):
            chunk = tuple(rids[i:i + ANSWERS_CHUNK])
            marks = ", ".join("?" * len(chunk))
            rows = self._run(lambda c, chunk=chunk, marks=marks: self._q(
                c, f"SELECT {_SELECT} FROM requests WHERE state = 'answered' AND request_id IN ({marks})",
                chunk).fetchall())
            out.update((r["request_id"], r) for r in map(_row, rows))
        return out

    def frame(self, rid: str) -> bytes | None:
        """The request's JPEG frame, None when it has none; NotFound when unknown."""
        rid = validate.request_id(rid)
        r = self._run(lambda c: self._q(c, "SELECT frame FROM requests WHERE request_id = ?",
                                        (rid,)).fetchone())
        if r is None:
            raise NotFound("request_id", "the id of a raised request", rid)
        return None if r[0] is None else bytes(r[0])

    # --- operators ------------------------------------------------------------------------------

    @staticmethod
    def _listing(state: str, limit: int) -> tuple[str, int]:
        """(WHERE ... ORDER BY ... LIMIT ?, limit) of a list, both checked."""
        state = validate.state(state)
        limit = validate.integer("limit", limit, 1, MAX_LIST)
        where, order = {"open": ("WHERE state = 'open'", "raised_at, request_id"),
                        "answered": ("WHERE state = 'answered'", "answered_at DESC, request_id"),
                        "all": ("", "raised_at DESC, request_id")}[state]
        return f"FROM requests {where} ORDER BY {order} LIMIT ?", limit

    def list(self, state: str = "open", limit: int = DEFAULT_LIST) -> list[dict[str, Any]]:
        """Open requests oldest first, answered ones newest answered first, `all`: newest raised first;
        at most `limit` (1..MAX_LIST)."""
        tail, limit = self._listing(state, limit)
        rows = self._run(lambda c: self._q(c, f"SELECT {_SELECT} {tail}", (limit,)).fetchall())
        return [_row(r) for r in rows]

    def list_keys(self, state: str = "open", limit: int = DEFAULT_LIST) -> list[tuple[str, str]]:
        """(request_id, state) of the rows `list(state, limit)` returns, in its order, without their
        content: what the list's ETag is made of. A row never changes but for its one move from open
        to answered (raising is insert-only; answering sets state and the answer's columns at once),
        so these pairs decide the list's content (all but the clock's `age_s`)."""
        tail, limit = self._listing(state, limit)
        return [(r[0], r[1]) for r in self._run(lambda c: self._q(
            c, f"SELECT request_id, state {tail}", (limit,)).fetchall())]

    def answer(self, rid: str, answer: str, note: str, operator: str) -> dict[str, Any]:
        """Answer an open request, once: the answered row; Conflict (with the stored row) when it was
        already answered; NotFound when unknown."""
        rid = validate.request_id(rid)
        answer, note = validate.answer({"answer": answer, "note": note})
        operator = validate.operator_name(operator)

        def go(conn: Any) -> tuple[bool, dict[str, Any] | None]:
            # RETURNING: the row comes back from the statement that commits it, so a committed answer
            # is never reported as refused because a later read failed.
            won = self._q(conn, "UPDATE requests SET state = 'answered', answer = ?, note = ?, "
                                "answered_by = ?, answered_at = ? WHERE request_id = ? AND state = 'open' "
                                f"RETURNING {_SELECT}",
                          (answer, note, operator, self.clock(), rid)).fetchone()
            if won is not None:
                return True, _row(won)
            return False, self._get(conn, rid)

        won, row = self._run(go)
        if row is None:
            raise NotFound("request_id", "the id of a raised request", rid)
        if not won:
            raise Conflict("request_id", "an open request",
                           f"already answered {row['answer']} by {row['answered_by']}", row)
        return row

    def answered(self, since: float | None = None, after_id: str = "",
                 limit: int | None = None) -> list[dict[str, Any]]:
        """Answered requests in answer order (answered_at, then request_id), for label export.

        `since`, `after_id`: only those answered after this point (exclusive; pass the last row's
        answered_at and request_id to page on); `limit`: at most this many (None: all)."""
        clauses, params = ["state = 'answered'"], []
        if since is not None:
            clauses.append("(answered_at > ? OR (answered_at = ? AND request_id > ?))")
            params += [float(since), float(since), after_id]
        tail = ""
        if limit is not None:
            tail = " LIMIT ?"
            params.append(validate.integer("limit", limit, 1, MAX_ANSWERED_PAGE))
        rows = self._run(lambda c: self._q(
            c, f"SELECT {_SELECT} FROM requests WHERE {' AND '.join(clauses)} "
               f"ORDER BY answered_at, request_id{tail}", tuple(params)).fetchall())
        return [_row(r) for r in rows]

    # --- health and metrics ---------------------------------------------------------------------

    def open_stats(self) -> tuple[int, float | None]:
        """(number of open requests, the oldest one's raised_at or None)."""
        n, oldest = self._run(lambda c: self._q(
            c, "SELECT count(*), min(raised_at) FROM requests WHERE state = 'open'").fetchone())
        return int(n), oldest

    def ping(self) -> None:
        """DatabaseError unless the database answers a query now."""
        self._run(self._db.ping)

    # --- retention ------------------------------------------------------------------------------

    def prune(self, answered_before: float) -> dict[str, int]:
        """Delete the requests answered before `answered_before` (epoch seconds), their frames with
        them (one row each); never an open one. The counts: deleted, of them with_frame, and what
        is left (open, answered)."""

        def go(conn: Any) -> dict[str, int]:
            rows = self._q(conn, "DELETE FROM requests WHERE state = 'answered' AND answered_at < ? "
                                 "RETURNING frame IS NOT NULL", (float(answered_before),)).fetchall()
            left = dict(self._q(conn, "SELECT state, count(*) FROM requests GROUP BY state").fetchall())
            return {"deleted": len(rows), "with_frame": sum(bool(r[0]) for r in rows),
                    "open": int(left.get("open", 0)), "answered": int(left.get("answered", 0))}

        return self._run(go)
