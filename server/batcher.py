"""Micro-batching across concurrent requests, behind a bounded queue.

`score` runs the model in the caller's thread when nothing is queued and the model is idle (no
thread hand-off at a robot's usual step rate). Otherwise the step joins the queue: one worker
thread takes the first waiting step, gathers what else is queued (up to `max_batch`, waiting at
most `max_wait_s` for more), and scores them in one padded forward pass. One lock keeps the
model to one forward pass at a time. A full queue refuses at once (`Overloaded`); steps whose
deadline passed while queued are dropped unscored.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from insight_core.scoring import Scorer
from insight_server.errors import DeadlineExceeded, ModelFailure, Overloaded
from insight_server.metrics import Metrics

log = logging.getLogger(__name__)


@dataclass
class _Item:
    scorer: Scorer  # the model the features were computed for (its contract)
    features: np.ndarray  # (T, 4) float32, validated
    deadline: float  # time.monotonic() after which nobody waits for the answer
    future: Future = field(default_factory=Future)  # -> float logit


_STOP = object()


class MicroBatcher:
    """A bounded queue and one scoring thread."""

    def __init__(self, metrics: Metrics, max_batch: int = 16, max_queue: int = 64,
                 max_wait_s: float = 0.0):
        self._metrics = metrics
        self._max_batch = max_batch
        self._max_wait_s = max_wait_s
        self._queue: queue.Queue = queue.Queue(maxsize=max_queue)
        self._model_lock = threading.Lock()  # one forward pass at a time
        self._thread = threading.Thread(target=self._run, name="insight-batcher", daemon=True)
        self._thread.start()

    def submit(self, scorer: Scorer, features: np.ndarray, deadline: float) -> Future:
        item = _Item(scorer, features, deadline)
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            raise Overloaded(f"queue: expected fewer than {self._queue.maxsize} waiting steps, "
                             "got a full queue (server overloaded)") from None
        self._metrics.queue_depth.set(self._queue.qsize())
        return item.future

    def score(self, scorer: Scorer, features: np.ndarray, deadline: float) -> float:
        """The step's logit, or DeadlineExceeded / ModelFailure / Overloaded."""
        if self._queue.empty() and self._model_lock.acquire(blocking=False):
            try:
                if self._queue.empty():  # still nothing waiting: score inline
                    return float(self._forward(scorer, [features])[0])
            finally:
                self._model_lock.release()
        fut = self.submit(scorer, features, deadline)
        try:
            return fut.result(timeout=max(0.0, deadline - time.monotonic()))
        except TimeoutError:
            fut.cancel()
            raise DeadlineExceeded("deadline: expected a reply within the request's deadline, "
                                   "got none in time") from None

    def stop(self) -> None:
        """Score everything already queued, then end the worker."""
        self._queue.put(_STOP)
        self._thread.join()

    def _gather(self, first: _Item) -> tuple[list[_Item], bool]:
        batch, stop = [first], False
        until = time.monotonic() + self._max_wait_s
        while len(batch) < self._max_batch:
            try:
                wait = until - time.monotonic()
                item = self._queue.get(timeout=wait) if wait > 0 else self._queue.get_nowait()
            except queue.Empty:
                break
            if item is _STOP:
                stop = True
                break
            batch.append(item)
        return batch, stop

    def _run(self) -> None:
        stop = False
        while not stop:
            first = self._queue.get()
            if first is _STOP:
                break
            batch, stop = self._gather(first)
            self._metrics.queue_depth.set(self._queue.qsize())
            now = time.monotonic()
            live = []
            for item in batch:
                if not item.future.set_running_or_notify_cancel():
                    continue  # the caller gave up
                if item.deadline < now:
                    item.future.set_exception(DeadlineExceeded(
                        "deadline: expected a reply within the request's deadline, "
                        "got expired while queued"))
                    continue
                live.append(item)
            for scorer in {id(i.scorer): i.scorer for i in live}.values():
                self._score([i for i in live if i.scorer is scorer], scorer)

    def _forward(self, scorer: Scorer, features: list[np.ndarray]) -> np.ndarray:
        """Logits (N,) of one padded batch; the caller holds the model lock."""
        t0 = time.perf_counter()
        try:
            logits = scorer.step_logits(features)  # (N,)
        except Exception as e:  # the model's own failure: every waiter learns of it
            log.error("model failed on a batch of %d steps", len(features), exc_info=e)
            raise ModelFailure("model: expected scores, got an internal error") from None
        self._metrics.model_duration.observe(time.perf_counter() - t0)
        self._metrics.batch_size.observe(len(features))
        return logits

    def _score(self, items: list[_Item], scorer: Scorer) -> None:
        try:
            with self._model_lock:
                logits = self._forward(scorer, [i.features for i in items])
        except ModelFailure as e:
            for i in items:
                i.future.set_exception(e)
            return
        for i, logit in zip(items, logits):
            i.future.set_result(float(logit))
