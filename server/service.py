"""The scoring core both transports share: step -> features -> batcher -> model -> decision ->
session -> metrics -> result. Transports only translate messages and call `failure` on errors.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import time
from dataclasses import dataclass

import torch

from insight_core.checkpoint import OUT_OF_RANGE_REASONS
from insight_core.errors import InsightError
from insight_core.models import pool_episode
from insight_core.scoring import Scorer
from insight_server.batcher import MicroBatcher
from insight_server.errors import Failure, ModelFailure, NonFiniteScore, ShuttingDown, classify
from insight_server.metrics import Metrics
from insight_server.models import ModelHolder, ReloadResult
from insight_server.payload import StepInput, check_id, check_task, step_features
from insight_server.sessions import EpisodeState, PoolFn, Session, SessionTable

log = logging.getLogger(__name__)

OUTCOMES = ("success", "failure", "unknown")
REASONS = ("model", "decode_failure", "fail_safe")


@dataclass(frozen=True)
class CoreConfig:
    """Behaviour of the scoring core."""

    max_batch: int = 16  # most steps in one forward pass
    max_queue: int = 64  # most steps waiting for the model; beyond: RESOURCE_EXHAUSTED
    max_queue_per_robot: int = 8  # most waiting steps of one robot (fairness); beyond: the same
    batch_wait_s: float = 0.0  # extra time the batcher waits to fill a batch
    max_sessions: int = 4096  # open episodes; the least recently used is evicted beyond
    session_memory_bytes: int = 64 * 2**20  # accounted bytes of all sessions; LRU evicted beyond
    session_idle_s: float = 300.0  # an episode without steps for this long expires
    retry_window: int = 8  # replies kept per episode for idempotent retries
    fail_safe: bool = False  # a model error answers help (reason fail_safe) instead of INTERNAL
    request_timeout_s: float = 1.0  # longest a step waits for the model (a shorter client deadline wins)
    keep_warm_s: float = 0.005  # idle model re-run on the latest step this often (0: off; batcher.py)
    inline_gap_s: float = 0.002  # a lone step (this long after the previous) scores on the loop (0: off)

    def __post_init__(self) -> None:
        for name in ("max_batch", "max_queue", "max_queue_per_robot", "max_sessions", "retry_window",
                     "session_memory_bytes"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise InsightError(name, "an integer >= 1", v)
        for name in ("batch_wait_s", "session_idle_s", "request_timeout_s", "keep_warm_s",
                     "inline_gap_s"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or isinstance(v, bool) or not 0 <= v < math.inf:
                raise InsightError(name, "a finite number >= 0", v)


@dataclass(frozen=True)
class StepResult:
    """The answer to one step (what StepReply carries)."""

    robot_id: str
    episode_id: str
    step_index: int
    probability: float  # sigmoid(logit); NaN for a fail-safe answer
    logit: float  # NaN for a fail-safe answer
    help: bool
    reason: str  # one of REASONS
    threshold: float
    threshold_applies_to: str  # "probability" | "logit"
    model_version: str
    approximate: bool  # features estimated from the top-K alone
    episode: EpisodeState
    server_seconds: float
    replayed: bool = False  # the stored answer of an identical earlier request


@dataclass(frozen=True)
class EpisodeEnd:
    robot_id: str
    episode_id: str
    outcome: str  # one of OUTCOMES
    episode: EpisodeState


def _sigmoid(x: float) -> float:
    """Overflow-free logistic function (NaN stays NaN)."""
    if x >= 0:
        return 1.0 / (1.0 + math.exp(-x))
    e = math.exp(x)
    return e / (1.0 + e) if not math.isnan(x) else math.nan


def pool_fn(scorer: Scorer) -> PoolFn | None:
    """The weak model's running pooling, `pool_episode` over [running, new]; None if strong."""
    if scorer.kind != "weak":
        return None
    config = scorer.meta.model

    def pool(running: float, new: float) -> float:
        x = torch.tensor([[running, new]], dtype=torch.float64)  # (1, 2)
        return float(pool_episode(x, torch.ones_like(x, dtype=torch.bool), config)[0])

    return pool


class ScoringCore:
    """Sessions, batching, decisions and metrics around the serving model."""

    def __init__(self, models: ModelHolder, metrics: Metrics, config: CoreConfig = CoreConfig()):
        self.models = models
        self.metrics = metrics
        self.config = config
        self.batcher = MicroBatcher(metrics, config.max_batch, config.max_queue, config.batch_wait_s,
                                    config.max_queue_per_robot, config.keep_warm_s, config.inline_gap_s)
        self.sessions = SessionTable(config.max_sessions, config.session_idle_s, config.retry_window,
                                     self._closed, max_bytes=config.session_memory_bytes)
        self.draining = False
        self.recorder = None  # an insight_server.recorder.Recorder when recording (--record DIR)
        for reason in OUT_OF_RANGE_REASONS:  # every series exists from the start, at 0
            metrics.out_of_range.labels(reason)
        metrics.serving.set(1)  # built around a loaded model

    def score_step(self, step: StepInput, transport: str, received: float,
                   timeout_s: float | None = None) -> StepResult:
        """Score one step (blocking caller); `received` is time.perf_counter() when it arrived."""
        scorer, feats, deadline, session, digest = self._begin(step, timeout_s)
        with session.lock:
            stored = self._replay(session, step, digest, received)
            if stored is not None:
                return stored
            inputs = scorer.model_input(feats.values, session.context)
            try:
                logit = self.batcher.score(scorer, inputs, deadline, step.robot_id)
            except ModelFailure:  # fail-safe help follows, or the failure is the answer
                if not self.config.fail_safe:
                    raise
                logit = None
            result = self._decide(step, scorer, feats, session, digest, logit, received)
        return self._count(step, transport, result)

    async def score_step_async(self, step: StepInput, transport: str, received: float,
                               timeout_s: float | None = None) -> StepResult:
        """The same for the event loop: the model runs off the loop. An episode's steps keep
        their order: a step whose session is busy (a concurrent retry, say) waits in a thread."""
        scorer, feats, deadline, session, digest = self._begin(step, timeout_s)
        if not session.lock.acquire(blocking=False):
            return await asyncio.to_thread(self.score_step, step, transport, received, timeout_s)
        try:
            stored = self._replay(session, step, digest, received)
            if stored is not None:
                return stored
            inputs = scorer.model_input(feats.values, session.context)
            try:
                logit = await self.batcher.score_async(scorer, inputs, deadline, step.robot_id)
            except ModelFailure:  # fail-safe help follows, or the failure is the answer
                if not self.config.fail_safe:
                    raise
                logit = None
            result = self._decide(step, scorer, feats, session, digest, logit, received)
        finally:
            session.lock.release()
        return self._count(step, transport, result)

    @staticmethod
    def _replay(session: Session, step: StepInput, digest: bytes, received: float) -> StepResult | None:
        """The stored answer of an identical earlier request (an idempotent retry), else None."""
        stored = session.replay(step.step_index, digest)
        if stored is None:
            return None
        return dataclasses.replace(stored, replayed=True, server_seconds=time.perf_counter() - received)

    def _begin(self, step: StepInput, timeout_s: float | None):
        if self.draining:
            raise ShuttingDown("server: expected to be serving, got draining (shutting down)")
        scorer = self.models.current
        feats = step_features(step, scorer.contract)
        # The client's deadline when it is shorter; a call without one (or a long-lived stream,
        # whose deadline covers the whole stream) waits at most request_timeout_s per step.
        budget = self.config.request_timeout_s if timeout_s is None else min(timeout_s,
                                                                              self.config.request_timeout_s)
        deadline = time.monotonic() + budget
        session = self.sessions.open(step.robot_id, step.episode_id, step.task)
        return scorer, feats, deadline, session, step.digest()

    def _decide(self, step: StepInput, scorer: Scorer, feats, session: Session, digest: bytes,
                logit: float | None, received: float) -> StepResult:
        """The decision for a scored step (logit None: the model failed, fail-safe help);
        recorded in the session (whose lock the caller holds)."""
        if logit is not None and not math.isfinite(logit):  # never a decision: fail-safe or refusal
            self.metrics.non_finite.inc()
            if not self.config.fail_safe:
                raise NonFiniteScore(f"model: expected a finite score, got {logit}")
            logit = None
        if logit is None:
            logit, help_, reason = math.nan, True, "fail_safe"
        else:
            reason = "decode_failure" if step.decode_failed else "model"
            help_ = step.decode_failed or bool(scorer.meta.threshold.decide([logit])[0])
        outside = scorer.meta.provenance.out_of_range(len(feats.values))
        if outside is not None:  # still scored: the model has not seen steps of this length
            self.metrics.out_of_range.labels(outside).inc()
        session.record(step.step_index, help_, None if math.isnan(logit) else logit,
                       pool_fn(scorer))
        session.context.observe(feats.values)  # what a context model reads at the next step
        self.metrics.active_episodes.set(len(self.sessions))
        result = StepResult(
            step.robot_id, step.episode_id, step.step_index, _sigmoid(logit), logit, help_, reason,
            scorer.meta.threshold.value, scorer.meta.threshold.applies_to, scorer.version,
            feats.approximate, session.state(), time.perf_counter() - received)
        session.remember(step.step_index, digest, result)
        if self.recorder is not None:  # a queue put: never blocks scoring
            self.recorder.record_step(step, feats.values, result, scorer.contract, digest)
        return result

    def _count(self, step: StepInput, transport: str, result: StepResult) -> StepResult:
        self.metrics.steps_scored.labels(transport).inc()
        self.metrics.count_robot_step(step.robot_id, result.help)
        if result.help:
            self.metrics.help_triggers.labels(result.reason).inc()
        self.metrics.score_duration.labels(transport).observe(result.server_seconds)
        return result

    def start_episode(self, robot_id: str, episode_id: str, task: str = "") -> EpisodeState:
        session = self.sessions.open(check_id(robot_id, "robot_id"), check_id(episode_id, "episode_id"),
                                     check_task(task))
        self.metrics.active_episodes.set(len(self.sessions))
        with session.lock:
            return session.state()

    def end_episode(self, robot_id: str, episode_id: str, outcome: str = "unknown") -> EpisodeEnd:
        if outcome not in OUTCOMES:
            raise InsightError("outcome", f"one of {list(OUTCOMES)}", outcome)
        session = self.sessions.end(robot_id, episode_id)
        state = self._closed(session, outcome)
        if self.recorder is not None:  # waits (bounded) until the end row is on disk
            self.recorder.record_end(robot_id, episode_id, outcome, state.steps)
        return EpisodeEnd(robot_id, episode_id, outcome, state)

    def label_steps(self, robot_id: str, episode_id: str, first_step: int, last_step: int, help_: bool,
                    labeller: str):
        """A strong label for recorded steps (the LabelSteps RPC); needs recording on."""
        if self.recorder is None:
            raise InsightError("record", "a sidecar started with --record DIR", "recording off")
        return self.recorder.label_steps(robot_id, episode_id, first_step, last_step, help_, labeller)

    def reload(self) -> ReloadResult:
        return self.models.reload()

    def failure(self, exc: BaseException) -> Failure:
        """The one place a failed request is classified and counted."""
        f = classify(exc)
        self.metrics.rejected.labels(f.reason).inc()
        return f

    def sweep(self) -> None:
        self.sessions.sweep()
        self.metrics.active_episodes.set(len(self.sessions))

    def drain(self) -> None:
        """Refuse new steps from now on (UNAVAILABLE)."""
        self.draining = True
        self.metrics.serving.set(0)

    def close(self) -> None:
        """Score what is queued and stop the batcher."""
        self.drain()
        self.batcher.stop()

    def _closed(self, session: Session, outcome: str) -> EpisodeState:
        """Count a closed episode (ended or expired); returns its final state."""
        with session.lock:
            state = session.state()
        m = self.metrics
        m.episodes.labels(outcome).inc()
        m.episode_triggers.labels(outcome).observe(state.flags)
        if state.first_help_ordinal is not None:
            m.time_to_first_help.labels(outcome).observe(state.first_help_ordinal)
        m.active_episodes.set(len(self.sessions))
        log.info("episode closed", extra={"robot_id": session.robot_id, "episode_id": session.episode_id,
                                          "outcome": outcome, "steps": state.steps, "flags": state.flags})
        return state
