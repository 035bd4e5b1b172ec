"""What a control loop gets back: a `HelpDecision`, from the sidecar or from the fail-safe policy.

Every client (`HelpClient`, `AsyncHelpClient`, `ZenohHelpClient`) turns each step into exactly
one `HelpDecision`. When the sidecar answers, the decision is its reply. When it cannot answer in
time or at all (nothing listening, deadline exceeded, overloaded, draining, an internal error), the
client's `FailSafe` policy decides instead: `ask_for_help` (default: withhold the chunk) or
`proceed` (by explicit choice). Such a decision says so: `scored=False`, `reason="fail_safe"`,
`source="client"`, no probability, and the status that caused it in `error`.

A request the sidecar *refused* as malformed (INVALID_ARGUMENT, out-of-order step, ...) is a bug
in the caller, not an outage: it raises `RequestRejected` instead of being hidden by a fail-safe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from insight_client.proto.insight.v1 import help_pb2 as pb

FailSafe = Literal["ask_for_help", "proceed"]
FAIL_SAFES: tuple[str, ...] = ("ask_for_help", "proceed")

# Half of a 10 Hz control period: the sidecar answers in about 5-10 ms (p99) on loopback.
DEFAULT_DEADLINE_S = 0.05

# Status codes that mean "could not answer in time or at all": the fail-safe decides.
UNANSWERED_CODES = frozenset({"UNAVAILABLE", "DEADLINE_EXCEEDED", "RESOURCE_EXHAUSTED", "CANCELLED",
                              "INTERNAL", "UNKNOWN", "ABORTED"})

_REASONS = {pb.REASON_MODEL: "model", pb.REASON_DECODE_FAILURE: "decode_failure",
            pb.REASON_FAIL_SAFE: "fail_safe"}


class RequestRejected(ValueError):
    """The sidecar refused the request as malformed (a caller bug; never hidden by the fail-safe)."""

    def __init__(self, code: str, message: str):
        self.code, self.message = code, message
        super().__init__(f"{code}: {message}")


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
    reason: str  # "model" | "decode_failure" | "fail_safe"
    source: str  # "sidecar" (a reply arrived) | "client" (the client's fail-safe: no reply)
    robot_id: str  # echo of the request
    episode_id: str  # echo of the request
    step_index: int  # echo of the request
    probability: float | None = None  # help probability; None when not scored
    logit: float | None = None  # the model's logit; None when not scored
    model_version: str = ""  # version of the model that scored; "" from the client's fail-safe
    error: str = ""  # why the fail-safe decided ("DEADLINE_EXCEEDED: ..."); "" when answered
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
                 latency_s: float) -> HelpDecision:
    """The fail-safe's decision for an unanswered step; raises `RequestRejected` for a refusal."""
    if code not in UNANSWERED_CODES:
        raise RequestRejected(code, message)
    return HelpDecision(
        # a step whose tokens failed to decode asks for help whatever the policy says
        help=fail_safe == "ask_for_help" or request.decode_failed,
        scored=False, reason="fail_safe", source="client",
        robot_id=request.robot_id, episode_id=request.episode_id, step_index=request.step_index,
        error=f"{code}: {message}", latency_s=latency_s)
