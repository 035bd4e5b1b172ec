"""What a control loop gets back: a `HelpDecision`, from the sidecar or from the fail-safe policy.

Every client (`HelpClient`, `AsyncHelpClient`, `ZenohHelpClient`) turns each step into exactly
one `HelpDecision`. When the sidecar answers, the decision is its reply. When it cannot answer in
time or at all (nothing listening, deadline exceeded, overloaded, draining, an internal error), the
client's `FailSafe` policy decides instead: `ask_for_help` (default: withhold the chunk) or
`proceed` (by explicit choice). Such a decision says so: `scored=False`, `reason="fail_safe"`,
`source="client"`, no probability, and the status that caused it in `error`.

A request the sidecar *refused* (INVALID_ARGUMENT, UNAUTHENTICATED, FAILED_PRECONDITION, an
episode_state it cannot read, ...) is never a reason to proceed either: the decision is help with
`reason="rejected"`, `scored=False`, `source="sidecar"` and the status in `error`, logged once per
cause and counted in the client's `Rejections`. With `strict=True` (for development) a refusal
raises `RequestRejected` instead.

`decide()` therefore never raises for anything the sidecar answers, or fails to answer.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

from insight_client.episodes import EpisodeStates
from insight_client.proto.insight.v1 import help_pb2 as pb

log = logging.getLogger(__name__)

FailSafe = Literal["ask_for_help", "proceed"]
FAIL_SAFES: tuple[str, ...] = ("ask_for_help", "proceed")

# Half of a 10 Hz control period: the sidecar answers in about 5-10 ms (p99) on loopback.
DEFAULT_DEADLINE_S = 0.05

# Status codes that mean "could not answer in time or at all": the fail-safe decides.
UNANSWERED_CODES = frozenset({"UNAVAILABLE", "DEADLINE_EXCEEDED", "RESOURCE_EXHAUSTED", "CANCELLED",
                              "INTERNAL", "UNKNOWN", "ABORTED"})

# The causes a client reports in `StepRequest.client_fail_safes` (and the sidecar's
# insight_client_fail_safes_total{reason} label values): the gRPC status code names, and "other"
# for anything else, so that no client can grow the sidecar's label sets.
CLIENT_FAIL_SAFE_CAUSES: tuple[str, ...] = (
    "CANCELLED", "UNKNOWN", "INVALID_ARGUMENT", "DEADLINE_EXCEEDED", "NOT_FOUND", "ALREADY_EXISTS",
    "PERMISSION_DENIED", "RESOURCE_EXHAUSTED", "FAILED_PRECONDITION", "ABORTED", "OUT_OF_RANGE",
    "UNIMPLEMENTED", "INTERNAL", "UNAVAILABLE", "DATA_LOSS", "UNAUTHENTICATED", "other")
# At most this many per cause and request (the sidecar refuses more); a larger backlog goes out
# over the next requests.
MAX_CLIENT_FAIL_SAFE_COUNT = 1_000_000
MAX_CLIENT_FAIL_SAFE_ENTRIES = 32


def fail_safe_cause(code: str) -> str:
    """A status code as a reported cause: itself when known, else "other"."""
    return code if code in CLIENT_FAIL_SAFE_CAUSES else "other"


class ClientFailSafes:
    """The client's fail-safe and refused decisions by cause, and those the sidecar has not yet
    been told of.

    `counts` is this process's tally of fail-safe decisions (`reason="fail_safe"`) by cause
    (refusals are in `Rejections`). `pending` holds both kinds not yet reported: `attach` moves them
    onto an outgoing request, `restore` puts a request's back when it was not accepted (a refusal,
    a timeout: the sidecar counts a step's report only when it accepts the step). Moving rather than
    copying means concurrent requests (a client's streams share it) never report a decision twice.
    A reply lost after the sidecar accepted the step (a deadline hit on the way back) reports it
    again: at least once, not exactly once.
    """

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()
        self.pending: Counter[str] = Counter()
        self._lock = threading.Lock()

    def note(self, code: str, fail_safe: bool) -> None:
        cause = fail_safe_cause(code)
        with self._lock:
            if fail_safe:
                self.counts[cause] += 1
            self.pending[cause] += 1

    def attach(self, request: pb.StepRequest) -> None:
        del request.client_fail_safes[:]  # a request object sent again carries only new counts
        with self._lock:
            for cause in sorted(self.pending):
                n = min(self.pending[cause], MAX_CLIENT_FAIL_SAFE_COUNT)
                request.client_fail_safes.add(cause=cause, count=n)
                self.pending[cause] -= n
            self.pending = +self.pending  # drop zeros

    def restore(self, request: pb.StepRequest) -> None:
        with self._lock:
            for entry in request.client_fail_safes:
                self.pending[fail_safe_cause(entry.cause)] += entry.count
        del request.client_fail_safes[:]  # not sent again with this object

    @property
    def total(self) -> int:
        return sum(self.counts.values())


_REASONS = {pb.REASON_MODEL: "model", pb.REASON_DECODE_FAILURE: "decode_failure",
            pb.REASON_FAIL_SAFE: "fail_safe"}


class RequestRejected(ValueError):
    """The sidecar refused the request (raised by `decide` only with `strict=True`)."""

    def __init__(self, code: str, message: str):
        self.code, self.message = code, message
        super().__init__(f"{code}: {message}")


class Rejections:
    """A client's tally of refused steps by (status code, field), each cause logged once."""

    def __init__(self) -> None:
        self.counts: Counter[tuple[str, str]] = Counter()
        self._lock = threading.Lock()

    def note(self, code: str, message: str) -> None:
        cause = (code, message.split(":", 1)[0])  # the field the message names
        with self._lock:
            self.counts[cause] += 1
            first = self.counts[cause] == 1
        if first:
            log.warning("the sidecar refused a step: asking for help (logged once per cause)",
                        extra={"code": code, "error": message})

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def check_fail_safe(fail_safe: str) -> str:
    if fail_safe not in FAIL_SAFES:
        raise ValueError(f"fail_safe: expected one of {list(FAIL_SAFES)}, got {fail_safe!r}")
    return fail_safe


def check_deadline(deadline_s: float) -> float:
    if not (isinstance(deadline_s, int | float) and 0 < deadline_s < float("inf")):
        raise ValueError(f"deadline_s: expected a positive finite number of seconds, got {deadline_s!r}")
    return float(deadline_s)


def pick_deadline(default_s: float, override_s: float | None) -> float:
    """A call's deadline: its own (checked) or the client's."""
    return default_s if override_s is None else check_deadline(override_s)


@dataclass(frozen=True)
class HelpDecision:
    """One step's help decision."""

    help: bool  # ask for help: withhold this action chunk
    scored: bool  # True: the sidecar's model (or its decode-failure rule) decided; False: a fail-safe
    reason: str  # "model" | "decode_failure" | "fail_safe" | "rejected" (the sidecar refused the step)
    source: str  # "sidecar" (a reply or a refusal arrived) | "client" (the client's fail-safe: no reply)
    robot_id: str  # echo of the request
    episode_id: str  # echo of the request
    step_index: int  # echo of the request
    probability: float | None = None  # help probability; None when not scored
    logit: float | None = None  # the model's logit; None when not scored
    model_version: str = ""  # version of the model that scored; "" from the client's fail-safe
    error: str = ""  # why the fail-safe decided or the sidecar refused ("DEADLINE_EXCEEDED: ...")
    latency_s: float = 0.0  # client-side wall time of the call
    reply: pb.StepReply | None = None  # the raw reply, when one arrived

    @property
    def fail_safe(self) -> bool:
        return self.reason == "fail_safe"

    def as_dict(self) -> dict:
        """JSON-ready scalars (no raw reply)."""
        return {"help": self.help, "scored": self.scored, "reason": self.reason, "source": self.source,
                "probability": self.probability, "logit": self.logit,
                "model_version": self.model_version, "error": self.error}


def from_reply(reply: pb.StepReply, latency_s: float) -> HelpDecision:
    """The sidecar's answer (a server-side fail-safe stays `scored=False`).

    A reply that claims a model decision without a finite probability and logit is not one: it
    becomes a fail-safe help (never "proceed"), whatever the reply's `help` says.
    """
    reason = _REASONS.get(reply.reason, "fail_safe")
    if reason == "model" and not (math.isfinite(reply.probability) and math.isfinite(reply.logit)):
        return HelpDecision(
            help=True, scored=False, reason="fail_safe", source="sidecar", robot_id=reply.robot_id,
            episode_id=reply.episode_id, step_index=reply.step_index, model_version=reply.model_version,
            error=f"reply: expected a finite probability and logit, got {reply.probability} and "
                  f"{reply.logit}", latency_s=latency_s, reply=reply)
    scored = reason != "fail_safe"
    return HelpDecision(
        help=reply.help or reason != "model", scored=scored, reason=reason, source="sidecar",
        robot_id=reply.robot_id,
        episode_id=reply.episode_id, step_index=reply.step_index,
        probability=reply.probability if scored else None, logit=reply.logit if scored else None,
        model_version=reply.model_version, latency_s=latency_s, reply=reply)


def from_failure(request: pb.StepRequest, fail_safe: str, code: str, message: str,
                 latency_s: float, rejections: Rejections | None = None,
                 strict: bool = False) -> HelpDecision:
    """The fail-safe's decision for an unanswered step; help (reason `rejected`) for a refusal, or
    `RequestRejected` raised with `strict`."""
    if code not in UNANSWERED_CODES:
        if strict:
            raise RequestRejected(code, message)
        if rejections is not None:
            rejections.note(code, message)
        return HelpDecision(
            help=True, scored=False, reason="rejected", source="sidecar", robot_id=request.robot_id,
            episode_id=request.episode_id, step_index=request.step_index, error=f"{code}: {message}",
            latency_s=latency_s)
    return HelpDecision(
        # a step whose tokens failed to decode asks for help whatever the policy says
        help=fail_safe == "ask_for_help" or request.decode_failed,
        scored=False, reason="fail_safe", source="client",
        robot_id=request.robot_id, episode_id=request.episode_id, step_index=request.step_index,
        error=f"{code}: {message}", latency_s=latency_s)


class StepDecider:
    """What every client does around one step, written once: send the episode's state
    (`prepare`), turn the reply (`answered`) or the failure (`failed`) into one `HelpDecision`,
    and keep the state the next step sends. A client's streams share its decider."""

    def __init__(self, fail_safe: str = "ask_for_help", strict: bool = False,
                 episodes: EpisodeStates | None = None):
        self.fail_safe = check_fail_safe(fail_safe)
        self.strict = bool(strict)  # raise RequestRejected for a refusal (development)
        self.episodes = episodes or EpisodeStates()
        self.rejections = Rejections()
        self.reports = ClientFailSafes()  # fail-safes by cause, and what the sidecar is yet to hear

    @property
    def fail_safes(self) -> Counter[str]:
        """This client's fail-safe decisions by cause (the status code: DEADLINE_EXCEEDED, ...)."""
        return self.reports.counts

    def prepare(self, request: pb.StepRequest) -> None:
        self.episodes.fill(request)
        self.reports.attach(request)

    def accepted(self, request: pb.StepRequest, reply: pb.StepReply) -> None:
        """The sidecar answered: keep the episode's next state (the request's report was counted)."""
        self.episodes.learn(request, reply)

    def answered(self, request: pb.StepRequest, reply: pb.StepReply, latency_s: float) -> HelpDecision:
        self.accepted(request, reply)
        return from_reply(reply, latency_s)

    def unsent(self, request: pb.StepRequest) -> None:
        """The request was not accepted: its report goes out with the next one."""
        self.reports.restore(request)

    def failed(self, request: pb.StepRequest, code: str, message: str, latency_s: float) -> HelpDecision:
        self.reports.restore(request)
        self.reports.note(code, fail_safe=code in UNANSWERED_CODES)
        return from_failure(request, self.fail_safe, code, message, latency_s, self.rejections, self.strict)

    def prepare_all(self, requests: Sequence[pb.StepRequest]) -> None:
        for request in requests:
            self.prepare(request)

    def failed_all(self, requests: Sequence[pb.StepRequest], code: str, message: str,
                   latency_s: float) -> list[HelpDecision]:
        """A ScoreSteps call that failed as a whole: every step's own `failed` decision, counted."""
        return [self.failed(request, code, message, latency_s) for request in requests]

    def decide_results(self, requests: Sequence[pb.StepRequest], results: Sequence[pb.ScoreStepsResult],
                       latency_s: float) -> list[HelpDecision]:
        """A ScoreSteps call's results, one decision per request, in order: a reply as `answered`,
        an error entry as `failed` (a refusal is help, an unanswered step the fail-safe's)."""
        return [self.answered(request, reply, latency_s) if reply is not None
                else self.failed(request, code, message, latency_s)
                for request, reply, code, message in batch_entries(requests, results)]


def batch_entries(requests: Sequence[pb.StepRequest], results: Sequence[pb.ScoreStepsResult]
                  ) -> Iterator[tuple[pb.StepRequest, pb.StepReply | None, str, str]]:
    """Per request of a ScoreSteps call: (request, its reply, "", "") or (request, None, status
    code name, message). An entry that is missing, empty or the reply of another step (a
    sidecar's bug) is UNKNOWN: the fail-safe decides, and no state is learnt from it."""
    for i, request in enumerate(requests):
        entry = results[i] if i < len(results) else None
        kind = None if entry is None else entry.WhichOneof("result")
        if kind == "error":
            yield request, None, entry.error.code, entry.error.message
            continue
        key = (request.robot_id, request.episode_id, request.step_index)
        if kind == "reply" and (entry.reply.robot_id, entry.reply.episode_id, entry.reply.step_index) == key:
            yield request, entry.reply, "", ""
            continue
        got = "nothing" if kind is None else (f"the reply of {entry.reply.robot_id!r} "
                                              f"{entry.reply.episode_id!r} step {entry.reply.step_index}")
        yield request, None, "UNKNOWN", (f"results[{i}]: expected the reply of {key[0]!r} {key[1]!r} "
                                         f"step {key[2]}, got {got}")


class DecidingClient:
    """Base of the clients: `fail_safe` is their decider's, settable at run time."""

    decider: StepDecider

    @property
    def fail_safe(self) -> str:
        return self.decider.fail_safe

    @fail_safe.setter
    def fail_safe(self, value: str) -> None:
        self.decider.fail_safe = check_fail_safe(value)
