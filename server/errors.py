"""Service errors and the ONE mapping from any exception to a status code, reason and message.

Both transports call `classify` (through `ScoringCore.failure`, which also counts the reject):
gRPC aborts with the code, Zenoh answers an `Error` message with it. No traceback ever leaves.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from insight_core.errors import ContractMismatch, InsightError

log = logging.getLogger(__name__)


class OutOfOrderStep(InsightError):
    """A step index at or below the last one its episode_state has seen."""


class StateMissing(InsightError):
    """A step after step 0 (or an EndEpisode) without the episode_state of the previous reply."""


class StateInvalid(InsightError):
    """An episode_state that is not one a sidecar signed: edited, truncated, forged, another version."""


class StateUnknownKey(InsightError):
    """An episode_state signed with a key this sidecar does not hold (neither current nor previous)."""


class StateForeign(InsightError):
    """A valid episode_state of another robot or episode."""


class MessageTooLarge(InsightError):
    """A message over the configured size limit (gRPC's own limit answers the same status)."""


class Malformed(InsightError):
    """A request whose bytes are not the message the method takes."""


class Overloaded(Exception):
    """The scoring queue is full; the request is refused at once."""


class DeadlineExceeded(Exception):
    """The request's deadline passed before it was scored."""


class ShuttingDown(Exception):
    """The server is draining and takes no new work."""


class ModelFailure(Exception):
    """The model raised while scoring a batch (an internal error, or a fail-safe help)."""


class NonFiniteScore(ModelFailure):
    """The model returned NaN or +-inf for a step: never a decision (fail-safe help, or INTERNAL)."""


@dataclass(frozen=True)
class Failure:
    """How a failed request is answered."""

    code: str  # gRPC status code name, e.g. "INVALID_ARGUMENT"
    reason: str  # the `reason` label of insight_requests_rejected_total
    message: str  # for the client: "field: expected X, got Y"; never a traceback


# Most specific class first: (exception class, status code, reject reason).
_TABLE: tuple[tuple[type[BaseException], str, str], ...] = (
    (OutOfOrderStep, "FAILED_PRECONDITION", "out_of_order"),
    (StateMissing, "INVALID_ARGUMENT", "state_missing"),
    (StateInvalid, "INVALID_ARGUMENT", "state_invalid"),
    (StateUnknownKey, "INVALID_ARGUMENT", "state_unknown_key"),
    (StateForeign, "INVALID_ARGUMENT", "state_foreign"),
    (MessageTooLarge, "RESOURCE_EXHAUSTED", "too_large"),
    (ContractMismatch, "INVALID_ARGUMENT", "contract"),
    (Malformed, "INVALID_ARGUMENT", "malformed"),
    (InsightError, "INVALID_ARGUMENT", "invalid_argument"),
    (Overloaded, "RESOURCE_EXHAUSTED", "overload"),
    (DeadlineExceeded, "DEADLINE_EXCEEDED", "deadline"),
    (ShuttingDown, "UNAVAILABLE", "shutting_down"),
    (NonFiniteScore, "INTERNAL", "non_finite"),
)
# Longest client message: echoed input (a 100,000-dim shape, a huge id) must not overflow
# gRPC's 8 KiB metadata limit, or the client would see RESOURCE_EXHAUSTED instead of the refusal.
MAX_MESSAGE_CHARS = 512


def short(message: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """`message` cut to `limit` characters, saying how much was cut."""
    if len(message) <= limit:
        return message
    return f"{message[:limit - 40]}... [{len(message) - limit + 40} more characters]"

# Besides the table: INTERNAL, and the auth interceptor's refusals (server/security.py).
REJECT_REASONS = tuple(sorted({reason for _, _, reason in _TABLE} | {"internal", "unauthenticated",
                                                                      "admin_disabled"}))


def classify(exc: BaseException) -> Failure:
    """The status, reject reason and client message for `exc`."""
    for cls, code, reason in _TABLE:
        if isinstance(exc, cls):
            return Failure(code, reason, short(str(exc) or cls.__name__))
    log.error("internal error while serving a request", exc_info=exc)
    return Failure("INTERNAL", "internal", "internal error (details in the server log)")
