"""The desk's Store on SQLite and on a real PostgreSQL: raise (idempotent), get, list, frame,
answer once, the label export, migrations, restarts, and every field's check."""

from __future__ import annotations

import threading

import pytest

from insight_core.errors import InsightError
from insight_desk import validate
from insight_desk.store import MIGRATIONS, Conflict, NotFound, Store
from insight_desk.validate import TooLarge, new_request
from tests.desk.deskutil import JPEG, body, new_id


def raised(store: Store, **over: object) -> dict:
    rid = new_id()
    row, created = store.raise_request(new_request(rid, body(**over)))
    assert created
    return row


def test_raise_get_and_retry(store: Store) -> None:
    rid = new_id()
    req = new_request(rid, body(frame_jpeg_b64=None))
    row, created = store.raise_request(req)
    assert created and row["state"] == "open" and row["answer"] is None and not row["has_frame"]
    assert row["decisions"] == [[5, 0.2, 0], [6, None, 1], [7, 0.91, 1]]
    again, created = store.raise_request(req)  # a retry: the stored row, not a second one
    assert not created and again == row
    assert store.get(rid) == row
    assert store.open_stats() == (1, row["raised_at"])
    with pytest.raises(Conflict, match="different step"):
        store.raise_request(new_request(rid, body(step=8)))
    with pytest.raises(NotFound):
        store.get(new_id())


def test_frames_round_trip_and_count_in_the_content(store: Store) -> None:
    import base64

    rid = new_id()
    b64 = base64.b64encode(JPEG).decode()
    row, _ = store.raise_request(new_request(rid, body(frame_jpeg_b64=b64)))
    assert row["has_frame"] and store.frame(rid) == JPEG
    with pytest.raises(Conflict, match="frame"):
        store.raise_request(new_request(rid, body(frame_jpeg_b64=base64.b64encode(JPEG + b"x").decode())))
    assert store.frame(raised(store)["request_id"]) is None


def test_answer_once(store: Store) -> None:
    rid = raised(store, model_version="m-7")["request_id"]
    row = store.answer(rid, "take_over", "gripper stuck", "ada")
    assert (row["state"], row["answer"], row["note"], row["answered_by"]) == (
        "answered", "take_over", "gripper stuck", "ada")
    assert row["answered_at"] >= row["raised_at"]
    with pytest.raises(Conflict, match="already answered take_over by ada") as e:
        store.answer(rid, "resume", "", "bob")
    assert e.value.row["answered_by"] == "ada"
    assert store.get(rid)["answer"] == "take_over"
    with pytest.raises(NotFound):
        store.answer(new_id(), "resume", "", "bob")
    with pytest.raises(InsightError, match="^answer"):
        store.answer(raised(store)["request_id"], "proceed", "", "bob")


def test_lists_and_export_order(store: Store) -> None:
    clock = [1000.0]
    store.clock = lambda: clock[0]
    rows = []
    for i in range(5):
        clock[0] += 1
        rows.append(raised(store, step=i))
    assert [r["step"] for r in store.list("open")] == [0, 1, 2, 3, 4]  # oldest first
    for i in (3, 1, 4):
        clock[0] += 1
        store.answer(rows[i]["request_id"], "resume", "", "ada")
    assert [r["step"] for r in store.list("open")] == [0, 2]
    assert [r["step"] for r in store.list("answered")] == [4, 1, 3]  # newest answered first
    assert [r["step"] for r in store.list("all", limit=2)] == [4, 3]
    export = store.answered()
    assert [r["step"] for r in export] == [3, 1, 4]  # in answer order
    first = store.answered(limit=1)[0]
    rest = store.answered(since=first["answered_at"], after_id=first["request_id"])
    assert [r["step"] for r in rest] == [1, 4]
    assert store.open_stats() == (2, 1001.0)
    with pytest.raises(InsightError, match="^state"):
        store.list("closed")
    with pytest.raises(InsightError, match="^limit"):
        store.list("open", limit=0)


def test_concurrent_answers_exactly_one_wins(store: Store) -> None:
    for _ in range(20):
        rid = raised(store)["request_id"]
        barrier = threading.Barrier(4)
        results: list[str] = []

        def click(name: str, rid: str = rid, barrier: threading.Barrier = barrier,
                  results: list[str] = results) -> None:
            barrier.wait()
            try:
                store.answer(rid, "resume", "", name)
                results.append("won")
            except Conflict:
                results.append("conflict")

        threads = [threading.Thread(target=click, args=(f"op{i}",)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert sorted(results) == ["conflict"] * 3 + ["won"]


def test_a_request_survives_reopening(db_url: str) -> None:
    s = Store(db_url)
    rid = raised(s)["request_id"]
    s.close()
    s = Store(db_url)  # a restarted desk: migrations are not applied twice, the request is there
    try:
        assert s.get(rid)["state"] == "open"
        assert s.schema_version() == MIGRATIONS[-1][0]
        assert s.migrate() == []
    finally:
        s.close()


def test_replicas_migrating_at_once_migrate_once(db_url: str) -> None:
    stores, errors = [], []

    def open_one() -> None:
        try:
            stores.append(Store(db_url))
        except Exception as e:  # noqa: BLE001 (asserted below)
            errors.append(e)

    threads = [threading.Thread(target=open_one) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(stores) == 4
    assert stores[0]._run(lambda c: c.execute("SELECT count(*) FROM schema_migrations").fetchone()[0]) \
        == len(MIGRATIONS)
    for s in stores:
        s.close()


# --- validation: every field, by name ---------------------------------------------------------------

BAD_FIELDS = [
    ("robot_id", ""), ("robot_id", 7), ("robot_id", "r" * 129), ("episode_id", None),
    ("episode_id", "e" * 129),
    ("step", -1), ("step", 1.5), ("step", True), ("step", "7"), ("step", 2**31),
    ("probability", 1.5), ("probability", -0.1), ("probability", "0.5"), ("probability", float("nan")),
    ("reason", ""), ("reason", "x" * 65), ("task", 3), ("task", "t" * 257), ("task", "a\x00b"),
    ("model_version", "m" * 129), ("model_version", None),
    ("decisions", "[]"), ("decisions", [[1, 0.5]]), ("decisions", [[-1, 0.5, 1]]),
    ("decisions", [[1, 2.0, 1]]), ("decisions", [[1, 0.5, 2]]), ("decisions", [[1, 0.5, 0.0]]),
    ("frame_jpeg_b64", 5), ("frame_jpeg_b64", "not base64!"), ("frame_jpeg_b64", "iVBORw0KGgo="),
]


@pytest.mark.parametrize(("name", "value"), BAD_FIELDS, ids=[f"{n}={v!r}"[:40] for n, v in BAD_FIELDS])
def test_a_bad_field_is_named(name: str, value: object) -> None:
    with pytest.raises(InsightError) as e:
        new_request(new_id(), body(**{name: value}))
    assert e.value.field.split("[")[0] == name and not isinstance(e.value, TooLarge)


@pytest.mark.parametrize("name", ["robot_id", "episode_id", "step", "reason"])
def test_a_missing_field_is_named(name: str) -> None:
    with pytest.raises(InsightError, match=f"^{name}: expected present"):
        new_request(new_id(), body(**{name: ...}))


def test_unknown_fields_ids_and_bodies_are_refused() -> None:
    with pytest.raises(InsightError, match="^colour"):
        new_request(new_id(), body(colour="red"))
    for rid in ("ABC", "0" * 31, "g" * 32, "0" * 32 + "\n", 5):
        with pytest.raises(InsightError, match="^request_id"):
            new_request(rid, body())
    with pytest.raises(InsightError, match="^body"):
        new_request(new_id(), [1, 2])


def test_size_bounds_are_too_large() -> None:
    import base64

    with pytest.raises(TooLarge, match="^decisions"):
        new_request(new_id(), body(decisions=[[1, 0.5, 1]] * (validate.MAX_DECISIONS + 1)))
    big = base64.b64encode(JPEG + bytes(2000)).decode()
    with pytest.raises(TooLarge, match="^frame_jpeg_b64"):
        new_request(new_id(), body(frame_jpeg_b64=big), max_frame_bytes=1024)
    assert new_request(new_id(), body(decisions=[[1, 0.5, 1]] * validate.MAX_DECISIONS))
    with pytest.raises(InsightError, match="^note"):
        validate.answer({"answer": "resume", "note": "n" * (validate.MAX_NOTE_CHARS + 1)})


def test_database_urls() -> None:
    for url in ("mysql://x", "sqlite:///", "sqlite:///:memory:", "desk.db"):
        with pytest.raises(InsightError, match="^db"):
            Store(url)
