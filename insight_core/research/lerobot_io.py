"""LeRobotDataset v3 export and import of rollout datasets, with the real `lerobot` package.

`lerobot` (0.4.x) pins torch < 2.11, so it lives in a virtual environment of its own (see
tests/flywheel/test_lerobot.py); this module imports it lazily and needs nothing else of the
project beyond `insight_core`'s dataset code. Nothing is downloaded: datasets are written and read
under a local `root` (HF_HUB_OFFLINE=1 is set before lerobot is imported).

One LeRobot frame per step, one LeRobot episode per episode. Per-frame features (`FRAME_FEATURES`;
the README table lists them): `features` float32 (L, 4) = the step's [AU, EU, entropy, logp]
zero-padded to L = the contract's max_tokens, `features_mask` bool (L,) (True = a real token),
`n_tokens`, `step_index`, `label` (1 help / 0 no help / -1 unknown), `decode_failed`, and the
sidecar's decision where the dataset was built from recordings (`decisions.parquet`): `help`,
`probability`, `logit`, `threshold` (NaN / False where there is none), `reason`, `model_version`
(strings, "" where none). The task is LeRobot's own task of the frames (tasks.parquet); the
episode's outcome, ids, split and policy travel as columns of LeRobot's episode metadata
(meta/episodes/*.parquet, prefixed `insight_`). The feature contract and the dataset metadata are
written to meta/insight.json.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa

from insight_core.config_io import from_dict, to_dict
from insight_core.contract import FeatureContract
from insight_core.errors import InsightError
from insight_core.research.datasets import read_dataset, write_dataset
from insight_core.research.from_recordings import DECISIONS_SCHEMA, read_decisions, write_decisions
from insight_core.research.records import EpisodeRecord, RolloutDataset, StepRecord

NO_TASK = "(no task)"  # LeRobot needs a task per frame; an empty one is stored as this
EPISODE_FIELDS = ("episode_id", "robot_id", "task", "split", "outcome", "policy_id")
INSIGHT_META = "insight.json"
FLOAT_DECISIONS = ("probability", "logit", "threshold")


def frame_features(max_tokens: int) -> dict[str, dict]:
    """The LeRobot feature spec of one step (dtype, shape, names)."""
    one = (1,)
    return {
        "features": {"dtype": "float32", "shape": (max_tokens, 4), "names": ["token", "feature"]},
        "features_mask": {"dtype": "bool", "shape": (max_tokens,), "names": None},
        "n_tokens": {"dtype": "int64", "shape": one, "names": None},
        "step_index": {"dtype": "int64", "shape": one, "names": None},
        "label": {"dtype": "int64", "shape": one, "names": None},
        "decode_failed": {"dtype": "bool", "shape": one, "names": None},
        "help": {"dtype": "bool", "shape": one, "names": None},
        "probability": {"dtype": "float64", "shape": one, "names": None},
        "logit": {"dtype": "float64", "shape": one, "names": None},
        "threshold": {"dtype": "float64", "shape": one, "names": None},
        "reason": {"dtype": "string", "shape": one, "names": None},
        "model_version": {"dtype": "string", "shape": one, "names": None},
    }


def _lerobot():
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # never reach a hub
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as e:
        raise InsightError("lerobot", "the lerobot package (pip install 'insight-sidecar[lerobot]', "
                           "in a venv of its own: it pins torch < 2.11)", f"not importable: {e}") from None
    return LeRobotDataset


def export_lerobot(data: str | Path, out: str | Path, repo_id: str, fps: int = 10) -> dict:
    """Write dataset `data` as a LeRobotDataset v3 under `out`; returns counts."""
    LeRobotDataset = _lerobot()

    class _WithEpisodeColumns(LeRobotDataset):
        """Adds this project's episode fields to LeRobot's own episode metadata rows."""

        extra: dict = {}

        def _save_episode_data(self, episode_buffer: dict) -> dict:
            return {**super()._save_episode_data(episode_buffer), **self.extra}

    ds = read_dataset(data)
    decisions = read_decisions(data)
    by_step = {}
    if decisions is not None:
        for row in decisions.to_pylist():
            by_step[(row["episode_id"], row["index"])] = row
    L = ds.contract.max_tokens
    out = Path(out)
    if out.exists():
        raise InsightError("--out", "a folder that does not exist yet (LeRobot creates it)", str(out))
    lr = _WithEpisodeColumns.create(repo_id, fps, frame_features(L), root=out, use_videos=False)
    for ep in ds.episodes:
        lr.extra = {f"insight_{k}": getattr(ep, k) for k in EPISODE_FIELDS}
        lr.extra["insight_label_source"] = ds.metadata.get(f"label_source.{ep.episode_id}", "")
        for s in ep.steps:
            padded = np.zeros((L, 4), dtype=np.float32)  # (L, 4)
            padded[:s.n_tokens] = s.features
            d = by_step.get((ep.episode_id, s.index), {})
            lr.add_frame({
                "task": ep.task or NO_TASK,
                "features": padded,
                "features_mask": np.arange(L) < s.n_tokens,
                "n_tokens": np.array([s.n_tokens], dtype=np.int64),
                "step_index": np.array([s.index], dtype=np.int64),
                "label": np.array([s.label], dtype=np.int64),
                "decode_failed": np.array([s.decode_failed]),
                "help": np.array([bool(d.get("help", False))]),
                **{k: np.array([d.get(k, np.nan)], dtype=np.float64) for k in FLOAT_DECISIONS},
                "reason": d.get("reason", ""),
                "model_version": d.get("model_version", ""),
            })
        lr.save_episode()
    lr.finalize()
    meta = {"contract": to_dict(ds.contract), "metadata": ds.metadata, "decisions": decisions is not None,
            "source": str(Path(data).resolve())}
    (out / "meta" / INSIGHT_META).write_text(json.dumps(meta, indent=2) + "\n")
    return {"episodes": len(ds.episodes), "frames": ds.n_steps, "max_tokens": L}


def import_lerobot(root: str | Path, out: str | Path, *, overwrite: bool = False) -> dict:
    """Read a LeRobotDataset written by `export_lerobot` back into a rollout dataset at `out`."""
    LeRobotDataset = _lerobot()
    root = Path(root)
    meta_path = root / "meta" / INSIGHT_META
    if not meta_path.is_file():
        raise InsightError("dir", f"a LeRobotDataset written by export-lerobot (with meta/{INSIGHT_META})",
                           str(root))
    meta = json.loads(meta_path.read_text())
    contract = from_dict(FeatureContract, meta["contract"], "contract")
    lr = LeRobotDataset(root.name, root=root)
    frames = lr.hf_dataset.with_format(None)
    tasks = {int(i): t for t, i in zip(lr.meta.tasks.index, lr.meta.tasks["task_index"], strict=True)}
    cols = {name: frames[name] for name in ("episode_index", "task_index", *frame_features(1))}
    episodes, decisions = [], []
    for e in lr.meta.episodes:
        ep_rows = [i for i, v in enumerate(cols["episode_index"]) if v == e["episode_index"]]
        steps = []
        for i in ep_rows:
            n = int(_scalar(cols["n_tokens"][i]))
            x = np.asarray(cols["features"][i], dtype=np.float32)[:n]  # (T, 4)
            index = int(_scalar(cols["step_index"][i]))
            steps.append(StepRecord(index, x, int(_scalar(cols["label"][i])),
                                    bool(_scalar(cols["decode_failed"][i]))))
            if meta["decisions"]:
                decisions.append({"episode_id": e["insight_episode_id"], "index": index,
                                  "help": bool(_scalar(cols["help"][i])),
                                  **{k: float(_scalar(cols[k][i])) for k in FLOAT_DECISIONS},
                                  "reason": _scalar(cols["reason"][i]),
                                  "model_version": _scalar(cols["model_version"][i])})
        task = tasks[int(_scalar(cols["task_index"][ep_rows[0]]))] if ep_rows else ""
        if task != e["insight_task"] and not (task == NO_TASK and e["insight_task"] == ""):
            raise InsightError(f"episodes[{e['episode_index']}].task", repr(e["insight_task"]), repr(task))
        episodes.append(EpisodeRecord(e["insight_episode_id"], e["insight_robot_id"], e["insight_task"],
                                      e["insight_split"], int(e["insight_outcome"]), e["insight_policy_id"],
                                      tuple(steps)))
    ds = RolloutDataset(contract, tuple(episodes), dict(meta["metadata"]))
    write_dataset(out, ds, overwrite=overwrite)
    if meta["decisions"]:
        write_decisions(out, pa.Table.from_pylist(decisions, DECISIONS_SCHEMA))
    return {"episodes": len(episodes), "frames": ds.n_steps}


def _scalar(v):
    """A (1,)-shaped feature value as a plain scalar (LeRobot stores shape-(1,) features as lists)."""
    return v[0] if isinstance(v, list | tuple | np.ndarray) else v
