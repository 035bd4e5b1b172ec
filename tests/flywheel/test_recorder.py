"""The recorder beside a real scoring core: what a row holds, segments, workers merged, rotation,
drops (queue full, disk full) that never block scoring, and torn tails skipped, never half-read."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from insight_core.errors import InsightError
from insight_core.recordings import (
    CLOSED_SUFFIX,
    OPEN_SUFFIX,
    read_recording,
    scan_segment,
    segment_files,
    segment_name,
)
from insight_core.research.from_recordings import dataset_from_recording
from insight_server.errors import UnknownEpisode

from .conftest import recording_core


def test_a_step_row_holds_the_payload_features_and_the_decision(recording, steps):
    results = [recording.step("r1", "e1", i, steps[i]) for i in range(3)]
    recording.core.end_episode("r1", "e1", "failure")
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
    assert rec.contracts == (recording.core.models.current.contract,)
    assert recording.value("insight_recorded_steps_total") == 3
    assert recording.value("insight_recorder_bytes") > 0
    assert all(s.closed and s.torn_bytes == 0 for s in rec.segments)


def test_workers_write_their_own_segments_and_the_reader_merges_them(checkpoint, tmp_path, steps):
    """Worker 1 is a restarted sidecar that gets a retry of step 1 (same payload), a conflicting
    step 1 of another episode, and the rest: the merged reading keeps one of each step."""
    a, b = (recording_core(checkpoint, tmp_path / "rec", worker=w) for w in ("0", "1"))
    for e in ("dup", "conflict"):
        a.step("r1", e, 0, steps[0])
        a.step("r1", e, 1, steps[1])
    b.step("r1", "dup", 1, steps[1])
    b.step("r1", "conflict", 1, steps[7])
    for e in ("dup", "conflict"):
        b.step("r1", e, 2, steps[2])
        b.core.end_episode("r1", e, "success")
    for x in (a, b):
        x.recorder.close()
        x.core.close()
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


def test_label_steps_validated_against_what_was_recorded(recording, steps):
    recording.episode("r1", "e1", steps[:5])
    lab = recording.core.label_steps("r1", "e1", 1, 3, True, "operator-7")
    assert (lab.first_step, lab.last_step, lab.help, lab.labeller) == (1, 3, True, "operator-7")
    with pytest.raises(UnknownEpisode, match="episode_id: expected an episode recently recorded"):
        recording.core.label_steps("r1", "nope", 0, 1, True, "op")
    in_range = r"last_step: expected a step index in the recorded range 0\.\.4, got 9"
    with pytest.raises(InsightError, match=in_range):
        recording.core.label_steps("r1", "e1", 2, 9, False, "op")
    with pytest.raises(InsightError, match="labeller: expected a non-empty string"):
        recording.core.label_steps("r1", "e1", 2, 3, False, "")
    recording.recorder.close()
    assert read_recording(recording.directory).labels == (lab,)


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
    worker, start, seq = path.name.removesuffix(CLOSED_SUFFIX).split("-")
    empty = path.with_name(segment_name(worker.removeprefix("w"), int(start) + 1, int(seq) + 1) + OPEN_SUFFIX)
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
