"""The scoring core both transports share: step + its episode_state -> features -> batcher ->
model -> decision -> the next episode_state -> metrics -> result. Transports only translate
messages and call `failure` on errors.

The core holds no episode: what a step needs of its episode's earlier steps arrives with it,
sealed (`insight_server.episode_state`), and its reply carries the state after it. Any worker of
any replica holding the same state key scores any step; a retry (same step, same state) gets the
same answer.
"""

from __future__ import annotations

import logging
import math
import secrets
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from insight_core.checkpoint import OUT_OF_RANGE_REASONS
from insight_core.context import StepContext
from insight_core.errors import InsightError
from insight_core.features import Features
from insight_core.models import pool_episode
from insight_core.scoring import Scorer
from insight_server.batcher import MicroBatcher
from insight_server.config import CoreConfig
from insight_server.episode_state import EpisodeState, PoolFn, StateKeys
from insight_server.errors import Failure, ModelFailure, NonFiniteScore, ShuttingDown, classify
from insight_server.model_holder import ModelHolder, ReloadResult
from insight_server.payload import StepInput, check_id, check_task, steps_features
from insight_server.prometheus import Metrics

log = logging.getLogger(__name__)

OUTCOMES = ("success", "failure", "unknown")
REASONS = ("model", "decode_failure", "fail_safe")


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
    episode: EpisodeState  # the episode after this step
    episode_state: bytes  # `episode` sealed: what the next step sends back
    server_seconds: float


@dataclass(frozen=True)
class EpisodeEnd:
    robot_id: str
    episode_id: str
    outcome: str  # one of OUTCOMES
    episode: EpisodeState


@dataclass
class _Pending:
    """A step on its way through the batcher; its features are set when its batch is prepared
    (`ScoringCore._prepare`, on the model thread)."""

    step: StepInput
    context: StepContext  # the episode's steps before it (what a context model reads)
    features: Features | None = None

    @property
    def tokens(self) -> int:
        return self.step.tokens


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
    """Batching, decisions, episode states and metrics around the serving model.

    `keys` signs and checks episode states; without them the core signs with a random key of its
    own (one process only: a restart or another worker cannot read its states)."""

    def __init__(self, models: ModelHolder, metrics: Metrics, config: CoreConfig | None = None,
                 keys: StateKeys | None = None):
        config = CoreConfig() if config is None else config
        self.models = models
        self.metrics = metrics
        self.config = config
        self.keys = keys or StateKeys(secrets.token_bytes(32))
        self.batcher = MicroBatcher(metrics, config.max_batch, config.max_queue, config.batch_wait_s,
                                    config.max_queue_per_robot, config.keep_warm_s, config.inline_gap_s,
                                    prepare=self._prepare)
        self.draining = False
        self.recorder = None  # an insight_server.recorder.Recorder when recording (--record DIR)
        for reason in OUT_OF_RANGE_REASONS:  # every series exists from the start, at 0
            metrics.out_of_range.labels(reason)
        metrics.serving.set(1)  # built around a loaded model

    def score_step(self, step: StepInput, transport: str, received: float,
                   timeout_s: float | None = None) -> StepResult:
        """Score one step (blocking caller); `received` is time.perf_counter() when it arrived."""
        scorer, pending, state, deadline = self._begin(step, timeout_s)
        try:
            logit = self.batcher.score(scorer, pending, deadline, step.robot_id)
        except ModelFailure:  # fail-safe help follows, or the failure is the answer
            if not self.config.fail_safe:
                raise
            logit = None
        return self._count(step, transport, self._decide(step, scorer, pending.features, state, logit,
                                                         received))

    async def score_step_async(self, step: StepInput, transport: str, received: float,
                               timeout_s: float | None = None) -> StepResult:
        """The same for the event loop: the model runs off the loop."""
        scorer, pending, state, deadline = self._begin(step, timeout_s)
        try:
            logit = await self.batcher.score_async(scorer, pending, deadline, step.robot_id)
        except ModelFailure:  # fail-safe help follows, or the failure is the answer
            if not self.config.fail_safe:
                raise
            logit = None
        return self._count(step, transport, self._decide(step, scorer, pending.features, state, logit,
                                                         received))

    async def score_steps_async(self, steps: Sequence[Any], transport: str, received: float,
                                timeout_s: float | None = None,
                                decode: Callable[[Any], StepInput] | None = None,
                                ) -> list[StepResult | Failure]:
        """Several steps of one call (ScoreSteps), queued together so that they share forward
        passes: one result per step, in order, each a `StepResult` or the `Failure` that refused
        it (counted as a refused unary step is); a refused step does not stop the others.

        `decode` turns each of `steps` into a `StepInput` (a transport's message decoder; its
        errors refuse that step alone); without it `steps` are StepInputs. The first step of each
        robot and episode in the call is scored, a later one refused (its episode_state would be
        the one the earlier step sent, not the one its reply returns). The whole call is refused
        (raised) only while draining or when it holds more than `max_steps_per_call` steps."""
        self._serving()
        self._check_call_size(len(steps))
        scorer = self.models.current
        deadline = self._deadline(timeout_s)
        out: list[StepResult | Failure | None] = [None] * len(steps)
        begun: list[tuple[int, StepInput, _Pending, EpisodeState]] = []
        work = []
        first: dict[tuple[str, str], int] = {}
        for i, raw in enumerate(steps):
            try:
                step = raw if decode is None else decode(raw)
                earlier = first.setdefault((step.robot_id, step.episode_id), i)
                if earlier != i:
                    raise InsightError(f"steps[{i}]", "at most one step per robot and episode in a call",
                                       f"a second step of robot {step.robot_id!r} episode "
                                       f"{step.episode_id!r} (the first is steps[{earlier}])")
                state = self._open(step)
                pending = _Pending(step, state.context())
                work.append((scorer, pending, step.robot_id))
                begun.append((i, step, pending, state))
            except Exception as e:  # classified and counted, as a unary refusal is
                out[i] = self.failure(e)
        logits = await self.batcher.score_many_async(work, deadline)
        for (i, step, pending, state), logit in zip(begun, logits, strict=True):
            if isinstance(logit, ModelFailure) and self.config.fail_safe:
                logit = None  # fail-safe help follows
            if isinstance(logit, Exception):  # overloaded, expired, the model's failure
                out[i] = self.failure(logit)
                continue
            try:
                out[i] = self._count(step, transport, self._decide(step, scorer, pending.features, state,
                                                                   logit, received))
            except Exception as e:  # a non-finite score without the fail-safe
                out[i] = self.failure(e)
        return out  # type: ignore[return-value] - every entry is set above

    def _check_call_size(self, n: int) -> None:
        """Refuse a ScoreSteps call of more than `max_steps_per_call` steps (before decoding any)."""
        if n > self.config.max_steps_per_call:
            raise InsightError("steps", f"at most {self.config.max_steps_per_call} steps per call",
                               f"{n} steps")

    def _begin(self, step: StepInput, timeout_s: float | None):
        self._serving()
        state = self._open(step)
        return self.models.current, _Pending(step, state.context()), state, self._deadline(timeout_s)

    def _serving(self) -> None:
        if self.draining:
            raise ShuttingDown("server: expected to be serving, got draining (shutting down)")

    def _open(self, step: StepInput) -> EpisodeState:
        """The step's episode state (checked): the features come with its batch (`_prepare`)."""
        return self.keys.open(step.episode_state, step.robot_id, step.episode_id, step.step_index)

    @staticmethod
    def _prepare(scorer: Scorer, pending: Sequence[_Pending]) -> list[np.ndarray | Exception]:
        """The batcher's `prepare`: the features of a batch's steps in one pass (validated: a
        refused payload's InsightError in its place), kept on each step for its decision, and
        the model's input of each."""
        out: list[np.ndarray | Exception] = []
        for p, feats in zip(pending, steps_features([p.step for p in pending], scorer.contract), strict=True):
            if isinstance(feats, Exception):
                out.append(feats)
                continue
            p.features = feats
            out.append(scorer.model_input(feats.values, p.context))
        return out

    def _deadline(self, timeout_s: float | None) -> float:
        # The client's deadline when it is shorter; a call without one (or a long-lived stream,
        # whose deadline covers the whole stream) waits at most request_timeout_s per step.
        budget = self.config.request_timeout_s if timeout_s is None else min(timeout_s,
                                                                              self.config.request_timeout_s)
        return time.monotonic() + budget

    def _decide(self, step: StepInput, scorer: Scorer, feats, state: EpisodeState,
                logit: float | None, received: float) -> StepResult:
        """The decision for a scored step (logit None: the model failed, fail-safe help) and the
        episode's state after it."""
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
        if state.steps == 0:
            self.metrics.episodes_started.inc()
        after = state.after(step.step_index, help_, None if math.isnan(logit) else logit,
                            pool_fn(scorer), feats.values)
        result = StepResult(
            step.robot_id, step.episode_id, step.step_index, _sigmoid(logit), logit, help_, reason,
            scorer.meta.threshold.value, scorer.meta.threshold.applies_to, scorer.version,
            feats.approximate, after, self.keys.seal(after, step.robot_id, step.episode_id),
            time.perf_counter() - received)
        if self.recorder is not None:  # a queue put: never blocks scoring
            self.recorder.record_step(step, feats.values, result, scorer.contract, step.digest())
        return result

    def _count(self, step: StepInput, transport: str, result: StepResult) -> StepResult:
        self.metrics.steps_scored.labels(transport).inc()
        self.metrics.count_robot_step(step.robot_id, result.help)
        if result.help:
            self.metrics.help_triggers.labels(result.reason).inc()
        self.metrics.score_duration.labels(transport).observe(result.server_seconds)
        for cause, n in step.client_fail_safes:  # the robot's own fail-safes: counted once accepted
            self.metrics.client_fail_safes.labels(cause).inc(n)
        return result

    def start_episode(self, robot_id: str, episode_id: str, task: str = "") -> tuple[EpisodeState, bytes]:
        """The empty episode and its sealed state (step 0 may send it, or none)."""
        check_id(robot_id, "robot_id")
        check_id(episode_id, "episode_id")
        check_task(task)
        state = EpisodeState()
        return state, self.keys.seal(state, robot_id, episode_id)

    def end_episode(self, robot_id: str, episode_id: str, outcome: str = "unknown",
                    episode_state: bytes = b"") -> EpisodeEnd:
        """The episode's summary from its last state; counts its outcome metrics."""
        check_id(robot_id, "robot_id")
        check_id(episode_id, "episode_id")
        if outcome not in OUTCOMES:
            raise InsightError("outcome", f"one of {list(OUTCOMES)}", outcome)
        state = self.keys.open(episode_state, robot_id, episode_id, None)
        m = self.metrics
        m.episodes.labels(outcome).inc()
        m.episode_triggers.labels(outcome).observe(state.flags)
        if state.first_help_ordinal is not None:
            m.time_to_first_help.labels(outcome).observe(state.first_help_ordinal)
        log.info("episode ended", extra={"robot_id": robot_id, "episode_id": episode_id,
                                         "outcome": outcome, "steps": state.steps, "flags": state.flags})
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

    def drain(self) -> None:
        """Refuse new steps from now on (UNAVAILABLE)."""
        self.draining = True
        self.metrics.serving.set(0)

    def close(self) -> None:
        """Score what is queued and stop the batcher."""
        self.drain()
        self.batcher.stop()
