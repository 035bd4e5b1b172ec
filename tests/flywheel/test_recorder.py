"""The recorder beside a real scoring core: what a row holds, segments, workers merged, rotation,
drops (queue full, disk full) that never block scoring, and torn tails skipped, never half-read."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from insight_core.errors import InsightError
from insight_core.recordings import (
    CLOSED_SUFFIX,
    LABELS,
    OPEN_SUFFIX,
    parse_segment_name,
    read_recording,
    scan_segment,
    segment_files,
    segment_name,
)
from insight_core.research.from_recordings import dataset_from_recording
from insight_server.episode_state import StateKeys

from .conftest import recording_core


def test_a_step_row_holds_the_payload_features_and_the_decision(recording, steps):
    results = [recording.step("r1", "e1", i, steps[i]) for i in range(3)]
    recording.end("r1", "e1", "failure")
    recording.recorder.close()
    rec = read_recording(recording.directory)
    t = rec.table.to_pylist()
    assert [r["kind"] for r in t] == ["step"] * 3 + ["end"]
    for row, res, x in zip(t, results, steps, strict=False):
        assert np.array_equal(np.array(row["features"], dtype=np.float32).reshape(-1, 4), x)
        assert (row["help"], row["probability"], row["logit"], row["reason"], row["threshold"],
                row["model_version"]) == (res.help, res.probability, res.logit, res.reason, res.threshold,
                                          res.model_version)
        assert row["form"] == "features" and row["task"] == "pick" and row["time_ns"] > 0
    assert t[-1]["outcome"] == "failure" and t[-1]["scored_steps"] == 3
    assert {r["worker"] for r in t} == {recording.recorder.source}  # w0-<host>.<random>
    assert rec.contracts == (recording.core.models.current.contract,)
    assert recording.value("insight_recorded_steps_total") == 3
    assert recording.value("insight_recorder_bytes") > 0
    assert all(s.closed and s.torn_bytes == 0 for s in rec.segments)


def test_workers_write_their_own_segments_and_the_reader_merges_them(checkpoint, tmp_path, steps):
    """Worker 1 (same state keys: any worker scores any step) gets a retry of step 1 (same
    payload, same state), a repeated step 1 of another episode with another payload (a stateless
    sidecar cannot refuse it), and the rest: the merged reading keeps one of each step."""
    keys = StateKeys(b"k" * 32)
    a = recording_core(checkpoint, tmp_path / "rec", worker="0", keys=keys)
    b = recording_core(checkpoint, tmp_path / "rec", worker="1", keys=keys, episodes=a.episodes)
    for e in ("dup", "conflict"):
        a.step("r1", e, 0, steps[0])
        a.step("r1", e, 1, steps[1])
    b.step("r1", "dup", 1, steps[1], retry=True)
    b.step("r1", "conflict", 1, steps[7], retry=True)
    for e in ("dup", "conflict"):
        b.step("r1", e, 2, steps[2])
        b.end("r1", e, "success")
    for x in (a, b):
        x.close()
    assert {p.name.split("-")[0] for p in segment_files(tmp_path / "rec")} == {"w0", "w1"}
    rec = read_recording(tmp_path / "rec")
    assert {k: v.tolist() for k, v in rec.episode_steps().items()} == {("r1", "dup"): [0, 1, 2],
                                                                     ("r1", "conflict"): [0, 1, 2]}
    ds, summary, _ = dataset_from_recording(rec)
    assert (summary.retries_deduplicated, summary.conflicting_duplicates, summary.episodes_kept) == (1, 1, 2)
    conflict = next(ep for ep in ds.episodes if ep.episode_id == "r1/conflict")
    assert np.array_equal(conflict.steps[1].features, steps[1])  # the first one recorded


def test_rotation_keeps_the_folder_under_max_bytes(checkpoint, tmp_path, steps):
    rc = recording_core(checkpoint, tmp_path / "rec", max_bytes=40_000, segment_bytes=8_000)
    for e in range(24):
        rc.episode("r1", f"e{e}", steps[:4])
    rc.recorder.close()
    rc.core.close()
    files = segment_files(tmp_path / "rec")
    total = sum(p.stat().st_size for p in files)
    assert total <= 40_000 and rc.value("insight_recorder_rotated_segments_total") > 0
    assert rc.value("insight_recorder_bytes") == total
    # the newest episodes survive; rotation removed whole segments, so what is left reads cleanly
    rec = read_recording(tmp_path / "rec")
    assert ("r1", "e23") in rec.episode_steps() and ("r1", "e0") not in rec.episode_steps()
    assert rec.torn_segments == 0


def test_disk_full_drops_and_counts_and_scoring_goes_on(checkpoint, tmp_path, steps):
    rc = recording_core(checkpoint, tmp_path / "rec", min_free_bytes=1 << 62)  # no disk is that big
    rc.episode("r1", "e1", steps[:4])
    rc.recorder.close()
    rc.core.close()
    assert rc.value("insight_recorder_dropped_total", reason="disk_full") == 4
    assert rc.value("insight_recorded_steps_total") == 0
    assert rc.value("insight_steps_scored_total", transport="grpc") == 4


def test_a_full_queue_drops_and_counts_without_blocking(checkpoint, tmp_path, steps):
    rc = recording_core(checkpoint, tmp_path / "rec", queue_size=1)
    rc.recorder.close()  # the writer stops, so the one-slot queue stays full once filled
    rc.recorder._pending.append(("held",))
    rc.episode("r1", "e1", steps[:3], outcome=None)
    assert rc.value("insight_recorder_dropped_total", reason="queue_full") == 3
    assert rc.value("insight_steps_scored_total", transport="grpc") == 3
    rc.core.close()


def test_label_steps_checks_what_needs_no_recording_and_appends(recording, steps):
    """LabelSteps cannot know the episodes (another worker or replica may have recorded them):
    a label for an unknown episode or for steps past the recorded ones is appended, and the join
    reports it (test_fleet_recordings); only what is wrong on its own is refused."""
    recording.episode("r1", "e1", steps[:5])
    lab = recording.core.label_steps("r1", "e1", 1, 3, True, "operator-7")
    assert (lab.first_step, lab.last_step, lab.help, lab.labeller) == (1, 3, True, "operator-7")
    elsewhere = [recording.core.label_steps("r1", "nope", 0, 1, True, "op"),
                 recording.core.label_steps("r1", "e1", 2, 9, False, "op")]
    for args, error in [
        (("r1", "e1", 2, 3, False, ""), "labeller: expected a non-empty string"),
        (("r1", "e1", 3, 1, False, "op"), r"last_step: expected >= first_step \(3\), got 1"),
        (("r1", "e1", 0, 2**31, False, "op"), "last_step: expected a step index <= 2147483647"),
        (("r1/x", "e1", 0, 1, False, "op"), r"robot_id: expected 1-128 characters of \[A-Za-z0-9_.:-\]"),
        (("r1", "", 0, 1, False, "op"), "episode_id: expected 1-128 characters"),
        (("r1", "e1", 0, 1, "yes", "op"), "help: expected true or false"),
    ]:
        with pytest.raises(InsightError, match=error):
            recording.core.label_steps(*args)
    recording.recorder.close()
    assert read_recording(recording.directory).labels == (lab, *elsewhere)
    [labels_file] = (recording.directory / LABELS).iterdir()
    assert labels_file.name == f"{recording.recorder.source}.jsonl"
    _, summary, _ = dataset_from_recording(read_recording(recording.directory))
    assert (summary.labels_applied, summary.labels_unknown_episode, summary.labels_out_of_range) == (1, 1, 1)


def test_file_names_are_unique_per_recorder_and_parse_back(checkpoint, tmp_path, steps):
    """Two recorders with the same worker id (two replicas' worker 0) in one folder: distinct
    segment and labels files, each name parsed back to its worker, instance, start and sequence."""
    a, b = (recording_core(checkpoint, tmp_path / "rec", worker="0") for _ in range(2))
    assert a.recorder.instance != b.recorder.instance and a.recorder.source.startswith("w0-")
    for n, rc in enumerate((a, b)):
        rc.episode("r1", f"e{n}", steps[:2])
        rc.core.label_steps("r1", f"e{n}", 0, 1, True, "op")
        rc.close()
    names = [parse_segment_name(p.name) for p in segment_files(tmp_path / "rec")]
    assert sorted(n.instance for n in names) == sorted((a.recorder.instance, b.recorder.instance))
    assert all(n.worker == "0" and n.seq == 1 for n in names)
    assert len({p.name for p in (tmp_path / "rec" / LABELS).iterdir()}) == 2
    assert parse_segment_name("w3-00000000000000000007-000002.arrows.open").instance == ""  # older name
    assert parse_segment_name("notes.txt") is None
    _, summary, _ = dataset_from_recording(read_recording(tmp_path / "rec"))
    assert (summary.episodes_kept, summary.labels_applied, summary.episodes_strong) == (2, 2, 2)


def _segment_with_batches(tmp_path, checkpoint, steps):
    rc = recording_core(checkpoint, tmp_path / "rec", flush_s=0.0, batch_rows=1)
    rc.episode("r1", "e1", steps[:6], outcome=None)
    rc.recorder.close()
    rc.core.close()
    [path] = segment_files(tmp_path / "rec")
    return path


def test_a_torn_tail_is_detected_and_skipped_at_every_cut(tmp_path, checkpoint, steps):
    """Cut the last complete segment at every byte of its last two batches (what kill -9 in the
    middle of a write leaves): the reader returns exactly the batches before the cut, never part
    of one, and reports the torn bytes."""
    path = _segment_with_batches(tmp_path, checkpoint, steps)
    full, scan = scan_segment(path)
    assert scan.closed and scan.batches >= 6
    data = path.read_bytes()
    ends, src = [], pa.BufferReader(data)
    reader = pa.ipc.open_stream(src)
    for _ in range(scan.batches):
        reader.read_next_batch()
        ends.append(src.tell())
    cut_path = tmp_path / ("cut" + OPEN_SUFFIX)
    for cut in range(ends[-3] + 1, len(data) - 8):
        cut_path.write_bytes(data[:cut])
        table, s = scan_segment(cut_path)
        complete = sum(e <= cut for e in ends)
        assert (s.batches, s.closed) == (complete, False), cut
        assert s.torn_bytes == cut - ends[complete - 1], cut
        assert table.num_rows == complete and table.to_pylist() == full.slice(0, complete).to_pylist()
    assert path.name.endswith(CLOSED_SUFFIX)


def test_an_empty_segment_left_by_a_kill_after_rotation_is_read_as_empty(tmp_path, checkpoint, steps):
    """kill -9 between the recorder creating a segment and its first write leaves a 0-byte open
    file: the reader keeps every earlier row and reports the empty segment, with no error."""
    path = _segment_with_batches(tmp_path, checkpoint, steps)
    rows = read_recording(tmp_path / "rec").table.num_rows
    name = parse_segment_name(path.name)
    empty = path.with_name(segment_name(name.worker, name.instance, name.start_ns + 1, name.seq + 1)
                           + OPEN_SUFFIX)
    empty.touch()
    rec = read_recording(tmp_path / "rec")
    assert rec.table.num_rows == rows
    assert [(s.path, s.rows, s.closed, s.torn_bytes, s.error) for s in rec.segments][-1] == (
        str(empty), 0, False, 0, "")


def test_a_segment_closed_or_rotated_out_while_listed_is_read_or_skipped(tmp_path, checkpoint, steps,
                                                                         monkeypatch):
    """A live sidecar renames a segment .open -> closed, or deletes it (rotation), between the
    reader's listing and its read: the reader takes the closed file, or skips the gone one."""
    import insight_core.recordings as recordings

    path = _segment_with_batches(tmp_path, checkpoint, steps)
    rows = read_recording(tmp_path / "rec").table.num_rows
    stale = path.with_name(path.name.removesuffix(CLOSED_SUFFIX) + OPEN_SUFFIX)  # as listed before the rename
    monkeypatch.setattr(recordings, "segment_files", lambda d: [stale])
    assert read_recording(tmp_path / "rec").table.num_rows == rows
    path.unlink()  # rotated out after the listing
    assert read_recording(tmp_path / "rec").table.num_rows == 0
