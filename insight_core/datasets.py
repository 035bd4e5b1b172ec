"""Rollout datasets on disk: a folder of Apache Parquet tables plus a JSON header (no pickle).

Layout of a dataset folder `DS/` (format "insight-rollouts", version 1):

- `dataset.json`: `{"format": "insight-rollouts", "format_version": 1, "contract": {...feature
  contract...}, "metadata": {str: str}, "n_episodes": int, "n_steps": int}`. Written last, so a
  folder without it is an unfinished write and is refused.
- `episodes.parquet`, one row per episode: `episode_id` string (unique), `robot_id` string,
  `task` string, `split` string (setting tag), `outcome` int8 (1 failure, 0 success, -1 unknown),
  `policy_id` string, `n_steps` int32.
- `steps.parquet`, one row per step, grouped by episode in episode order, written in row groups:
  `episode_id` string, `index` int32, `label` int8 (1 help, 0 no help, -1 unknown),
  `decode_failed` bool, `n_tokens` int32 (T), `features` list<float32> (T*4 values, row-major
  `[T, 4]`, trimmed), and the optional raw payload of ALL generated tokens (null when absent):
  `n_raw_tokens` int32 (T_raw), `top_k` int32 (K), `top_k_logits` list<float32> (T_raw*K,
  row-major, descending per token), `log_normalizer`, `entropy`, `chosen_logit` list<float32>
  (T_raw each).

`read_dataset` checks the header, both schemas (names and types), every count and length, and
every record against the contract (`insight_core.records`); errors are `InsightError`s naming the
field. `DatasetWriter` streams episodes to disk (row groups of `row_group_steps` steps), so
datasets larger than memory can be written; `write_dataset` writes a whole `RolloutDataset`.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import TracebackType

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from insight_core.config_io import from_dict, to_dict
from insight_core.contract import FeatureContract
from insight_core.errors import InsightError
from insight_core.records import (
    EpisodeRecord,
    RolloutDataset,
    StepRecord,
    check_episode,
    merge_datasets,
    summarize,
)

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "DatasetWriter",
    "EpisodeRecord",
    "RolloutDataset",
    "StepRecord",
    "merge_datasets",
    "read_dataset",
    "read_datasets",
    "summarize",
    "write_dataset",
]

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
_REQUIRED = ("episode_id", "index", "label", "decode_failed", "n_tokens", "features")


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
            raise InsightError(
                "episode_id", "unique episode ids", f"duplicate {episode.episode_id!r}"
            )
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


def _read_header(folder: Path) -> dict:
    header_path = folder / HEADER_FILE
    if not header_path.is_file():
        raise InsightError(
            "dataset",
            f"a folder holding {HEADER_FILE}, {EPISODES_FILE} and {STEPS_FILE}",
            str(folder),
        )
    try:
        doc = json.loads(header_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InsightError(HEADER_FILE, "valid JSON", str(e)) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InsightError(
            f"{HEADER_FILE}.format",
            repr(FORMAT),
            doc.get("format") if isinstance(doc, dict) else type(doc).__name__,
        )
    if doc.get("format_version") != FORMAT_VERSION:
        raise InsightError(
            f"{HEADER_FILE}.format_version", FORMAT_VERSION, doc.get("format_version")
        )
    known = {"format", "format_version", "contract", "metadata", "n_episodes", "n_steps"}
    if set(doc) != known:
        raise InsightError(HEADER_FILE, f"exactly the keys {sorted(known)}", sorted(doc))
    return doc


def _read_table(path: Path, schema: pa.Schema) -> pa.Table:
    if not path.is_file():
        raise InsightError(path.name, "a Parquet file beside dataset.json", "missing")
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as e:
        raise InsightError(path.name, "a valid Parquet file", str(e)) from None
    if table.schema.names != schema.names:
        raise InsightError(f"{path.name}.columns", schema.names, table.schema.names)
    for f in schema:
        got = table.schema.field(f.name).type
        if got != f.type:
            raise InsightError(f"{path.name}.{f.name}", str(f.type), str(got))
    return table


def _list_column(table: pa.Table, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A list<float32> column as (values, offsets (N+1,), valid (N,) bool)."""
    col = table.column(name).combine_chunks()
    valid = ~col.is_null().to_numpy(zero_copy_only=False)
    offsets = col.offsets.to_numpy()
    values = col.values.to_numpy()
    return values, offsets, valid


def read_dataset(path: str | Path) -> RolloutDataset:
    """Load and fully validate the dataset folder `path`."""
    folder = Path(path)
    doc = _read_header(folder)
    contract = from_dict(FeatureContract, doc["contract"], f"{HEADER_FILE}.contract")
    episodes_t = _read_table(folder / EPISODES_FILE, EPISODE_SCHEMA)
    steps_t = _read_table(folder / STEPS_FILE, STEP_SCHEMA)
    for table, names, file in (
        (episodes_t, EPISODE_SCHEMA.names, EPISODES_FILE),
        (steps_t, _REQUIRED, STEPS_FILE),
    ):
        for name in names:
            if table.column(name).null_count:
                raise InsightError(
                    f"{file}.{name}", "no null values", f"{table.column(name).null_count} nulls"
                )
    if (doc["n_episodes"], doc["n_steps"]) != (episodes_t.num_rows, steps_t.num_rows):
        raise InsightError(
            f"{HEADER_FILE}.n_episodes/n_steps",
            (episodes_t.num_rows, steps_t.num_rows),
            (doc["n_episodes"], doc["n_steps"]),
        )
    cols = {
        n: steps_t.column(n).to_numpy(zero_copy_only=False)
        for n in ("episode_id", "index", "label", "decode_failed", "n_tokens")
    }
    raw_n = steps_t.column("n_raw_tokens").to_pylist()  # int or None per step
    raw_k = steps_t.column("top_k").to_pylist()
    lists = {
        n: _list_column(steps_t, n)
        for n in ("features", "top_k_logits", "log_normalizer", "entropy", "chosen_logit")
    }

    def arr(name: str, row: int, shape: tuple[int, ...]) -> np.ndarray | None:
        values, offsets, valid = lists[name]
        if not valid[row]:
            return None
        a = values[offsets[row] : offsets[row + 1]]
        if a.size != int(np.prod(shape)):
            raise InsightError(
                f"{STEPS_FILE}[{row}].{name}", f"{int(np.prod(shape))} values {shape}", a.size
            )
        return a.reshape(shape)

    episodes: list[EpisodeRecord] = []
    row = 0
    n_steps = episodes_t.column("n_steps").to_numpy()
    meta = {n: episodes_t.column(n).to_pylist() for n in EPISODE_SCHEMA.names[:-1]}
    for e in range(episodes_t.num_rows):
        ep_id = meta["episode_id"][e]
        steps: list[StepRecord] = []
        for r in range(row, row + int(n_steps[e])):
            if r >= steps_t.num_rows or cols["episode_id"][r] != ep_id:
                raise InsightError(
                    f"{STEPS_FILE}[{r}].episode_id",
                    f"{ep_id!r} (episode {e} has {n_steps[e]} steps, stored contiguously)",
                    cols["episode_id"][r] if r < steps_t.num_rows else "end of file",
                )
            n, k, has_raw = raw_n[r], raw_k[r], bool(lists["top_k_logits"][2][r])
            if (n is None, k is None) != (not has_raw, not has_raw):
                raise InsightError(
                    f"{STEPS_FILE}[{r}].n_raw_tokens/top_k",
                    "set exactly when top_k_logits is",
                    (n, k),
                )
            shape_raw = (0,) if n is None else (int(n),)
            try:
                steps.append(
                    StepRecord(
                        index=int(cols["index"][r]),
                        label=int(cols["label"][r]),
                        decode_failed=bool(cols["decode_failed"][r]),
                        features=arr("features", r, (int(cols["n_tokens"][r]), 4)),
                        top_k_logits=arr(
                            "top_k_logits", r, (0, 0) if n is None else (int(n), int(k))
                        ),
                        log_normalizer=arr("log_normalizer", r, shape_raw),
                        entropy=arr("entropy", r, shape_raw),
                        chosen_logit=arr("chosen_logit", r, shape_raw),
                    )
                )
            except InsightError as err:
                raise InsightError(
                    f"{STEPS_FILE}[{r}] (episode {ep_id!r}).{err.field}", err.expected, err.got
                ) from None
        row += int(n_steps[e])
        try:
            episodes.append(
                EpisodeRecord(
                    **{n: meta[n][e] for n in EPISODE_SCHEMA.names[:-1]}, steps=tuple(steps)
                )
            )
        except InsightError as err:
            raise InsightError(f"{EPISODES_FILE}[{e}].{err.field}", err.expected, err.got) from None
    if row != steps_t.num_rows:
        raise InsightError(
            f"{STEPS_FILE}", f"{row} steps (the episodes' n_steps)", steps_t.num_rows
        )
    metadata = doc["metadata"]
    try:
        return RolloutDataset(contract, tuple(episodes), metadata)
    except InsightError as err:
        raise InsightError(f"dataset.{err.field}", err.expected, err.got) from None


def read_datasets(paths: list[str | Path]) -> RolloutDataset:
    """Read several datasets and merge them (one contract, unique episode ids)."""
    return merge_datasets(read_dataset(p) for p in paths)
