"""`Store(url, migrate=False)`, the read-only open of `insight label import --desk`, on SQLite and on
a real PostgreSQL: it reads a desk's database as it is; it refuses one without the desk's schema
(a missing file, an empty database, another program's file, a schema older or newer than this
insight's) with an error naming `db` and the URL; and it creates, migrates and locks nothing."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from insight_cli.label import _open_desk
from insight_cli.main import main
from insight_core.errors import InsightError
from insight_desk.store import MIGRATIONS, DatabaseError, Store
from insight_desk.validate import new_request
from tests.desk.deskutil import body, new_id


def tables(url: str) -> list[str]:
    """The tables in the database, read without the Store (and without creating anything)."""
    if url.startswith("sqlite:///"):
        path = Path(url[len("sqlite:///"):])
        if not path.exists():
            return []
        with sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True) as conn:
            return sorted(r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'"))
    import psycopg

    with psycopg.connect(url, autocommit=True) as conn:
        return sorted(r[0] for r in conn.execute(
            "SELECT table_name FROM information_schema.tables WHERE table_schema = 'public'"))


def refused(url: str, got: str) -> InsightError:
    with pytest.raises(InsightError) as e:
        Store(url, migrate=False)
    assert e.value.field == "db" and not isinstance(e.value, DatabaseError)
    assert e.value.expected.startswith(f"a desk database (schema version {MIGRATIONS[-1][0]}")
    assert url in str(e.value.got) and got in str(e.value.got), e.value
    return e.value


def empty_database(db_url: str) -> None:
    """SQLite: an empty file (what sqlite3 makes of a mistyped path); PostgreSQL: the fixture's
    freshly created database, which is empty already."""
    if db_url.startswith("sqlite:///"):
        Path(db_url[len("sqlite:///"):]).touch()


def test_an_empty_database_is_refused_and_left_empty(db_url: str) -> None:
    empty_database(db_url)
    refused(db_url, "no schema_migrations table")
    assert tables(db_url) == []
    if db_url.startswith("sqlite:///"):
        assert Path(db_url[len("sqlite:///"):]).stat().st_size == 0


def test_a_missing_sqlite_file_or_another_programs_file_is_refused(tmp_path: Path) -> None:
    missing = tmp_path / "no-such-folder" / "desk.sqlite3"
    refused(f"sqlite:///{missing}", "no such file")
    assert not missing.parent.exists()  # neither the file nor its folder is created
    other = tmp_path / "notes.txt"
    other.write_bytes(b"not a database, " * 512)
    refused(f"sqlite:///{other}", "DatabaseError")
    assert other.read_bytes() == b"not a database, " * 512
    foreign = tmp_path / "foreign.sqlite3"
    with sqlite3.connect(foreign) as conn:
        conn.execute("CREATE TABLE requests (x)")
    refused(f"sqlite:///{foreign}", "no schema_migrations table")


def test_a_desk_database_is_read_as_it_is_and_never_migrated(db_url: str) -> None:
    desk = Store(db_url)
    rid = new_id()
    desk.raise_request(new_request(rid, body()))
    desk.answer(rid, "resume", "seen", "ada")
    before = tables(db_url)
    reader = Store(db_url, migrate=False)
    try:
        assert reader.check_schema() == reader.schema_version() == MIGRATIONS[-1][0]
        assert [(r["request_id"], r["answer"], r["answered_by"]) for r in reader.answered()] == [
            (rid, "resume", "ada")]
    finally:
        reader.close()
    assert tables(db_url) == before
    count = "SELECT count(*) FROM schema_migrations"
    assert desk._run(lambda c: desk._q(c, count).fetchone()[0]) == len(MIGRATIONS)

    # A schema newer than this insight's, or none applied: refused, and left as it was.
    desk._run(lambda c: desk._q(c, "INSERT INTO schema_migrations (version, description, applied_at) "
                                   "VALUES (?, ?, ?)", (99, "from the future", 0.0)))
    refused(db_url, "schema version 99, newer")
    desk._run(lambda c: desk._q(c, "DELETE FROM schema_migrations"))
    refused(db_url, "an empty schema_migrations table")
    assert desk._run(lambda c: desk._q(c, count).fetchone()[0]) == 0  # not migrated by the reader
    desk.close()


def test_a_reader_takes_no_write_lock(db_url: str) -> None:
    """A desk holding its migration lock (SQLite: the one writer; PostgreSQL: the advisory lock)
    does not hold up the reader: it opens and reads (it would otherwise wait up to 30 s and fail)."""
    desk = Store(db_url)
    rid = new_id()
    desk.raise_request(new_request(rid, body()))
    desk.answer(rid, "take_over", "", "bob")
    writer = desk._db.connect()
    desk._db.begin_migration(writer)
    try:
        reader = Store(db_url, migrate=False)
        assert [r["request_id"] for r in reader.answered()] == [rid]
        reader.close()
    finally:
        writer.execute("ROLLBACK")
        writer.close()
        desk.close()


def test_label_import_refuses_a_database_without_the_schema(db_url: str, tmp_path: Path, capsys) -> None:
    empty_database(db_url)
    with pytest.raises(InsightError) as e:
        _open_desk(db_url)
    assert e.value.field == "--desk" and "no schema_migrations table" in str(e.value.got)
    assert main(["label", "import", "--desk", db_url, "--recording", str(tmp_path / "rec")]) != 0
    err = capsys.readouterr().err
    assert "error: --desk: expected a desk database (schema version" in err and db_url in err
    assert tables(db_url) == []
    Store(db_url).close()  # what the desk does on start; then label import reads it
    _open_desk(db_url).close()
