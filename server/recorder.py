"""`Recorder`: every scored step and every episode end appended to segment files, off the request path.

The scoring core calls `record_step` after a step is scored and `record_end` at EndEpisode. Both
only append references (the step, its features, its result) to a bounded deque: no lock, no
thread wake-up per step, no copy. One writer thread wakes every `flush_s` (1 s), or as soon as
`batch_rows` rows or an end row are waiting, builds Arrow record batches column by column (the
features of all rows in one concatenation) and appends them to this worker's open segment
(layout and schema: `insight_core.recordings`). Fewer, larger flushes keep the writer's Python
work (which holds the GIL) from landing on most requests. When the deque is full or the disk is
(nearly) full, rows are dropped and counted in `insight_recorder_dropped_total{reason}`: scoring
never blocks and never fails because of recording.

Durability: a batch is written with unbuffered `write` calls, so once written it survives
`kill -9` of the process (the kernel holds it). `record_end` wakes the writer and waits (up to
`end_wait_s`) until the end row is written, so an episode whose EndEpisode was answered is on
disk with all its steps (one FIFO deque, one writer); what `kill -9` can lose is the steps of
episodes still running, scored in the last `flush_s`. Segments are closed (end-of-stream
marker, fsync, renamed from `.arrows.open` to `.arrows`) every `segment_s` seconds or
`segment_bytes` bytes; past `max_bytes` on disk the oldest closed segments are deleted
(`insight_recorder_rotated_segments_total`).

File names unique across a fleet: this recorder's segments are
`segments/w<worker>-<instance>-<start_ns>-<seq>.arrows[.open]` and its labels file
`labels/w<worker>-<instance>.jsonl`, where `<worker>` is the `worker_id` the server gives (the
worker index, "0" for a single process) and `<instance>` is `<host>.<random>`
(`insight_core.recordings.new_instance`: the host name's first label and 48 random bits drawn when
this Recorder starts). Two replicas, or two workers, or one worker before and after a restart,
never write the same name, whether they share one folder or their folders are copied into one;
the rows' `worker` column and the schema metadata (`worker`, `instance`) say who wrote them.

Strong labels (`label_steps`, the LabelSteps RPC) are appended to this recorder's labels file
after the checks that need nothing else: ids as a step's (1-128 characters of [A-Za-z0-9_.:-]),
step indices in 0..2**31-1 with first_step <= last_step, a labeller. Whether the label covers
recorded steps of a recorded episode is not checked here: with a stateless sidecar the episode's
steps may have been recorded by another worker or another replica. The join checks it
(`insight dataset from-recordings`, `insight label import`), reporting a label for an unknown
episode or for steps outside the recorded ones instead of using it. Segments are never rewritten.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import operator
import os
import shutil
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from prometheus_client import CollectorRegistry, Counter, Gauge

from insight_core.contract import FeatureContract
from insight_core.errors import InsightError
from insight_core.recordings import (
    CLOSED_SUFFIX,
    LABELS,
    OPEN_SUFFIX,
    OUTCOMES,
    SCHEMA,
    SEGMENTS,
    STEP_INDEX_MAX,
    LabelRecord,
    contract_metadata,
    new_instance,
    segment_files,
    segment_name,
    source_name,
)
from insight_server.payload import check_id

log = logging.getLogger(__name__)
DROP_REASONS = ("queue_full", "disk_full", "write_error")
_FEATURES_AT = SCHEMA.get_field_index("features")
_FEATURES = SCHEMA.field(_FEATURES_AT)
_SCALARS = [f for f in SCHEMA if f.name != "features"]  # the other columns, in SCHEMA order
# A step row's scalar columns, in SCHEMA order: kind, time_ns, worker, then these of the StepInput,
# n_tokens, these of the StepResult, digest, and outcome and scored_steps (null).
_step_fields = operator.attrgetter("robot_id", "episode_id", "step_index", "task", "form", "decode_failed")
_result_fields = operator.attrgetter("help", "probability", "logit", "reason", "threshold",
                                     "threshold_applies_to", "model_version", "approximate", "server_seconds")
_END_NULLS = (None,) * 15  # an end row's step_index .. digest (features apart)
_NO_FEATURES = np.zeros(0, np.float32)


class Recorder:
    """Append-only recording of one worker into `directory` (see the module docstring).

    `worker_id` (letters and digits) is the server's worker index; `instance` (drawn here) makes
    this recorder's file names unique across workers, replicas and restarts."""

    def __init__(self, directory: str | Path, max_bytes: int, registry: Any = None, worker_id: str = "0", *,
                 segment_bytes: int | None = None, segment_s: float = 30.0, flush_s: float = 1.0,
                 queue_size: int = 4096, batch_rows: int = 512, end_wait_s: float = 1.0,
                 min_free_bytes: int = 64 * 1024 * 1024):
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 1:
            raise InsightError("record_max_bytes", "an integer >= 1 (bytes)", repr(max_bytes))
        if not isinstance(worker_id, str) or not worker_id.isalnum():
            raise InsightError("worker_id", "letters and digits only", repr(worker_id))
        self.directory = Path(directory)
        self.max_bytes = max_bytes
        self.worker_id = worker_id
        self.instance = new_instance()
        self.source = source_name(worker_id, self.instance)  # file-name prefix and `worker` column
        self.segment_bytes = segment_bytes or min(64 << 20, max(64 << 10, max_bytes // 8))
        self.segment_s, self.flush_s, self.batch_rows = segment_s, flush_s, batch_rows
        self.end_wait_s, self.min_free_bytes = end_wait_s, min_free_bytes
        try:
            (self.directory / SEGMENTS).mkdir(parents=True, exist_ok=True)
            (self.directory / LABELS).mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise InsightError("record", "a writable folder", f"{self.directory}: {e}") from None
        reg = getattr(registry, "registry", registry) or CollectorRegistry()
        self.recorded = Counter("insight_recorded_steps", "Steps written to the recording", registry=reg)
        self.bytes = Gauge("insight_recorder_bytes", "Bytes of the recording folder's segments on disk",
                           registry=reg)
        self.dropped = Counter("insight_recorder_dropped", "Rows not recorded, by reason", ["reason"],
                               registry=reg)
        self.rotated = Counter("insight_recorder_rotated_segments",
                               "Oldest closed segments deleted to stay under --record-max-bytes",
                               registry=reg)
        self._drop = {reason: self.dropped.labels(reason) for reason in DROP_REASONS}
        self.queue_size = queue_size
        # Pending rows, oldest first: ("step", time_ns, step, features, result, digest, contract) or
        # ("end", time_ns, robot_id, episode_id, outcome, scored_steps, written). deque.append and
        # popleft are atomic, so the request side takes no lock; the writer alone pops.
        self._pending: collections.deque[tuple] = collections.deque()
        self._wake = threading.Event()  # set for an end row, batch_rows pending rows, or close
        self._wake_rows = batch_rows if flush_s > 0 else 1
        self._stopping = False
        self._labels_lock = threading.Lock()
        self._labels_path = self.directory / LABELS / f"{self.source}.jsonl"
        self._seq = 0
        self._sink: pa.OSFile | None = None
        self._writer: pa.ipc.RecordBatchStreamWriter | None = None
        self._path: Path | None = None
        self._contract: FeatureContract | None = None
        self._opened = 0.0
        self._closed_bytes = sum(self._sizes().values())
        self.bytes.set(self._closed_bytes)
        self._thread = threading.Thread(target=self._run, name=f"insight-recorder-{worker_id}", daemon=True)
        self._thread.start()

    # ---- request side: never blocks on I/O ----

    def record_step(self, step: Any, features: np.ndarray, result: Any, contract: FeatureContract,
                    digest: bytes) -> None:
        """Queue one scored step (`step` a StepInput, `result` its StepResult, `features` [T, 4],
        `digest` the payload's identity). Only references are kept: the writer converts them."""
        pending = self._pending
        if len(pending) >= self.queue_size:
            self._drop["queue_full"].inc()
            return
        if step.step_index > STEP_INDEX_MAX:  # the int32 column cannot hold it (the wire's is uint32)
            self._drop["write_error"].inc()
            return
        pending.append(("step", time.time_ns(), step, features, result, digest, contract))
        if len(pending) >= self._wake_rows and not self._wake.is_set():
            self._wake.set()

    def record_end(self, robot_id: str, episode_id: str, outcome: str, scored_steps: int) -> bool:
        """Queue an episode end (`scored_steps`: the steps its episode state counts, so a reader
        can tell an episode with lost steps), wake the writer and wait at most end_wait_s until it
        is written; True if it was."""
        if outcome not in OUTCOMES:
            raise InsightError("outcome", f"one of {list(OUTCOMES)}", outcome)
        if len(self._pending) >= self.queue_size:
            self._drop["queue_full"].inc()
            return False
        written = threading.Event()
        self._pending.append(("end", time.time_ns(), robot_id, episode_id, outcome, scored_steps, written))
        self._wake.set()
        return written.wait(self.end_wait_s)

    def label_steps(self, robot_id: str, episode_id: str, first_step: int, last_step: int, help_: bool,
                    labeller: str) -> LabelRecord:
        """Append a strong label for steps first_step..last_step of an episode, after the checks
        that need no recorded step (module docstring): the join checks it against the recording."""
        for name, value in (("robot_id", robot_id), ("episode_id", episode_id)):
            if not isinstance(value, str):
                raise InsightError(name, "a string", repr(value))
            check_id(value, name)
        label = LabelRecord(robot_id, episode_id, first_step, last_step, help_, labeller, time.time_ns())
        with self._labels_lock, self._labels_path.open("a") as fh:
            fh.write(label.to_line())
        return label

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is pending, close the segment, stop the writer (idempotent)."""
        if self._thread.is_alive():
            self._stopping = True
            self._wake.set()
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("recorder writer still busy at close; stopping without the rest")

    # ---- writer thread ----

    def _run(self) -> None:
        idle_s = self.flush_s if self.flush_s > 0 else min(self.segment_s, 1.0)
        while True:
            self._wake.wait(idle_s)
            self._wake.clear()  # before draining: a row appended after this wakes the next round
            stop = self._stopping
            self._write_pending()
            if self._writer is not None and (stop or self._sink.tell() >= self.segment_bytes
                                             or time.monotonic() - self._opened >= self.segment_s):
                self._close_segment()
            if stop:
                return

    def _write_pending(self) -> None:
        """Everything pending now, in order, as record batches of at most batch_rows rows; a new
        feature contract closes the segment first (a segment has one contract)."""
        pending, chunk = self._pending, []
        for _ in range(len(pending)):
            item = pending.popleft()
            contract = item[6] if item[0] == "step" else None
            if contract is not None and contract != self._contract:
                self._flush(chunk)
                self._close_segment()
                self._contract = contract
            chunk.append(item)
            if len(chunk) >= self.batch_rows:
                self._flush(chunk)
        self._flush(chunk)

    def _flush(self, items: list[tuple]) -> None:
        if not items:
            return
        n_steps = sum(it[0] == "step" for it in items)
        try:
            if shutil.disk_usage(self.directory).free < self.min_free_bytes:
                self._drop["disk_full"].inc(n_steps)
            else:
                self._write(items)
                self.recorded.inc(n_steps)
        except OSError as e:
            reason = "disk_full" if getattr(e, "errno", None) == 28 else "write_error"
            self._drop[reason].inc(n_steps)
            log.warning("recording dropped", extra={"reason": reason, "rows": len(items), "error": str(e)})
            self._abandon_segment()
        except (pa.ArrowException, ValueError, TypeError, OverflowError) as e:  # a row Arrow refused:
            self._drop["write_error"].inc(n_steps)  # the writer thread goes on
            log.warning("recording dropped", extra={"reason": "write_error", "rows": len(items),
                                                    "error": str(e)[:200]})
        finally:
            for it in items:
                if it[0] == "end":
                    it[6].set()
            items.clear()

    def _write(self, items: list[tuple]) -> None:
        if self._writer is None:
            self._open_segment()
        self._writer.write_batch(_batch(items, self.source))
        self.bytes.set(self._closed_bytes + self._sink.tell())

    def _open_segment(self) -> None:
        if self._contract is None:
            raise OSError("no feature contract yet (an end row before any step)")
        self._seq += 1
        self._opened = time.monotonic()
        name = segment_name(self.worker_id, self.instance, time.time_ns(), self._seq)
        self._path = self.directory / SEGMENTS / (name + OPEN_SUFFIX)
        self._sink = pa.OSFile(str(self._path), "wb")  # unbuffered: each write is a syscall
        schema = SCHEMA.with_metadata(contract_metadata(self._contract, self.worker_id, self.instance))
        self._writer = pa.ipc.new_stream(self._sink, schema)

    def _close_segment(self) -> None:
        if self._writer is None:
            return
        try:
            self._writer.close()  # end-of-stream marker
            self._sink.close()
            fd = os.open(self._path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(self._path, self._path.with_name(self._path.name[:-len(OPEN_SUFFIX)] + CLOSED_SUFFIX))
        except OSError as e:
            log.warning("recorder could not close a segment",
                        extra={"path": str(self._path), "error": str(e)})
        self._writer = self._sink = self._path = None
        self._rotate()

    def _abandon_segment(self) -> None:
        """After a failed write the open segment may end mid-batch: leave it (readers skip the torn
        tail) and start a new one on the next write."""
        for closer in (self._writer, self._sink):
            try:
                if closer is not None:
                    closer.close()
            except (OSError, pa.ArrowException):
                pass
        self._writer = self._sink = self._path = None

    def _sizes(self) -> dict[Path, int]:
        """Every segment on disk (any worker's), oldest first, with its size."""
        sizes = {}
        for p in segment_files(self.directory):
            with contextlib.suppress(FileNotFoundError):  # rotated out by another worker meanwhile
                sizes[p] = p.stat().st_size
        return sizes

    def _rotate(self) -> None:
        """Delete the oldest closed segments (any worker's) while the folder is over max_bytes."""
        sizes = self._sizes()
        files = list(sizes)
        total = sum(sizes.values())
        for p in [p for p in files if p.name.endswith(CLOSED_SUFFIX)]:
            if total <= self.max_bytes:
                break
            try:
                p.unlink()
                self.rotated.inc()
            except FileNotFoundError:
                pass
            total -= sizes[p]
        self._closed_bytes = total
        self.bytes.set(total)


def _batch(items: list[tuple], worker: str) -> pa.RecordBatch:
    """One record batch (columns SCHEMA) of pending items, built column by column: scalars from
    Python lists, the features of every step in one concatenation (end rows: null)."""
    rows, feats, has_end = [], [], False
    for it in items:
        if it[0] == "step":
            _, t, step, x, r, digest, _ = it
            x = np.asarray(x, dtype=np.float32)
            feats.append(x.reshape(-1))
            rows.append(("step", t, worker, *_step_fields(step), int(x.shape[0]), *_result_fields(r), digest,
                         None, None))
        else:
            _, t, robot_id, episode_id, outcome, scored_steps, _ = it
            feats.append(_NO_FEATURES)
            has_end = True
            rows.append(("end", t, worker, robot_id, episode_id, *_END_NULLS, outcome, scored_steps))
    offsets = np.zeros(len(feats) + 1, np.int32)
    np.cumsum([f.size for f in feats], out=offsets[1:])
    mask = pa.array([f is _NO_FEATURES for f in feats], pa.bool_()) if has_end else None
    values = pa.array(np.concatenate(feats))
    features = pa.ListArray.from_arrays(pa.array(offsets), values, type=_FEATURES.type, mask=mask)
    columns = zip(*rows, strict=True)
    arrays = [pa.array(col, type=f.type) for col, f in zip(columns, _SCALARS, strict=True)]
    arrays.insert(_FEATURES_AT, features)
    return pa.RecordBatch.from_arrays(arrays, schema=SCHEMA)
