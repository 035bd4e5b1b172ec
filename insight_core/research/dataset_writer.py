"""`DatasetWriter`: stream episodes into a new dataset folder (format in `insight_core.research.datasets`)."""

from __future__ import annotations

import json
from pathlib import Path
from types import TracebackType

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from insight_core.config_io import to_dict
from insight_core.contract import FeatureContract
from insight_core.errors import InsightError
from insight_core.research.records import EpisodeRecord, RolloutDataset, check_episode

FORMAT = "insight-rollouts"
FORMAT_VERSION = 1
HEADER_FILE = "dataset.json"
EPISODES_FILE = "episodes.parquet"
STEPS_FILE = "steps.parquet"
_F32 = pa.list_(pa.float32())
EPISODE_SCHEMA = pa.schema(
    [
        ("episode_id", pa.string()),
        ("robot_id", pa.string()),
        ("task", pa.string()),
        ("split", pa.string()),
        ("outcome", pa.int8()),
        ("policy_id", pa.string()),
        ("n_steps", pa.int32()),
    ]
)
STEP_SCHEMA = pa.schema(
    [
        ("episode_id", pa.string()),
        ("index", pa.int32()),
        ("label", pa.int8()),
        ("decode_failed", pa.bool_()),
        ("n_tokens", pa.int32()),
        ("features", _F32),
        ("n_raw_tokens", pa.int32()),
        ("top_k", pa.int32()),
        ("top_k_logits", _F32),
        ("log_normalizer", _F32),
        ("entropy", _F32),
        ("chosen_logit", _F32),
    ]
)
REQUIRED_COLUMNS = ("episode_id", "index", "label", "decode_failed", "n_tokens", "features")


def _flat(a: np.ndarray | None) -> list[float] | None:
    return None if a is None else a.reshape(-1)


class DatasetWriter:
    """Context manager streaming episodes into a new dataset folder.

    `with DatasetWriter(path, contract, metadata) as w: w.write(episode)`; the header is written on
    a clean exit only. Episodes are checked against the contract as they arrive.
    """

    def __init__(
        self,
        path: str | Path,
        contract: FeatureContract,
        metadata: dict[str, str] | None = None,
        *,
        overwrite: bool = False,
        row_group_steps: int = 4096,
    ):
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise InsightError("path", "a folder for the dataset", f"an existing file {self.path}")
        if self.path.is_dir() and any(self.path.iterdir()) and not overwrite:
            raise InsightError("path", "a new or empty folder (or overwrite=True)", str(self.path))
        # Validates the metadata's types through the dataset's own checks.
        RolloutDataset(contract, (), dict(metadata or {}))
        self.contract = contract
        self.metadata = dict(metadata or {})
        self.row_group_steps = row_group_steps
        self._rows: dict[str, list] = {name: [] for name in STEP_SCHEMA.names}
        self._episodes: dict[str, list] = {name: [] for name in EPISODE_SCHEMA.names}
        self._ids: set[str] = set()
        self._n_steps = 0
        self._writer: pq.ParquetWriter | None = None

    def __enter__(self) -> DatasetWriter:
        self.path.mkdir(parents=True, exist_ok=True)
        (self.path / HEADER_FILE).unlink(missing_ok=True)
        self._writer = pq.ParquetWriter(self.path / STEPS_FILE, STEP_SCHEMA)
        return self

    def write(self, episode: EpisodeRecord) -> None:
        if self._writer is None:
            raise InsightError("DatasetWriter", "use inside a `with` block", "a closed writer")
        if not isinstance(episode, EpisodeRecord):
            raise InsightError("episode", "an EpisodeRecord", type(episode).__name__)
        if episode.episode_id in self._ids:
            raise InsightError("episode_id", "unique episode ids", f"duplicate {episode.episode_id!r}")
        check_episode(episode, self.contract)
        self._ids.add(episode.episode_id)
        for name in EPISODE_SCHEMA.names[:-1]:
            self._episodes[name].append(getattr(episode, name))
        self._episodes["n_steps"].append(len(episode.steps))
        rows = self._rows
        for s in episode.steps:
            raw = s.top_k_logits
            rows["episode_id"].append(episode.episode_id)
            rows["index"].append(s.index)
            rows["label"].append(s.label)
            rows["decode_failed"].append(s.decode_failed)
            rows["n_tokens"].append(s.n_tokens)
            rows["features"].append(s.features.reshape(-1))
            rows["n_raw_tokens"].append(None if raw is None else raw.shape[0])
            rows["top_k"].append(None if raw is None else raw.shape[1])
            rows["top_k_logits"].append(_flat(raw))
            for name in ("log_normalizer", "entropy", "chosen_logit"):
                rows[name].append(_flat(getattr(s, name)))
        self._n_steps += len(episode.steps)
        if len(rows["index"]) >= self.row_group_steps:
            self._flush()

    def _flush(self) -> None:
        if self._rows["index"]:
            self._writer.write_table(pa.table(self._rows, schema=STEP_SCHEMA))
            self._rows = {name: [] for name in STEP_SCHEMA.names}

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self._flush()
        self._writer.close()
        self._writer = None
        if exc_type is not None:
            return
        pq.write_table(pa.table(self._episodes, schema=EPISODE_SCHEMA), self.path / EPISODES_FILE)
        header = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "contract": to_dict(self.contract),
            "metadata": self.metadata,
            "n_episodes": len(self._ids),
            "n_steps": self._n_steps,
        }
        (self.path / HEADER_FILE).write_text(json.dumps(header, indent=2) + "\n")


def write_dataset(path: str | Path, dataset: RolloutDataset, *, overwrite: bool = False) -> Path:
    """Write `dataset` to the folder `path` (see the module docstring); returns the folder."""
    with DatasetWriter(path, dataset.contract, dataset.metadata, overwrite=overwrite) as w:
        for ep in dataset.episodes:
            w.write(ep)
    return Path(path)
