"""Recordings of a fleet: two workers (two real Recorders, one folder each, the same state keys)
score steps of the same episodes, so an episode's steps, its end row and its labels lie in
different folders. `insight dataset from-recordings A B` and `insight label import --recording A
--recording B` join them; labels the sidecar could not check (unknown episode, steps outside the
recorded ones) are reported and left out; copied or repeated folders are read once."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from insight_cli.main import main
from insight_core.recordings import (
    CLOSED_SUFFIX,
    LABELS,
    OPEN_SUFFIX,
    SEGMENTS,
    read_recording,
    read_recordings,
    scan_segment,
    segment_files,
)
from insight_core.research.datasets import read_dataset
from insight_core.research.from_recordings import dataset_from_recording
from insight_server.episode_state import StateKeys

from .conftest import recording_core

SPLIT = 6  # steps of the episode whose steps alternate between the workers


@pytest.fixture(scope="module")
def fleet(checkpoint, steps, tmp_path_factory) -> tuple[Path, Path]:
    """Folders A (worker 0) and B (worker 1) of one fleet:
    - r1/split: steps 0, 2, 4 scored by A, 1, 3, 5 by B; its end row in B; a label (steps 1..3)
      given to A, one for steps 4..9 (past the recorded 5) given to B;
    - r1/a-only: every step in A, its end row and its label (0..1) in B;
    - r1/retry: step 0 in A, retried (same state, same payload) in B, step 1 and the end in A;
    - r1/conflict: step 1 in A, then again in B with another payload (same state: a stateless
      sidecar cannot refuse it), step 2 and the end in B;
    - r2/running: steps in A and B, no end;
    - a label for r1/nope, an episode no folder recorded, given to A."""
    root = tmp_path_factory.mktemp("fleet")
    keys = StateKeys(b"fleet-key-" * 4)
    a = recording_core(checkpoint, root / "A", worker="0", keys=keys)
    b = recording_core(checkpoint, root / "B", worker="1", keys=keys, episodes=a.episodes)
    for i in range(SPLIT):
        (a, b)[i % 2].step("r1", "split", i, steps[i])
    b.end("r1", "split", "failure")
    a.core.label_steps("r1", "split", 1, 3, True, "alice")
    b.core.label_steps("r1", "split", 4, 9, True, "bob")  # out of range: the join reports it
    for i in range(3):
        a.step("r1", "a-only", i, steps[10 + i])
    b.end("r1", "a-only", "success")
    b.core.label_steps("r1", "a-only", 0, 1, False, "carol")
    a.step("r1", "retry", 0, steps[20])
    b.step("r1", "retry", 0, steps[20], retry=True)
    a.step("r1", "retry", 1, steps[21])
    a.end("r1", "retry", "success")
    a.step("r1", "conflict", 0, steps[30])
    a.step("r1", "conflict", 1, steps[31])
    b.step("r1", "conflict", 1, steps[32], retry=True)
    b.step("r1", "conflict", 2, steps[33])
    b.end("r1", "conflict", "failure")
    a.step("r2", "running", 0, steps[0])
    b.step("r2", "running", 1, steps[1])
    a.core.label_steps("r1", "nope", 0, 1, True, "alice")  # no folder has it: the join reports it
    for rc in (a, b):
        rc.close()
    return root / "A", root / "B"


def _episodes(ds) -> dict[str, tuple]:
    return {ep.episode_id: (ep.outcome, [s.index for s in ep.steps], ep.labels.tolist(),
                            [s.features.tolist() for s in ep.steps]) for ep in ds.episodes}


def _summary(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_from_recordings_joins_an_episode_across_two_folders(fleet, tmp_path, steps, capsys):
    a, b = fleet
    assert {p.name.split("-")[0] for p in segment_files(a)} == {"w0"}
    assert {p.name.split("-")[0] for p in segment_files(b)} == {"w1"}
    out = tmp_path / "ds"
    assert main(["dataset", "from-recordings", str(a), str(b), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    summary = json.loads(printed.strip().splitlines()[-1])
    assert summary["folders"] == 2 and summary["episodes_seen"] == 5 and summary["episodes_kept"] == 4
    assert (summary["dropped_no_end"], summary["dropped_steps_missing"],
            summary["ends_without_steps"]) == (1, 0, 0)
    assert (summary["retries_deduplicated"], summary["conflicting_duplicates"]) == (1, 1)
    assert (summary["labels_applied"], summary["labels_unknown_episode"], summary["labels_out_of_range"],
            summary["labels_episode_left_out"], summary["labels_unmatched"]) == (2, 1, 1, 0, 2)
    # the labels not used are named: robot/episode, steps, labeller and what is wrong
    named = summary["labels_not_used"]
    assert len(named) == 2
    assert any(n.startswith("r1/nope steps 0..1") and "by alice" in n and "no recorded step" in n
               for n in named)
    assert any(n.startswith("r1/split steps 4..9") and "by bob" in n
               and "last_step: expected a step index in the recorded range 0..5, got 9" in n for n in named)
    assert "label not used: r1/nope steps 0..1" in printed
    assert "in 2 recording folders" in printed

    eps = {ep.episode_id: ep for ep in read_dataset(out).episodes}
    assert set(eps) == {"r1/split", "r1/a-only", "r1/retry", "r1/conflict"}
    split = eps["r1/split"]
    assert [s.index for s in split.steps] == list(range(SPLIT)) and split.outcome == 1
    assert all(np.array_equal(s.features, steps[i]) for i, s in enumerate(split.steps))
    assert split.labels.tolist() == [-1, 1, 1, 1, -1, -1]  # bob's 4..9 not used
    assert eps["r1/a-only"].labels.tolist() == [0, 0, -1] and eps["r1/a-only"].outcome == 0
    assert len(eps["r1/retry"].steps) == 2
    conflict = eps["r1/conflict"]
    assert np.array_equal(conflict.steps[1].features, steps[31])  # the first recorded, A's
    assert [s.index for s in conflict.steps] == [0, 1, 2]


def test_each_folder_alone_lacks_what_the_other_holds(fleet):
    """Each folder alone: the episodes whose steps or end lie in the other are left out, each
    for its reason."""
    a, b = fleet
    ds_a, sa, _ = dataset_from_recording(read_recording(a))
    ds_b, sb, _ = dataset_from_recording(read_recording(b))
    assert {ep.episode_id for ep in ds_a.episodes} == {"r1/retry"}
    assert {ep.episode_id for ep in ds_b.episodes} == set()
    assert (sa.dropped_no_end, sa.ends_without_steps) == (4, 0)  # split, a-only, conflict, running
    # split and conflict lack A's steps; a-only has only its end; retry (its retried step 0) and
    # running have no end in B
    assert (sb.dropped_steps_missing, sb.ends_without_steps, sb.dropped_no_end) == (2, 1, 2)


def test_folders_copied_into_one_or_given_twice_read_as_the_same_recording(fleet, tmp_path, capsys):
    a, b = fleet
    assert main(["dataset", "from-recordings", str(a), str(b), "--out", str(tmp_path / "two")]) == 0
    two = _summary(capsys)
    # both folders copied into one: no file name collides, the same episodes come out
    merged = tmp_path / "merged"
    for folder in (a, b):
        shutil.copytree(folder, merged, dirs_exist_ok=True)
    for sub in (SEGMENTS, LABELS):
        assert len(list((merged / sub).iterdir())) == sum(len(list((f / sub).iterdir())) for f in (a, b))
    assert main(["dataset", "from-recordings", str(merged), "--out", str(tmp_path / "one")]) == 0
    one = _summary(capsys)
    # a copy of A beside A (and A named twice): its segments and labels are read once
    copy = tmp_path / "A-copy"
    shutil.copytree(a, copy)
    assert main(["dataset", "from-recordings", str(a), str(b), str(a), str(copy),
                 "--out", str(tmp_path / "copies")]) == 0
    copies = _summary(capsys)
    assert copies["folders"] == 3  # A named twice is one folder
    assert copies["duplicate_segments"] == len(segment_files(a)) and copies["duplicate_labels"] == 2
    expected = _episodes(read_dataset(tmp_path / "two"))
    for name, summary in (("one", one), ("copies", copies)):
        assert _episodes(read_dataset(tmp_path / name)) == expected, name
        for key in ("episodes_kept", "retries_deduplicated", "conflicting_duplicates", "labels_applied",
                    "labels_unknown_episode", "labels_out_of_range", "steps_kept"):
            assert summary[key] == two[key], (name, key)


def test_a_copy_taken_while_a_segment_grew_keeps_the_longer(fleet, tmp_path):
    """A folder copied while its writer ran holds its newest segment still open and shorter: the
    reader takes the copy with more rows, once, in whichever order the folders come."""
    a, _ = fleet
    copy = tmp_path / "A-early"
    shutil.copytree(a, copy)
    newest = segment_files(copy)[-1]
    table, _ = scan_segment(newest)
    newest.unlink()
    still_open = newest.with_name(newest.name.removesuffix(CLOSED_SUFFIX) + OPEN_SUFFIX)
    with pa.OSFile(str(still_open), "wb") as sink:
        pa.ipc.new_stream(sink, table.schema).write_table(table.slice(0, 3))  # no end-of-stream marker
    rows = read_recording(a).table.num_rows
    assert read_recording(copy).table.num_rows < rows
    for order in ((a, copy), (copy, a)):
        rec = read_recordings(order)
        assert rec.table.num_rows == rows and rec.duplicate_segments == len(segment_files(a)), order
        assert all(s.closed for s in rec.segments), order


def test_label_import_checks_rows_against_every_folder_and_writes_into_the_first(fleet, tmp_path, capsys):
    a0, b0 = fleet
    a, b = tmp_path / "A", tmp_path / "B"  # copies: this test writes labels
    shutil.copytree(a0, a)
    shutil.copytree(b0, b)
    csv = tmp_path / "labels.csv"
    csv.write_text("robot_id,episode_id,first_step,last_step,help\nr1,split,0,5,0\n")
    # B alone recorded the odd steps 1..5 of r1/split: step 0 is not in its range
    assert main(["label", "import", str(csv), "--recording", str(b)]) == 2
    assert ("labels.csv line 2.first_step: expected a step index in the recorded range 1..5, got 0"
            in capsys.readouterr().err)
    assert main(["label", "import", str(csv), "--recording", str(b), "--recording", str(a)]) == 0
    capsys.readouterr()
    [imported] = (b / LABELS).glob("import-*.jsonl")  # into the first folder
    assert not list((a / LABELS).glob("import-*"))
    assert imported.name.count("-") == 2
    assert main(["dataset", "from-recordings", str(a), str(b), "--out", str(tmp_path / "ds")]) == 0
    assert _summary(capsys)["labels_applied"] == 3
    split = next(ep for ep in read_dataset(tmp_path / "ds").episodes if ep.episode_id == "r1/split")
    assert split.labels.tolist() == [0] * SPLIT  # the later label (the import) wins everywhere
