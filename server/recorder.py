"""`Recorder`: every scored step and every episode end appended to segment files, off the request path.

The scoring core calls `record_step` after a step is scored and `record_end` at EndEpisode. Both
only put a row on a bounded queue; one writer thread turns rows into Arrow record batches and
appends them to this worker's open segment (layout and schema: `insight_core.recordings`). When
the queue is full or the disk is (nearly) full, rows are dropped and counted in
`insight_recorder_dropped_total{reason}`: scoring never blocks and never fails because of recording.

Durability: a batch is written with unbuffered `write` calls, so once written it survives
`kill -9` of the process (the kernel holds it). `record_end` waits (up to `end_wait_s`) until the
end row is written, so an episode whose EndEpisode was answered is on disk with all its steps
(one FIFO queue, one writer). Segments are closed (end-of-stream marker, fsync, renamed from
`.arrows.open` to `.arrows`) every `segment_s` seconds or `segment_bytes` bytes; past `max_bytes`
on disk the oldest closed segments are deleted (`insight_recorder_rotated_segments_total`).

Strong labels (`label_steps`, the LabelSteps RPC) are appended to `labels/w<worker>.jsonl`,
validated against the episodes this recorder has seen recently; segments are never rewritten.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import queue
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
    LabelRecord,
    contract_metadata,
    segment_files,
    segment_name,
)
from insight_server.errors import UnknownEpisode

log = logging.getLogger(__name__)
DROP_REASONS = ("queue_full", "disk_full", "write_error")
_STOP = object()
_KNOWN_EPISODES = 4096  # recent episodes kept to validate LabelSteps (bounded)


class Recorder:
    """Append-only recording of one worker into `directory` (see the module docstring)."""

    def __init__(self, directory: str | Path, max_bytes: int, registry: Any = None, worker_id: str = "0", *,
                 segment_bytes: int | None = None, segment_s: float = 30.0, flush_s: float = 0.05,
                 queue_size: int = 4096, batch_rows: int = 512, end_wait_s: float = 1.0,
                 min_free_bytes: int = 64 * 1024 * 1024):
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 1:
            raise InsightError("record_max_bytes", "an integer >= 1 (bytes)", repr(max_bytes))
        if not isinstance(worker_id, str) or not worker_id.isalnum():
            raise InsightError("worker_id", "letters and digits only", repr(worker_id))
        self.directory = Path(directory)
        self.max_bytes = max_bytes
        self.worker_id = worker_id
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
        for reason in DROP_REASONS:
            self.dropped.labels(reason)
        self._queue: queue.Queue = queue.Queue(queue_size)
        self._known: collections.OrderedDict[tuple[str, str], list[int]] = collections.OrderedDict()
        self._known_lock = threading.Lock()
        self._labels_lock = threading.Lock()
        self._labels_path = self.directory / LABELS / f"w{worker_id}.jsonl"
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
        `digest` the payload's identity)."""
        row = ("step", time.time_ns(), self.worker_id, step.robot_id, step.episode_id, step.step_index,
               step.task, step.form, step.decode_failed, int(features.shape[0]),
               np.ascontiguousarray(features, dtype=np.float32).reshape(-1), result.help,
               result.probability, result.logit, result.reason, result.threshold,
               result.threshold_applies_to, result.model_version, result.approximate,
               result.server_seconds, digest, None, None)
        if self._put((row, contract, None)):
            with self._known_lock:
                key = (step.robot_id, step.episode_id)
                lo_hi = self._known.pop(key, [step.step_index, step.step_index])
                self._known[key] = [min(lo_hi[0], step.step_index), max(lo_hi[1], step.step_index)]
                while len(self._known) > _KNOWN_EPISODES:
                    self._known.popitem(last=False)

    def record_end(self, robot_id: str, episode_id: str, outcome: str, scored_steps: int) -> bool:
        """Queue an episode end (`scored_steps`: the steps its session scored, so a reader can tell
        an episode with lost steps) and wait at most end_wait_s until it is written; True if it was."""
        if outcome not in OUTCOMES:
            raise InsightError("outcome", f"one of {list(OUTCOMES)}", outcome)
        row = ("end", time.time_ns(), self.worker_id, robot_id, episode_id, None, None, None, None, None,
               None, None, None, None, None, None, None, None, None, None, None, outcome,
               scored_steps)
        written = threading.Event()
        return self._put((row, None, written)) and written.wait(self.end_wait_s)

    def label_steps(self, robot_id: str, episode_id: str, first_step: int, last_step: int, help_: bool,
                    labeller: str) -> LabelRecord:
        """Append a strong label for recorded steps first_step..last_step of a recent episode."""
        label = LabelRecord(robot_id, episode_id, first_step, last_step, help_, labeller, time.time_ns())
        with self._known_lock:
            lo_hi = self._known.get((robot_id, episode_id))
        if lo_hi is None:
            raise UnknownEpisode("episode_id", f"an episode recently recorded for robot {robot_id!r}",
                                 f"unknown episode {episode_id!r}")
        for name in ("first_step", "last_step"):
            v = getattr(label, name)
            if not lo_hi[0] <= v <= lo_hi[1]:
                raise InsightError(name, f"a step index in the recorded range {lo_hi[0]}..{lo_hi[1]}", v)
        with self._labels_lock, self._labels_path.open("a") as fh:
            fh.write(label.to_line())
        return label

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, close the segment, stop the writer (idempotent)."""
        if self._thread.is_alive():
            try:
                self._queue.put(_STOP, timeout=timeout_s)
            except queue.Full:
                log.warning("recorder queue still full at close; stopping without the rest")
            self._thread.join(timeout_s)

    def _put(self, item: tuple) -> bool:
        try:
            self._queue.put_nowait(item)
            return True
        except queue.Full:
            self.dropped.labels("queue_full").inc()
            return False

    # ---- writer thread ----

    def _run(self) -> None:
        rows: list[tuple] = []
        waiters: list[threading.Event] = []
        first_at = 0.0
        stop = False
        while not stop:
            try:
                item = self._queue.get(timeout=self.flush_s if rows else min(self.segment_s, 1.0))
            except queue.Empty:
                item = None
            while item is not None:
                if item is _STOP:
                    stop = True
                    break
                row, contract, written = item
                if contract is not None and contract != self._contract:
                    self._flush(rows, waiters)
                    self._close_segment()
                    self._contract = contract
                if not rows:
                    first_at = time.monotonic()
                rows.append(row)
                if written is not None:
                    waiters.append(written)
                if len(rows) >= self.batch_rows:
                    break
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    item = None
            if rows and (stop or waiters or len(rows) >= self.batch_rows
                         or time.monotonic() - first_at >= self.flush_s):
                self._flush(rows, waiters)
            if self._writer is not None and (stop or self._sink.tell() >= self.segment_bytes
                                             or time.monotonic() - self._opened >= self.segment_s):
                self._close_segment()
        self._flush(rows, waiters)
        self._close_segment()

    def _flush(self, rows: list[tuple], waiters: list[threading.Event]) -> None:
        if not rows:
            return
        n_steps = sum(r[0] == "step" for r in rows)
        try:
            if shutil.disk_usage(self.directory).free < self.min_free_bytes:
                self.dropped.labels("disk_full").inc(n_steps)
            else:
                self._write(rows)
                self.recorded.inc(n_steps)
        except OSError as e:
            reason = "disk_full" if getattr(e, "errno", None) == 28 else "write_error"
            self.dropped.labels(reason).inc(n_steps)
            log.warning("recording dropped", extra={"reason": reason, "rows": len(rows), "error": str(e)})
            self._abandon_segment()
        finally:
            rows.clear()
            for w in waiters:
                w.set()
            waiters.clear()

    def _write(self, rows: list[tuple]) -> None:
        if self._writer is None:
            self._open_segment()
        columns = list(zip(*rows, strict=True))
        arrays = [pa.array(col, type=f.type) for col, f in zip(columns, SCHEMA, strict=True)]
        self._writer.write_batch(pa.RecordBatch.from_arrays(arrays, schema=SCHEMA))
        self.bytes.set(self._closed_bytes + self._sink.tell())

    def _open_segment(self) -> None:
        if self._contract is None:
            raise OSError("no feature contract yet (an end row before any step)")
        self._seq += 1
        self._opened = time.monotonic()
        self._path = self.directory / SEGMENTS / (segment_name(self.worker_id, time.time_ns(), self._seq)
                                                  + OPEN_SUFFIX)
        self._sink = pa.OSFile(str(self._path), "wb")  # unbuffered: each write is a syscall
        schema = SCHEMA.with_metadata(contract_metadata(self._contract, self.worker_id))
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
