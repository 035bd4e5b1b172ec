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
every record against the contract (`insight_core.research.records`); errors are `InsightError`s naming the
field. `DatasetWriter` streams episodes to disk (row groups of `row_group_steps` steps), so
datasets larger than memory can be written; `write_dataset` writes a whole `RolloutDataset`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from insight_core.config_io import from_dict
from insight_core.contract import FeatureContract
from insight_core.errors import InsightError
from insight_core.research.dataset_writer import (
    EPISODE_SCHEMA,
    EPISODES_FILE,
    FORMAT,
    FORMAT_VERSION,
    HEADER_FILE,
    REQUIRED_COLUMNS,
    STEP_SCHEMA,
    STEPS_FILE,
    DatasetWriter,
    write_dataset,
)
from insight_core.research.records import EpisodeRecord, RolloutDataset, StepRecord, merge_datasets, summarize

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
        raise InsightError(f"{HEADER_FILE}.format_version", FORMAT_VERSION, doc.get("format_version"))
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
        (steps_t, REQUIRED_COLUMNS, STEPS_FILE),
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
            raise InsightError(f"{STEPS_FILE}[{row}].{name}", f"{int(np.prod(shape))} values {shape}", a.size)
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
                        top_k_logits=arr("top_k_logits", r, (0, 0) if n is None else (int(n), int(k))),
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
                EpisodeRecord(**{n: meta[n][e] for n in EPISODE_SCHEMA.names[:-1]}, steps=tuple(steps))
            )
        except InsightError as err:
            raise InsightError(f"{EPISODES_FILE}[{e}].{err.field}", err.expected, err.got) from None
    if row != steps_t.num_rows:
        raise InsightError(f"{STEPS_FILE}", f"{row} steps (the episodes' n_steps)", steps_t.num_rows)
    metadata = doc["metadata"]
    try:
        return RolloutDataset(contract, tuple(episodes), metadata)
    except InsightError as err:
        raise InsightError(f"dataset.{err.field}", err.expected, err.got) from None


def read_datasets(paths: list[str | Path]) -> RolloutDataset:
    """Read several datasets and merge them (one contract, unique episode ids)."""
    return merge_datasets(read_dataset(p) for p in paths)
