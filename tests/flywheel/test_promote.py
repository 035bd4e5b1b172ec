"""`insight promote`: the gate on held-out recorded episodes, and the whole loop end to end:
a real recording sidecar serves while a scripted robot runs, steps are labelled by a privileged
rule (`insight label import`), a dataset is built, a candidate is trained for a few epochs,
promoted with --apply, and the sidecar serves (and records) the promoted version."""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
from pathlib import Path

import pytest

from insight_cli.main import main
from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request
from insight_core.checkpoint import Threshold, load_checkpoint, save_checkpoint
from insight_core.recordings import read_recording
from insight_core.research.datasets import read_dataset, write_dataset
from insight_core.scoring import Scorer
from insight_fleet.process import spawn_sidecar

from .conftest import recording_core


def _with_threshold(src: Path, dst: Path, threshold: Threshold) -> Path:
    model, meta = load_checkpoint(src)
    return save_checkpoint(dst, model, dataclasses.replace(meta, threshold=threshold))


@pytest.fixture
def held_out(checkpoint, tmp_path, steps) -> Path:
    """Recorded episodes whose strong labels are the checkpoint's own decisions (its F1 is 1)."""
    rc = recording_core(checkpoint, tmp_path / "rec")
    for e in range(6):
        results = [rc.step("r1", f"e{e}", i, x) for i, x in enumerate(steps[4 * e:4 * e + 4])]
        rc.end("r1", f"e{e}", "failure" if any(r.help for r in results) else "success")
        for r in results:
            rc.core.label_steps("r1", f"e{e}", r.step_index, r.step_index, r.help, "oracle")
    rc.recorder.close()
    rc.core.close()
    assert main(["dataset", "from-recordings", str(tmp_path / "rec"), "--out", str(tmp_path / "ds")]) == 0
    return tmp_path / "ds"


def test_promote_passes_an_equal_candidate_and_refuses_a_worse_one(checkpoint, held_out, tmp_path, capsys):
    meta_threshold = Scorer.from_checkpoint(checkpoint).meta.threshold
    equal = _with_threshold(checkpoint, tmp_path / "equal",
                            Threshold(meta_threshold.value - 1e-9, meta_threshold.applies_to))
    never = _with_threshold(checkpoint, tmp_path / "never", Threshold(1e3, "logit"))  # never asks
    capsys.readouterr()
    assert main(["promote", "--candidate", str(equal), "--baseline", str(checkpoint), "--data", str(held_out),
                 "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["level"] == "step" and r["promote"] and r["baseline"]["step"]["f1"] == 1.0
    assert r["candidate"]["version"] != r["baseline"]["version"]
    assert main(["promote", "--candidate", str(never), "--baseline", str(checkpoint),
                 "--data", str(held_out)]) == 1
    out = capsys.readouterr().out
    assert "REFUSE: step F1 0.000 < baseline 1.000 - tolerance 0.02" in out and "false_ask_rate" in out


@pytest.mark.slow
def test_the_loop_end_to_end(checkpoint, tmp_path, steps, capsys):
    serving = tmp_path / "serving-model"
    shutil.copytree(checkpoint, serving)
    rec = tmp_path / "rec"
    with spawn_sidecar(serving, "--workers", "1", "--record", str(rec)) as sidecar:  # insight serve --record
        address = sidecar.grpc_address
        client = HelpClient(address, deadline_s=5.0)
        client.wait_ready(10)
        # 1. the sidecar records while the robot runs; privileged label: a step needs help when
        # its mean token entropy is high (what the benchmark's privileged state would say)
        rows = ["robot_id,episode_id,first_step,last_step,help"]
        for e in range(10):
            xs = [steps[(5 * e + i) % len(steps)] for i in range(5)]
            for i, x in enumerate(xs):
                client.score(features_request(x, "robot-1", f"ep{e}", i, task="push"))
                rows.append(f"robot-1,ep{e},{i},{i},{int(x[:, 2].mean() > 1.2)}")
            client.end_episode("robot-1", f"ep{e}", "failure" if e % 3 == 0 else "success")
        baseline_version = client.model_info().version
        # 2. labels; 3. dataset (episodes 0-6 to train, 7-9 held out)
        (tmp_path / "labels.csv").write_text("\n".join(rows) + "\n")
        assert main(["label", "import", str(tmp_path / "labels.csv"), "--recording", str(rec)]) == 0
        assert main(["dataset", "from-recordings", str(rec), "--out", str(tmp_path / "all")]) == 0
        ds = read_dataset(tmp_path / "all")
        write_dataset(tmp_path / "train", ds.subset(range(7)))
        write_dataset(tmp_path / "held", ds.subset(range(7, 10)))
        # 4. train a few epochs; 5. promote (generous tolerance: a 3-epoch model on 35 steps) and apply
        assert main(["train", "--supervision", "strong", "--data", str(tmp_path / "train"),
                     "--out", str(tmp_path / "cand"), "--epochs", "3", "--val-fraction", "0.2"]) == 0
        capsys.readouterr()
        code = main(["promote", "--candidate", str(tmp_path / "cand"), "--baseline", str(serving),
                     "--data", str(tmp_path / "held"), "--tolerance", "0.9", "--apply", address,
                     "--install-to", str(serving)])
        out = capsys.readouterr().out
        assert code == 0, out
        candidate_version = Scorer.from_checkpoint(tmp_path / "cand").version
        assert f"now serves {candidate_version}" in out
        # 6. the sidecar serves the promoted version, and the recording says which model decided
        assert client.model_info().version == candidate_version != baseline_version
        client.score(features_request(steps[0], "robot-1", "after", 0, task="push"))
        client.end_episode("robot-1", "after", "success")
        client.close()
    t = read_recording(rec).table
    versions = {(r, v) for k, r, v in zip(t["kind"].to_pylist(), t["episode_id"].to_pylist(),
                                          t["model_version"].to_pylist(), strict=True) if k == "step"}
    assert ("after", candidate_version) in versions and ("ep0", baseline_version) in versions
    assert (serving.parent / "serving-model.previous").is_dir()
    print(out, file=sys.stderr)
