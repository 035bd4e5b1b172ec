"""The flywheel on the reference benchmark, end to end, in one command:

    python -m pytest tests/flywheel/test_benchmark_loop.py -s

1. a recording sidecar (the shipped default model) serves while the fleet simulator replays
   real Meta-World rollouts (`insight sim build --small`, exact top-K payloads);
2. the recorded episodes are labelled from the benchmark's privileged-state step labels
   (`insight label import`);
3. a dataset is built from the recording (`insight dataset from-recordings`);
4. a strong model is trained on part of its episodes for a few epochs (`insight train`);
5. it is promoted or refused on the held-out recorded episodes (`insight promote --apply`);
6. the sidecar serves the promoted version (or keeps the baseline), and the recording says
   which model decided each step.
Prints one JSON line per stage. Needs the `sim` extra.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("metaworld", reason="the sim extra is not installed (pip install 'insight-sidecar[sim]')")

from insight_cli.main import main  # noqa: E402
from insight_client.grpc_client import HelpClient  # noqa: E402
from insight_core.default_model import DEFAULT_CHECKPOINT  # noqa: E402
from insight_core.recordings import read_recording  # noqa: E402
from insight_core.research.datasets import merge_datasets, read_dataset, write_dataset  # noqa: E402
from insight_core.scoring import Scorer  # noqa: E402
from insight_fleet.loadgen import FleetConfig, run_fleet  # noqa: E402
from insight_fleet.process import spawn_sidecar  # noqa: E402

RATE_HZ, ROBOTS = 20.0, 2

pytestmark = pytest.mark.slow


def _intervals(labels: np.ndarray, indices: list[int]):
    """Runs of equal labels as (first_step, last_step, label)."""
    start = 0
    for i in range(1, len(labels) + 1):
        if i == len(labels) or labels[i] != labels[start]:
            yield indices[start], indices[i - 1], int(labels[start])
            start = i


def test_record_label_build_train_promote_serve(tmp_path, capsys):
    def stage(name: str, **figures) -> None:
        with capsys.disabled():
            print(json.dumps({"stage": name, **figures}))

    bench = tmp_path / "bench"
    assert main(["sim", "build", "--out", str(bench), "--small", "--quiet"]) == 0
    source = merge_datasets([read_dataset(bench / "datasets" / s) for s in ("in_distribution", "shift")])
    write_dataset(tmp_path / "source", source)
    serving = tmp_path / "serving-model"
    shutil.copytree(DEFAULT_CHECKPOINT, serving)
    rec = tmp_path / "rec"
    with spawn_sidecar(serving, "--workers", "1", "--record", str(rec)) as sidecar:  # insight serve --record
        address = sidecar.grpc_address
        # 1. record: every source episode replayed once (robot r plays episodes r, r + ROBOTS, ...)
        per_robot = [sum(len(ep.steps) for ep in source.episodes[r::ROBOTS]) for r in range(ROBOTS)]
        duration = max(per_robot) / RATE_HZ + 0.5
        report = run_fleet(FleetConfig(address, str(tmp_path / "source"), robots=ROBOTS, rate_hz=RATE_HZ,
                                       duration_s=duration, timeout_s=5.0))
        stage("record", episodes=dict(report["episodes"]), steps=report["completed_steps"],
              errors=report["error_count"], p50_ms=report["latency_ms"]["p50"])
        # 2. label from the benchmark's privileged-state labels (fleet ids: <source id>-r<robot>-c<cycle>)
        by_id = {ep.episode_id: ep for ep in source.episodes}
        rows = ["robot_id,episode_id,first_step,last_step,help,labeller"]
        recorded = read_recording(rec).episode_steps()
        for (robot, episode), _ in sorted(recorded.items()):
            src = by_id[episode.rsplit("-r", 1)[0]]
            for first, last, label in _intervals(src.labels, [s.index for s in src.steps]):
                rows.append(f"{robot},{episode},{first},{last},{label},privileged-state")
        (tmp_path / "labels.csv").write_text("\n".join(rows) + "\n")
        assert main(["label", "import", str(tmp_path / "labels.csv"), "--recording", str(rec)]) == 0
        # 3. build
        assert main(["dataset", "from-recordings", str(rec), "--out", str(tmp_path / "recorded")]) == 0
        ds = read_dataset(tmp_path / "recorded")
        assert len(ds.episodes) == sum(v for k, v in report["episodes"].items() if k.startswith("ended_"))
        assert all(ds.metadata[f"label_source.{ep.episode_id}"] == "strong" for ep in ds.episodes)
        n_train = max(1, round(0.6 * len(ds.episodes)))
        write_dataset(tmp_path / "train", ds.subset(range(n_train)))
        write_dataset(tmp_path / "held", ds.subset(range(n_train, len(ds.episodes))))
        stage("build", episodes=len(ds.episodes), steps=ds.n_steps, train_episodes=n_train,
              held_out_episodes=len(ds.episodes) - n_train)
        # 4. train a few epochs
        assert main(["train", "--supervision", "strong", "--data", str(tmp_path / "train"),
                     "--out", str(tmp_path / "candidate"), "--epochs", "5", "--val-fraction", "0.2"]) == 0
        # 5. promote or refuse (default tolerance) and apply
        baseline = Scorer.from_checkpoint(serving).version
        candidate = Scorer.from_checkpoint(tmp_path / "candidate").version
        capsys.readouterr()
        code = main(["promote", "--candidate", str(tmp_path / "candidate"), "--baseline", str(serving),
                     "--data", str(tmp_path / "held"), "--json", "--apply", address,
                     "--install-to", str(serving)])
        verdict = json.loads(capsys.readouterr().out.splitlines()[0])
        assert code == (0 if verdict["promote"] else 1)
        stage("promote", promoted=verdict["promote"], level=verdict["level"], reasons=verdict["reasons"],
              candidate={k: verdict["candidate"]["step"][k] for k in ("f1", "precision", "recall",
                                                                      "false_ask_rate")},
              baseline={k: verdict["baseline"]["step"][k] for k in ("f1", "precision", "recall",
                                                                    "false_ask_rate")})
        # 6. what the sidecar serves now
        client = HelpClient(address, deadline_s=5.0)
        served = client.model_info().version
        client.close()
        assert served == (candidate if verdict["promote"] else baseline)
        stage("serve", baseline=baseline, candidate=candidate, serving=served)
    versions = set(read_recording(rec).table["model_version"].drop_null().to_pylist())
    assert versions == {baseline}  # every recorded step names the model that decided it
