"""`insight label import` and `insight dataset from-recordings` on a real recording: strong labels
where given, weak otherwise (marked per episode), retries deduplicated, incomplete episodes left
out, clear errors for unknown episodes and ranges; the dataset trains with `insight train`."""

from __future__ import annotations

import json

import pytest

from insight_cli.main import main
from insight_core.recordings import LABELS, read_recording
from insight_core.research.datasets import read_dataset

from .conftest import recording_core


@pytest.fixture
def recorded(checkpoint, tmp_path, steps):
    rc = recording_core(checkpoint, tmp_path / "rec")
    for e in range(6):
        rc.episode("r1", f"e{e}", steps[e:e + 5], "failure" if e % 2 else "success")
    rc.episode("r2", "running", steps[:3], outcome=None)  # never ended: left out
    rc.step("r1", "e-retry", 0, steps[0])
    rc.step("r1", "e-retry", 0, steps[0], retry=True)  # an idempotent retry: scored and recorded again
    rc.step("r1", "e-retry", 1, steps[1])
    rc.end("r1", "e-retry", "failure")
    rc.close()
    return tmp_path / "rec"


def test_labels_import_then_dataset_from_recordings(recorded, tmp_path, capsys):
    csv = tmp_path / "labels.csv"
    csv.write_text("robot_id,episode_id,first_step,last_step,help,labeller\n"
                   "r1,e1,0,4,0,alice\n"
                   "r1,e1,3,4,yes,bob\n"  # a later interval wins where they overlap
                   "r1,e3,1,2,true,\n")
    assert main(["label", "import", str(csv), "--recording", str(recorded)]) == 0
    assert "appended 3 labelled intervals" in capsys.readouterr().out
    assert [lab.labeller for lab in read_recording(recorded).labels] == ["alice", "bob", "import:labels.csv"]
    out = tmp_path / "ds"
    assert main(["dataset", "from-recordings", str(recorded), "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes_kept"] == 7 and summary["dropped_no_end"] == 1
    assert summary["retries_deduplicated"] == 1 and summary["folders"] == 1
    assert (summary["episodes_strong"], summary["episodes_partial"], summary["episodes_weak"]) == (1, 1, 5)
    ds = read_dataset(out)
    eps = {ep.episode_id: ep for ep in ds.episodes}
    assert eps["r1/e1"].labels.tolist() == [0, 0, 0, 1, 1]
    assert eps["r1/e3"].labels.tolist() == [-1, 1, 1, -1, -1]
    assert eps["r1/e0"].labels.tolist() == [-1] * 5 and eps["r1/e0"].outcome == 0
    assert eps["r1/e1"].outcome == 1 and len(eps["r1/e-retry"].steps) == 2
    assert ds.metadata["label_source.r1/e1"] == "strong" and ds.metadata["label_source.r1/e3"] == "partial"
    assert ds.metadata["label_source.r1/e0"] == "weak"
    # `insight train` runs on a recorded dataset unchanged (weak: episode outcomes)
    ckpt = tmp_path / "weak"
    assert main(["train", "--supervision", "weak", "--data", str(out), "--out", str(ckpt),
                 "--epochs", "1"]) == 0


@pytest.mark.parametrize("row, error", [
    ("r1,nope,0,1,1", "labels.csv line 2.episode_id: expected an episode recorded for robot 'r1', "
                      "got unknown episode 'nope'"),
    ("r1,e1,0,9,1", "labels.csv line 2.last_step: expected a step index in the recorded range 0..4, got 9"),
    ("r1,e1,3,1,1", "labels.csv line 2.last_step: expected >= first_step (3), got 1"),
    ("r1,e1,0,1,maybe", "labels.csv line 2.help: expected 1/0, true/false or yes/no, got 'maybe'"),
    ("r1,e1,x,1,1", "labels.csv line 2.first_step/last_step: expected integers"),
])
def test_label_import_refuses_rows_that_do_not_fit_the_recording(recorded, tmp_path, capsys, row, error):
    csv = tmp_path / "labels.csv"
    csv.write_text(f"robot_id,episode_id,first_step,last_step,help\n{row}\n")
    assert main(["label", "import", str(csv), "--recording", str(recorded)]) == 2
    assert error in capsys.readouterr().err
    assert not list((recorded / LABELS).glob("import-*"))  # nothing written


def test_from_recordings_refuses_a_folder_that_is_no_recording(tmp_path, capsys):
    assert main(["dataset", "from-recordings", str(tmp_path), "--out", str(tmp_path / "ds")]) == 2
    assert "recording: expected a folder with a segments/ subfolder" in capsys.readouterr().err
