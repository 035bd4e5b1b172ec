"""LeRobotDataset v3 round trip with the REAL lerobot package in a venv of its own.

lerobot 0.4.x pins torch < 2.11 (the project runs 2.13), so the export and import run as
`insight dataset export-lerobot / import-lerobot` under a cached venv
(~/.cache/insight-tests/lerobot-venv, or $INSIGHT_LEROBOT_VENV) that holds lerobot==0.4.4 plus
scipy and matplotlib (the `train` extra's remaining modules; insight_core comes from this checkout
via PYTHONPATH). HF_HUB_OFFLINE=1: nothing is downloaded from a hub. Skipped, with the reason,
only where the venv cannot be built from the package index.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import venv
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from insight_cli.main import main
from insight_core.research.datasets import read_dataset
from insight_core.research.from_recordings import read_decisions

from .conftest import recording_core

ROOT = Path(__file__).resolve().parents[2]
LEROBOT = "lerobot==0.4.4"
LEROBOT_TORCH = "torch<2.11"  # lerobot 0.4.x's pin
TORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"  # the README's PyTorch index


def _lerobot_venv() -> Path:
    default = Path.home() / ".cache" / "insight-tests" / "lerobot-venv"
    root = Path(os.environ.get("INSIGHT_LEROBOT_VENV", default))
    py = root / "bin" / "python"
    probe = [str(py), "-c", "import lerobot.datasets.lerobot_dataset, scipy, matplotlib"]
    if py.exists() and subprocess.run(probe, capture_output=True).returncode == 0:
        return py
    venv.create(root, with_pip=True, clear=True)
    pip = [str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
    # PyTorch's CPU build first, as the README installs it (lerobot's own pin, torch < 2.11):
    # from the public index lerobot would pull a CUDA build of several GB.
    for args in ([LEROBOT_TORCH, "--index-url", TORCH_CPU_INDEX], [LEROBOT, "scipy", "matplotlib"]):
        done = subprocess.run([*pip, *args], capture_output=True, text=True, timeout=1800)
        if done.returncode != 0:
            pytest.skip(f"could not install {args[0]} from the package index: {done.stderr[-500:]}")
    return py


def _in_venv(py: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
    return subprocess.run([str(py), *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.slow
@pytest.mark.heavy
def test_lerobot_round_trip_is_lossless(checkpoint, tmp_path, steps, capsys):
    py = _lerobot_venv()
    rc = recording_core(checkpoint, tmp_path / "rec")
    for e in range(4):
        rc.episode("r1", f"e{e}", steps[e:e + 3 + e], "failure" if e % 2 else "success")
    rc.core.label_steps("r1", "e1", 0, 2, True, "op")
    rc.recorder.close()
    rc.core.close()
    ds_dir, lr_dir, back_dir = tmp_path / "ds", tmp_path / "lerobot", tmp_path / "back"
    assert main(["dataset", "from-recordings", str(tmp_path / "rec"), "--out", str(ds_dir)]) == 0
    version = _in_venv(py, "-c", "import lerobot, torch; print(lerobot.__version__, torch.__version__)")
    cli = ("-m", "insight_cli.main", "dataset")
    exp = _in_venv(py, *cli, "export-lerobot", str(ds_dir), "--out", str(lr_dir), "--repo-id", "local/rec")
    assert exp.returncode == 0, exp.stderr[-3000:]
    imp = _in_venv(py, *cli, "import-lerobot", str(lr_dir), "--out", str(back_dir))
    assert imp.returncode == 0, imp.stderr[-3000:]

    a, b = read_dataset(ds_dir), read_dataset(back_dir)
    assert (a.contract, a.metadata) == (b.contract, b.metadata)
    assert len(a.episodes) == len(b.episodes) == 4
    for x, y in zip(a.episodes, b.episodes, strict=True):
        fields = ("episode_id", "robot_id", "task", "split", "outcome", "policy_id")
        assert [getattr(x, f) for f in fields] == [getattr(y, f) for f in fields]
        for s, t in zip(x.steps, y.steps, strict=True):
            assert (s.index, s.label, s.decode_failed) == (t.index, t.label, t.decode_failed)
            assert s.features.dtype == t.features.dtype and np.array_equal(s.features, t.features)
    assert read_decisions(ds_dir).equals(read_decisions(back_dir))
    # what LeRobot itself wrote: v3 layout, one frame per step, the declared features
    info = json.loads((lr_dir / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"]) == (4, a.n_steps)
    feats = info["features"]
    assert (feats["features"]["shape"], feats["features"]["dtype"]) == ([a.contract.max_tokens, 4], "float32")
    assert feats["features_mask"]["shape"] == [a.contract.max_tokens] and feats["reason"]["dtype"] == "string"
    episodes = pq.read_table(next((lr_dir / "meta" / "episodes").rglob("*.parquet"))).to_pylist()
    assert [e["insight_outcome"] for e in episodes] == [ep.outcome for ep in a.episodes]
    assert [e["length"] for e in episodes] == [len(ep.steps) for ep in a.episodes]
    tasks = pq.read_table(lr_dir / "meta" / "tasks.parquet").to_pydict()
    assert (tasks["__index_level_0__"], tasks["task_index"]) == (["pick"], [0])  # LeRobot task table
    print(json.dumps({"lerobot_round_trip": {"lerobot_torch": version.stdout.split(), "episodes": 4,
                                             "frames": info["total_frames"],
                                             "features": {k: [v["dtype"], v["shape"]]
                                                          for k, v in feats.items()}}}),
          file=sys.stderr)
