"""Micro-batching across robots, behind a robot-fair bounded queue, for threads and asyncio alike.

One model thread runs every batched forward pass; one lock keeps the model to one pass at a time.

- `score` (a thread: Zenoh's workers) runs the model in the caller's thread when nothing is
  queued and the model is idle, else queues the step and waits for its batch.
- `score_async` (the gRPC event loop) runs a lone step inline too: when the model is idle,
  nothing is queued and the previous step arrived, or the last inline pass ended, at least
  `inline_gap_s` before (a robot at its cadence, a small fleet; 0 turns it off). Under load
  steps arrive closer than that, and each is handed to the model thread, which batches across
  robots while the loop keeps answering health and other calls. (Counting from the end of an
  inline pass matters on a slow CPU: a 64-token pass took 1.3-2 ms on a 2-core AMD EPYC without
  AVX-512, longer than the gap, and counted from arrivals alone every step of a busy fleet ran
  inline, one at a time, on the loop.)
  The hand-off costs two thread wake-ups and a GIL switch, measured at 0.24 ms
  per step at 10 Hz on a quiet 2-core machine and 1-2 ms on a loaded one (docs/serving-engine.md):
  that is why a lone step skips it. The price: while a lone step runs inline (one forward pass,
  about a millisecond) the loop answers nothing else; a model slow enough for that to matter
  wants `inline_gap_s` = 0.

Features: a queued step carries its payload, not its features. The model thread computes the
features of a whole batch in one numpy pass (`prepare`, the core's: `steps_features` and the
model's input), fused with their validation: a step whose payload is refused gets its error
(INVALID_ARGUMENT), the others of its batch are scored. A step scored inline is prepared alone.

`score_many_async` (ScoreSteps) queues a call's steps together, under one lock and with one
wake-up, never inline, and awaits one future for all of them; a step the queue or its lane has
no room for is refused alone (its `Overloaded` in its place).

Fairness: every robot has its own lane (at most `max_per_robot` waiting steps) and batches take
one step per robot in turn, so one flooding robot fills its own lane, not the queue. Bucketing:
a batch holds steps of similar token count (within `BUCKET_TOKENS`), so padding stays small; the
rest wait for the next pass. A full queue or lane refuses at once (`Overloaded`); a step whose
deadline passed while queued is dropped unscored (`DeadlineExceeded`).

Keep-warm: a robot at 10 Hz leaves the model idle for 100 ms between steps, and the next forward
pass then costs two to three times a back-to-back one (caches and branch predictors hold other
work by then; a busy-waiting CPU does not help). With `keep_warm_s` > 0 the model thread, while
idle, re-runs the model on the latest real step every `keep_warm_s`, for at most
`KEEP_WARM_FOR_S` after that step: a fleet that stops costs nothing, and a warm pass never
counts in the metrics. Measured in docs/serving-engine.md.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from insight_core.scoring import Scorer
from insight_server.errors import DeadlineExceeded, ModelFailure, Overloaded
from insight_server.prometheus import Metrics

log = logging.getLogger(__name__)
BUCKET_TOKENS = 16  # steps in one batch differ by at most this many tokens (less padding)
KEEP_WARM_FOR_S = 1.0  # keep-warm passes stop this long after the latest real step
_EXPIRED = "deadline: expected a reply within the request's deadline, got expired while queued"
_LATE = "deadline: expected a reply within the request's deadline, got none in time"


class Pending(Protocol):
    """What a queued step carries until its batch is prepared: its token count (for buckets)."""

    @property
    def tokens(self) -> int: ...


# (scorer, pending steps) -> each step's model input (T, model input width) float32, or the
# exception that refuses it; called on the model thread with a whole batch, or inline with one.
Prepare = Callable[[Scorer, Sequence[Any]], list["np.ndarray | Exception"]]


@dataclass(frozen=True)
class Ready:
    """A step whose model input is computed already (what `prepare_ready`, the default, takes)."""

    inputs: np.ndarray  # (T, model input width) float32

    @property
    def tokens(self) -> int:
        return len(self.inputs)


def prepare_ready(scorer: Scorer, works: Sequence[Ready]) -> list[np.ndarray | Exception]:
    return [w.inputs for w in works]


@dataclass
class _Item:
    scorer: Scorer  # the model the step is scored with (its contract)
    work: Pending  # the step, prepared with its batch
    deadline: float  # time.monotonic() after which nobody waits for the answer
    robot: str  # the lane it waits in
    future: Future = field(default_factory=Future)  # -> float logit


Work = tuple[Scorer, Pending, str]  # (scorer, step, robot) of one step for `submit_many`


def _all_done(futures: list[Future]) -> asyncio.Future:
    """One asyncio future, done once every one of `futures` is (set by the last one's callback,
    on whichever thread finished it)."""
    loop = asyncio.get_running_loop()
    done = loop.create_future()
    left = [len(futures)]
    lock = threading.Lock()

    def finish() -> None:
        if not done.done():
            done.set_result(None)

    def one_done(_: Future) -> None:
        with lock:
            left[0] -= 1
            last = left[0] == 0
        if last:
            loop.call_soon_threadsafe(finish)

    for f in futures:
        f.add_done_callback(one_done)
    return done


def _outcome(f: Future) -> float | Exception:
    """A finished step's logit, or its exception (a step dropped unscored: DeadlineExceeded)."""
    if f.cancelled():
        return DeadlineExceeded(_LATE)
    exc = f.exception()
    return float(f.result()) if exc is None else exc


class MicroBatcher:
    """Robot lanes, one model thread, inline scoring for an idle model."""

    def __init__(self, metrics: Metrics, max_batch: int = 16, max_queue: int = 64,
                 max_wait_s: float = 0.0, max_per_robot: int = 8, keep_warm_s: float = 0.0,
                 inline_gap_s: float = 0.0, prepare: Prepare = prepare_ready):
        self._metrics = metrics
        self._prepare = prepare
        self._inline_gap_s = inline_gap_s
        self._keep_warm_s = keep_warm_s
        self._latest: tuple[Scorer, np.ndarray] | None = None  # the latest real step, for keep-warm
        self._latest_at = 0.0
        self._arrived_at = 0.0  # time.monotonic() of the latest score_async call
        self._asleep = False  # the model thread waits without a keep-warm timeout
        self._max_batch = max_batch
        self._max_queue = max_queue
        self._max_per_robot = max_per_robot
        self._max_wait_s = max_wait_s
        self._lanes: collections.OrderedDict[str, collections.deque[_Item]] = collections.OrderedDict()
        self._waiting = 0
        self._cv = threading.Condition()
        self._stopping = False
        self._model_lock = threading.Lock()  # one forward pass at a time
        self._thread = threading.Thread(target=self._run, name="insight-batcher", daemon=True)
        self._thread.start()

    @property
    def waiting(self) -> int:
        """Steps queued for the model thread (not yet taken into a batch)."""
        return self._waiting

    def submit(self, scorer: Scorer, work: Pending, deadline: float, robot: str = "") -> Future:
        with self._cv:
            future = self._admit(_Item(scorer, work, deadline, robot))
            self._metrics.queue_depth.set(self._waiting)
            self._cv.notify()
        return future

    def submit_many(self, work: Sequence[Work], deadline: float) -> list[Future | Overloaded]:
        """Queue several steps at once (one lock, one wake-up): each step's future, or the
        `Overloaded` that refused it (a full queue or lane refuses the steps beyond its room)."""
        out: list[Future | Overloaded] = []
        with self._cv:
            for scorer, pending, robot in work:
                try:
                    out.append(self._admit(_Item(scorer, pending, deadline, robot)))
                except Overloaded as e:
                    out.append(e)
            self._metrics.queue_depth.set(self._waiting)
            self._cv.notify()
        return out

    def _admit(self, item: _Item) -> Future:
        """Put `item` in its robot's lane, or raise Overloaded (holds _cv)."""
        robot = item.robot
        lane = self._lanes.get(robot)
        if self._waiting >= self._max_queue:
            raise Overloaded(f"queue: expected fewer than {self._max_queue} waiting steps, "
                             "got a full queue (server overloaded)")
        if lane is not None and len(lane) >= self._max_per_robot:
            raise Overloaded(f"queue: expected fewer than {self._max_per_robot} waiting steps "
                             f"of robot {robot!r}, got its lane full (robot sends faster "
                             "than it is served)")
        if lane is None:
            lane = self._lanes[robot] = collections.deque()
        lane.append(item)
        self._waiting += 1
        return item.future

    def score(self, scorer: Scorer, work: Pending, deadline: float, robot: str = "") -> float:
        """The step's logit, or the error that refused its payload / DeadlineExceeded /
        ModelFailure / Overloaded (blocking caller)."""
        if self._waiting == 0 and self._model_lock.acquire(blocking=False):
            try:
                if self._waiting == 0:  # still nothing waiting: score inline
                    return self._inline(scorer, work)
            finally:
                self._model_lock.release()
        fut = self.submit(scorer, work, deadline, robot)
        try:
            return fut.result(timeout=max(0.0, deadline - time.monotonic()))
        except TimeoutError:
            if fut.cancel():  # still queued: dropped unscored
                raise DeadlineExceeded(_LATE) from None
            return fut.result()  # already in the model: its answer is on the way

    async def score_async(self, scorer: Scorer, work: Pending, deadline: float,
                          robot: str = "") -> float:
        """The same for a coroutine: a lone step runs inline, others on the model thread.
        Cancelling the caller (a client that gave up) drops the step if it is still queued."""
        now = time.monotonic()
        lone = self._inline_gap_s > 0 and now - self._arrived_at >= self._inline_gap_s
        self._arrived_at = now
        if lone and self._waiting == 0 and self._model_lock.acquire(blocking=False):
            try:
                if self._waiting == 0:  # still nothing waiting: score inline, on the loop
                    return self._inline(scorer, work)
            finally:
                # The gap counts from here: steps that arrived during the pass could not be seen,
                # so the next one is not lone (else, when a pass outlasts the gap, every step of a
                # busy fleet would run inline, one by one, and none would be batched).
                self._arrived_at = time.monotonic()
                self._model_lock.release()
        cf = self.submit(scorer, work, deadline, robot)
        fut = asyncio.wrap_future(cf)
        try:
            return await asyncio.wait_for(asyncio.shield(fut),
                                          timeout=max(0.0, deadline - time.monotonic()))
        except TimeoutError:
            if cf.cancel():  # still queued: dropped unscored
                raise DeadlineExceeded(_LATE) from None
            return await fut  # already in the model: its answer is on the way
        except asyncio.CancelledError:
            cf.cancel()
            raise

    async def score_many_async(self, work: Sequence[Work], deadline: float) -> list[float | Exception]:
        """Several steps' logits for a coroutine, in order; a step's exception in its place
        (its payload's error, Overloaded, DeadlineExceeded, ModelFailure). The steps are queued
        together, so the model thread batches them (with other robots' steps); the caller waits
        on one future for all. Cancelling the caller drops the steps still queued."""
        if not work:
            return []
        self._arrived_at = time.monotonic()  # the next unary step is not lone: the model is busy
        submitted = self.submit_many(work, deadline)
        futures = [f for f in submitted if isinstance(f, Future)]
        if futures:
            all_done = _all_done(futures)
            try:
                await asyncio.wait_for(asyncio.shield(all_done),
                                       timeout=max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                for f in futures:
                    f.cancel()  # the ones still queued are dropped unscored
                await all_done  # those already in the model: their answers are on the way
            except asyncio.CancelledError:
                for f in futures:
                    f.cancel()
                raise
        return [f if isinstance(f, Exception) else _outcome(f) for f in submitted]

    def stop(self) -> None:
        """Score everything already queued, then end the model thread."""
        with self._cv:
            self._stopping = True
            self._cv.notify()
        self._thread.join()

    def _take(self) -> list[_Item]:
        """One step per robot in turn, of one token-count bucket, up to max_batch (holds _cv)."""
        batch: list[_Item] = []
        size = None
        progress = True
        while progress and len(batch) < self._max_batch:
            progress = False
            for robot in list(self._lanes):
                lane = self._lanes[robot]
                t = lane[0].work.tokens
                if size is not None and abs(t - size) > BUCKET_TOKENS:
                    continue
                size = t if size is None else size
                batch.append(lane.popleft())
                self._waiting -= 1
                progress = True
                del self._lanes[robot]
                if lane:  # back of the rotation: the next batch starts with another robot
                    self._lanes[robot] = lane
                if len(batch) == self._max_batch:
                    break
        return batch

    def _next_batch(self) -> list[_Item] | None:
        """The next batch; [] when a keep-warm pass is due; None once stopping with nothing queued."""
        with self._cv:
            while not self._waiting:
                if self._stopping:
                    return None
                warm = (self._keep_warm_s > 0 and self._latest is not None
                        and time.monotonic() - self._latest_at < KEEP_WARM_FOR_S)
                self._asleep = not warm  # until a step arrives or an inline pass wakes it
                if not self._cv.wait(self._keep_warm_s if warm else None) and not self._waiting:
                    return []
            if self._max_wait_s > 0 and self._waiting < self._max_batch:
                until = time.monotonic() + self._max_wait_s
                while self._waiting < self._max_batch and not self._stopping:
                    left = until - time.monotonic()
                    if left <= 0:
                        break
                    self._cv.wait(left)
            batch = self._take()
            self._metrics.queue_depth.set(self._waiting)
        return batch

    def _run(self) -> None:
        while (batch := self._next_batch()) is not None:
            if not batch:
                self._warm()
                continue
            now = time.monotonic()
            live = []
            for item in batch:
                if not item.future.set_running_or_notify_cancel():
                    continue  # the caller gave up
                if item.deadline < now:
                    item.future.set_exception(DeadlineExceeded(_EXPIRED))
                    continue
                live.append(item)
            for scorer in {id(i.scorer): i.scorer for i in live}.values():
                self._score([i for i in live if i.scorer is scorer], scorer)

    def _warm(self) -> None:
        """One uncounted pass on the latest real step, unless the model is busy (keep-warm)."""
        if self._latest is None or not self._model_lock.acquire(blocking=False):
            return
        try:
            scorer, features = self._latest
            scorer.step_logits([features])
        except Exception:  # noqa: BLE001 - a real step meets (and reports) any model failure
            log.debug("keep-warm pass failed", exc_info=True)
        finally:
            self._model_lock.release()

    def _forward(self, scorer: Scorer, features: list[np.ndarray]) -> np.ndarray:
        """Logits (N,) of one padded batch; the caller holds the model lock."""
        self._latest, self._latest_at = (scorer, features[0]), time.monotonic()
        if self._asleep and self._keep_warm_s > 0:  # an inline pass: the model thread keeps it warm
            with self._cv:
                self._asleep = False
                self._cv.notify()
        t0 = time.perf_counter()
        try:
            logits = scorer.step_logits(features)  # (N,)
        except Exception as e:  # the model's own failure: every waiter learns of it
            log.error("model failed on a batch of %d steps", len(features), exc_info=e)
            raise ModelFailure("model: expected scores, got an internal error") from None
        self._metrics.model_duration.observe(time.perf_counter() - t0)
        self._metrics.batch_size.observe(len(features))
        return logits

    def _inline(self, scorer: Scorer, work: Pending) -> float:
        """One step prepared and scored in the caller's thread; the caller holds the model lock."""
        inputs = self._prepared(scorer, [work])[0]
        if isinstance(inputs, Exception):
            raise inputs
        return float(self._forward(scorer, [inputs])[0])

    def _prepared(self, scorer: Scorer, works: Sequence[Pending]) -> list[np.ndarray | Exception]:
        """`prepare`, with a failure of its own (not a refused payload: a bug) as every step's
        error (INTERNAL, as it was when the features were computed before queueing)."""
        try:
            return self._prepare(scorer, works)
        except Exception as e:  # noqa: BLE001 - no step of the batch is scored without its input
            return [e] * len(works)

    def _score(self, items: list[_Item], scorer: Scorer) -> None:
        ready = []
        for i, x in zip(items, self._prepared(scorer, [i.work for i in items]), strict=True):
            if isinstance(x, Exception):  # its payload is refused; the others are scored
                i.future.set_exception(x)
            else:
                ready.append((i, x))
        if not ready:
            return
        items = [i for i, _ in ready]
        try:
            with self._model_lock:
                logits = self._forward(scorer, [x for _, x in ready])
        except ModelFailure as e:
            for i in items:
                i.future.set_exception(e)
            return
        for i, logit in zip(items, logits):
            i.future.set_result(float(logit))
