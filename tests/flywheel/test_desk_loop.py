"""The help desk's answers become labels, and the flywheel turns on them: record -> answer ->
build -> train -> promote.

- `insight label import --desk DB`: resume labels the step no-help, take over and abort help
  (labeller `desk:<operator>`), abort marks the episode failed; requests of episodes not in the
  recording are counted and named; importing twice writes nothing new.
- The loop: a real sidecar (`insight serve --record`), simulated robots whose help decisions
  raise desk requests through `DeskClient` and wait for the answer (a robot acts only on an
  answer), an operator answering through the desk's HTTP API with the operator token (its
  privileged view: whether the step really needed help), then `insight label import --desk`,
  `insight dataset from-recordings`, a short `insight train` and `insight promote --apply`.
"""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path

import pytest

pytest.importorskip("aiohttp")

from insight_cli.label import answered_rows  # noqa: E402
from insight_cli.main import main  # noqa: E402
from insight_client.decision import HelpDecision  # noqa: E402
from insight_client.desk import DeskClient  # noqa: E402
from insight_client.grpc_client import HelpClient  # noqa: E402
from insight_client.payload import features_request  # noqa: E402
from insight_core.errors import InsightError  # noqa: E402
from insight_core.recordings import LABELS, read_recording  # noqa: E402
from insight_core.research.datasets import read_dataset, write_dataset  # noqa: E402
from insight_core.scoring import Scorer  # noqa: E402
from insight_desk.store import Store  # noqa: E402
from insight_fleet.process import spawn_sidecar  # noqa: E402
from tests.client.desk_server import OPERATOR, ROBOT_TOKEN, DeskThread, answer, open_requests  # noqa: E402
from tests.desk.deskutil import until  # noqa: E402

from .conftest import recording_core  # noqa: E402


def help_at(robot: str, episode: str, step: int) -> HelpDecision:
    return HelpDecision(help=True, scored=True, reason="model", source="sidecar", robot_id=robot,
                        episode_id=episode, step_index=step, probability=0.8, model_version="v")


def label_files(rec: Path) -> list[Path]:
    return sorted((rec / LABELS).glob("import-*.jsonl"))


def test_desk_answers_become_labels_once(checkpoint, steps, tmp_path, capsys):
    rec, db = tmp_path / "rec", tmp_path / "desk.sqlite3"
    rc = recording_core(checkpoint, rec)
    with DeskThread(db) as desk, DeskClient(desk.url, token=ROBOT_TOKEN, retry_s=0.05) as robot:
        for e in range(3):
            for i in range(4):
                rc.step("r1", f"e{e}", i, steps[4 * e + i])
        asked = {kind: robot.raise_help(help_at("r1", f"e{e}", step))
                 for kind, e, step in (("resume", 0, 1), ("take_over", 1, 2), ("abort", 2, 3))}
        ghost = robot.raise_help(help_at("r1", "not-recorded", 0))  # a robot whose sidecar did not record
        still_open = robot.raise_help(help_at("r1", "e0", 3))
        until(lambda: robot.stats.acknowledged == 5)
        for kind, request in asked.items():
            answer(desk.url, request.request_id, kind, f"note {kind}")
        answer(desk.url, ghost.request_id, "take_over")
        rc.end("r1", "e0", "success")
        rc.end("r1", "e1", "success")
        rc.end("r1", "e2", "unknown")  # the robot was aborted: it does not know; the operator does
        rc.close()
        url = f"sqlite:///{db}"
        store = Store(url)
        paged = [r["request_id"] for r in answered_rows(store, page=2)]  # pages of 2: the same rows
        assert paged == [r["request_id"] for r in store.answered()] and len(paged) == 4
        store.close()
        capsys.readouterr()
        assert main(["label", "import", "--desk", url, "--recording", str(rec)]) == 0
        out = capsys.readouterr().out
        assert ("4 answered desk requests: 3 new labels (1 resume, 1 take_over, 1 abort: the episode "
                "failed), 0 already imported, 1 not in the recordings") in out
        assert f"request {ghost.request_id} (r1/not-recorded step 0, take_over by {OPERATOR})" in out
        assert len(label_files(rec)) == 1
        assert main(["label", "import", "--desk", url, "--recording", str(rec)]) == 0  # again: nothing new
        again = capsys.readouterr().out
        assert "0 new labels" in again and "3 already imported" in again and "nothing written" in again
        assert len(label_files(rec)) == 1
        assert still_open.state == "acknowledged"  # unanswered: not a label
        refused = [(["x.csv", "--desk", url], "label import"), (["--desk", "sqlite:///nope.db"], "--desk"),
                   (["--desk", "http://127.0.0.1:1"], "--desk"),
                   (["--desk", url, "--labeller", "x"], "--labeller")]
        for bad, field in refused:
            assert main(["label", "import", *bad, "--recording", str(rec)]) != 0
            assert f"error: {field}: expected" in capsys.readouterr().err
    labels = {(lab.episode_id, lab.first_step): lab for lab in read_recording(rec).labels}
    assert {k: (v.help, v.labeller, v.outcome) for k, v in labels.items()} == {
        ("e0", 1): (False, f"desk:{OPERATOR}", ""), ("e1", 2): (True, f"desk:{OPERATOR}", ""),
        ("e2", 3): (True, f"desk:{OPERATOR}", "failure")}
    assert main(["dataset", "from-recordings", str(rec), "--out", str(tmp_path / "ds")]) == 0
    ds = {ep.episode_id: ep for ep in read_dataset(tmp_path / "ds").episodes}
    assert [ds[f"r1/e{e}"].outcome for e in range(3)] == [0, 0, 1]  # abort: failed
    assert [[s.label for s in ds[f"r1/e{e}"].steps] for e in range(3)] == [
        [-1, 0, -1, -1], [-1, -1, 1, -1], [-1, -1, -1, 1]]


def _operator(desk_url: str, truth: dict, stop: threading.Event, answered: list) -> None:
    """Answers every open request: abort where the step needed help in an episode named `...-x`,
    take over where it needed help, resume (a false alarm) where it did not."""
    while not stop.is_set():
        for r in open_requests(desk_url):
            needed = truth[(r["robot_id"], r["episode_id"], r["step"])]
            kind = ("abort" if r["episode_id"].endswith("-x") else "take_over") if needed else "resume"
            answer(desk_url, r["request_id"], kind, "")
            answered.append((kind, f"{r['robot_id']}/{r['episode_id']}"))
        stop.wait(0.05)


def _robot(address: str, desk: DeskClient, robot: str, episodes: list, truth: dict, errors: list) -> None:
    try:
        with HelpClient(address, deadline_s=10.0) as client:
            for episode, xs in episodes:
                decisions, outcome = [], "success"
                for i, x in enumerate(xs):
                    truth[(robot, episode, i)] = bool(x[:, 2].mean() > 1.2)  # privileged: what happened
                    d = client.decide(features_request(x, robot, episode, i, task="push"))
                    decisions.append([i, d.probability, int(d.help)])
                    if not d.help:
                        continue
                    request = desk.raise_help(d, task="push", decisions=decisions)
                    got = desk.wait_for_answer(request, 120)  # stopped until a person answers
                    assert got is not None, request
                    if got.answer == "abort":
                        outcome = "unknown"  # the robot stops here; the desk knows it failed
                        break
                client.end_episode(robot, episode, outcome)
    except BaseException as e:  # reported by the test
        errors.append(e)


@pytest.mark.slow
def test_record_answer_build_train_promote(checkpoint, steps, tmp_path, capsys):
    serving = tmp_path / "serving-model"
    shutil.copytree(checkpoint, serving)
    rec, db = tmp_path / "rec", tmp_path / "desk.sqlite3"
    truth: dict = {}
    answered: list[str] = []
    stop, errors = threading.Event(), []
    fleet = {f"robot-{r}": [(f"ep{r}{e}" + ("-x" if e == 2 else ""),
                             [steps[(7 * r + 5 * e + i) % len(steps)] for i in range(5)]) for e in range(5)]
             for r in range(2)}
    with spawn_sidecar(serving, "--workers", "1", "--record", str(rec)) as sidecar, DeskThread(db) as desk, \
            DeskClient(desk.url, token=ROBOT_TOKEN, retry_s=0.05) as robots_desk:
        address = sidecar.grpc_address
        HelpClient(address, deadline_s=5.0).wait_ready(30)
        operator = threading.Thread(target=_operator, args=(desk.url, truth, stop, answered), daemon=True)
        operator.start()
        robots = [threading.Thread(target=_robot, args=(address, robots_desk, robot, eps, truth, errors))
                  for robot, eps in fleet.items()]
        for t in robots:
            t.start()
        for t in robots:
            t.join(300)
        stop.set()
        operator.join(30)
        assert not errors, errors
        stats = robots_desk.stats
        assert stats.raised == stats.acknowledged == stats.answered == len(answered) > 0
        kinds = [kind for kind, _ in answered]
        assert {"resume", "take_over"} <= set(kinds)
        # answers -> labels -> dataset
        url = f"sqlite:///{db}"
        capsys.readouterr()
        assert main(["label", "import", "--desk", url, "--recording", str(rec)]) == 0
        assert f"{len(answered)} new labels" in capsys.readouterr().out
        assert main(["dataset", "from-recordings", str(rec), "--out", str(tmp_path / "all")]) == 0
        ds = read_dataset(tmp_path / "all")
        assert len(ds.episodes) == 10
        labelled = [s.label for ep in ds.episodes for s in ep.steps if s.label != -1]
        assert len(labelled) == len(answered) and set(labelled) == {0, 1}
        aborted = sorted(episode for kind, episode in answered if kind == "abort")
        assert sorted(ep.episode_id for ep in ds.episodes if ep.outcome == 1) == aborted  # the rest succeeded
        held = [n for n, ep in enumerate(ds.episodes) if ep.episode_id.endswith("4")]  # each robot's last
        write_dataset(tmp_path / "train", ds.subset([n for n in range(len(ds.episodes)) if n not in held]))
        write_dataset(tmp_path / "held", ds.subset(held))
        # train a few epochs; promote (generous tolerance: a tiny model on a few labels) and apply
        assert main(["train", "--supervision", "strong", "--data", str(tmp_path / "train"),
                     "--out", str(tmp_path / "cand"), "--epochs", "3", "--val-fraction", "0.2"]) == 0
        capsys.readouterr()
        code = main(["promote", "--candidate", str(tmp_path / "cand"), "--baseline", str(serving),
                     "--data", str(tmp_path / "held"), "--tolerance", "0.99", "--apply", address,
                     "--install-to", str(serving)])
        out, err = capsys.readouterr()
        assert code == 0, out + err
        candidate = Scorer.from_checkpoint(tmp_path / "cand").version
        assert f"now serves {candidate}" in out
        with HelpClient(address, deadline_s=5.0) as client:
            assert client.model_info().version == candidate
    print(json.dumps({"answers": kinds, "desk": stats.__dict__}))


def test_an_outcome_label_is_checked_and_old_lines_stay_as_they_were():
    from insight_core.recordings import LabelRecord

    with pytest.raises(InsightError) as e:
        LabelRecord("r", "e", 0, 0, True, "desk:ana", 1, outcome="lost")
    assert e.value.field == "outcome"
    assert "outcome" not in json.loads(LabelRecord("r", "e", 0, 0, True, "x", 1).to_line())
    assert json.loads(LabelRecord("r", "e", 0, 0, True, "x", 1, "failure").to_line())["outcome"] == "failure"
