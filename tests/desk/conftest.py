"""Fixtures of the desk's tests: a Store on a SQLite file, a real PostgreSQL 15 (Debian's package,
started once per session on 127.0.0.1 and a free port, as the `postgres` user when the tests run as
root: postgres refuses root), a fresh database per test, and `store` over both."""

from __future__ import annotations

import os
import secrets
import shutil
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest


def _pg_bin() -> Path:
    """Debian's PostgreSQL binaries: 15 (bookworm) when there, else the newest installed."""
    found = sorted(Path("/usr/lib/postgresql").glob("*/bin/postgres"),
                   key=lambda p: (p.parent.parent.name != "15", -int(p.parent.parent.name)
                                  if p.parent.parent.name.isdigit() else 0))
    return found[0].parent if found else Path("/usr/lib/postgresql/15/bin")


PG_BIN = _pg_bin()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Postgres:
    """A throwaway PostgreSQL cluster in a temp dir (no unix socket, TCP on loopback only)."""

    def __init__(self) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="insight-desk-pg-"))
        self.data = self.dir / "data"
        self.port = _free_port()
        self.as_user: list[str] = []
        if os.geteuid() == 0:
            shutil.chown(self.dir, "postgres", "postgres")
            self.as_user = ["runuser", "-u", "postgres", "--"]
        self.proc: subprocess.Popen | None = None

    def run(self, *cmd: str) -> None:
        out = subprocess.run([*self.as_user, *cmd], capture_output=True, text=True, timeout=120)
        if out.returncode != 0:
            raise RuntimeError(f"{cmd[0]} failed: {out.stdout}{out.stderr}")

    def start(self) -> Postgres:
        if not self.data.exists():
            self.run(str(PG_BIN / "initdb"), "-D", str(self.data), "-U", "postgres", "-A", "trust",
                     "--no-sync", "-E", "UTF8", "--locale", "C")
        log = open(self.dir / "postgres.log", "ab")  # noqa: SIM115 (the server's, closed in stop)
        self.proc = subprocess.Popen(
            [*self.as_user, str(PG_BIN / "postgres"), "-D", str(self.data), "-p", str(self.port),
             "-h", "127.0.0.1", "-c", "unix_socket_directories=", "-c", "fsync=off",
             "-c", "max_connections=200"], stdout=log, stderr=subprocess.STDOUT)
        self._log = log
        import psycopg

        deadline = time.monotonic() + 60
        while True:
            try:
                psycopg.connect(self.url("postgres"), connect_timeout=2).close()
                return self
            except psycopg.OperationalError:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("postgres did not start: "
                                       + (self.dir / "postgres.log").read_text()[-2000:]) from None
                time.sleep(0.1)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()  # smart shutdown: SIGTERM; then fast
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(30)
        self.proc = None
        self._log.close()

    def url(self, db: str) -> str:
        return f"postgresql://postgres@127.0.0.1:{self.port}/{db}"

    def create_db(self) -> str:
        import psycopg

        name = f"desk_{secrets.token_hex(6)}"
        with psycopg.connect(self.url("postgres"), autocommit=True) as conn:
            conn.execute(f"CREATE DATABASE {name}")
        return self.url(name)

    def drop_db(self, url: str) -> None:
        import psycopg

        name = url.rsplit("/", 1)[1]
        with psycopg.connect(self.url("postgres"), autocommit=True) as conn:
            conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")

    def remove(self) -> None:
        self.stop()
        shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture(scope="session")
def postgres() -> Iterator[Postgres]:
    if not (PG_BIN / "postgres").exists():
        pytest.skip(f"Debian's postgresql-15 is not installed ({PG_BIN}/postgres missing; "
                    ".ci/run installs it): the PostgreSQL tests need a real server")
    pg = Postgres().start()
    try:
        yield pg
    finally:
        pg.remove()


@pytest.fixture
def pg_url(postgres: Postgres) -> Iterator[str]:
    url = postgres.create_db()
    yield url
    postgres.drop_db(url)


@pytest.fixture
def sqlite_url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'desk.sqlite3'}"


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'desk.sqlite3'}"
    return request.getfixturevalue("pg_url")


@pytest.fixture
def store(db_url: str) -> Iterator[object]:
    from insight_desk.store import Store

    s = Store(db_url)
    yield s
    s.close()


@pytest.fixture
def desk(sqlite_url: str):
    """An in-process desk on a temp SQLite file, with the test tokens (deskutil)."""
    from insight_desk.store import Store
    from tests.desk.deskutil import DeskThread

    store = Store(sqlite_url)
    with DeskThread(store) as d:
        yield d
    store.close()
