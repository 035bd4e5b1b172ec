"""Every check of what a robot or an operator sends the desk, in one place (docs/desk.md, the
`requests` table): types, lengths, the JPEG magic, sizes, the decisions list. Each failure is an
InsightError naming the field, what was expected and what arrived; a size over its bound is a
TooLarge (HTTP 413), the rest are 400s. The store and the HTTP app both call these, so a request
that reaches the database has passed them.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import re
from dataclasses import dataclass
from typing import Any

from insight_client.desk_contract import (  # the bounds the robot's SDK checks too
    ANSWERS,
    DEFAULT_MAX_FRAME_BYTES,
    JPEG_MAGIC,
    MAX_DECISIONS,
    MAX_ID_CHARS,
    MAX_MODEL_VERSION_CHARS,
    MAX_NOTE_CHARS,
    MAX_REASON_CHARS,
    MAX_TASK_CHARS,
)
from insight_core.errors import InsightError

MAX_STEP = 2**31 - 1  # an INTEGER column on both databases
STATES = ("open", "answered")
REQUEST_ID = re.compile(r"[0-9a-f]{32}")
REQUEST_FIELDS = ("robot_id", "episode_id", "step", "probability", "reason", "task", "model_version",
                  "decisions", "frame_jpeg_b64")


class TooLarge(InsightError):
    """A body, a frame or a list over its bound (HTTP 413)."""


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def request_id(value: Any) -> str:
    if not isinstance(value, str) or not REQUEST_ID.fullmatch(value):
        raise InsightError("request_id", "32 lowercase hex characters (secrets.token_hex(16))", _short(value))
    return value


def text(field: str, value: Any, max_chars: int, *, empty_ok: bool) -> str:
    if not isinstance(value, str):
        raise InsightError(field, "a string", type(value).__name__)
    if not empty_ok and not value:
        raise InsightError(field, "a non-empty string", "''")
    if len(value) > max_chars:
        raise InsightError(field, f"at most {max_chars} characters", f"{len(value)} characters")
    if "\x00" in value:
        raise InsightError(field, "a string without NUL characters", _short(value))
    try:
        value.encode("utf-8")  # a lone surrogate (JSON's "\\udcff") is no text a database can store
    except UnicodeEncodeError as e:
        raise InsightError(field, "valid Unicode text (no lone surrogates)",
                           f"{value[e.start]!r} at character {e.start}") from None
    return value


def integer(field: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InsightError(field, "an integer", _short(value))
    if not lo <= value <= hi:
        raise InsightError(field, f"an integer in [{lo}, {hi}]", value)
    return value


def probability(field: str, value: Any) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InsightError(field, "a number in [0, 1] or null", _short(value))
    value = float(value)
    if not math.isfinite(value) or not 0.0 <= value <= 1.0:
        raise InsightError(field, "a number in [0, 1] or null", value)
    return value


def decisions(value: Any) -> list[list[Any]]:
    """`[[step, probability or null, help 0/1], ...]`, at most MAX_DECISIONS entries."""
    if not isinstance(value, list | tuple):
        raise InsightError("decisions", "a list of [step, probability or null, help 0/1]",
                           type(value).__name__)
    if len(value) > MAX_DECISIONS:
        raise TooLarge("decisions", f"at most {MAX_DECISIONS} entries", f"{len(value)} entries")
    out = []
    for i, entry in enumerate(value):
        field = f"decisions[{i}]"
        if not isinstance(entry, list | tuple) or len(entry) != 3:
            raise InsightError(field, "[step, probability or null, help 0/1]", _short(entry))
        step = integer(f"{field}[0]", entry[0], 0, MAX_STEP)
        p = probability(f"{field}[1]", entry[1])
        if isinstance(entry[2], bool | float) or entry[2] not in (0, 1):
            raise InsightError(f"{field}[2]", "0 or 1 (help)", _short(entry[2]))
        out.append([step, p, int(entry[2])])
    return out


def frame(value: Any, max_frame_bytes: int) -> bytes | None:
    """The frame of `frame_jpeg_b64` (base64 text, or null / absent): a JPEG of bounded size."""
    if value is None:
        return None
    if not isinstance(value, str):
        raise InsightError("frame_jpeg_b64", "base64 text of a JPEG, or null", type(value).__name__)
    if len(value) > 4 * ((max_frame_bytes + 2) // 3) + 4:
        raise TooLarge("frame_jpeg_b64", f"a JPEG of at most {max_frame_bytes} bytes",
                       f"about {len(value) * 3 // 4} bytes")
    try:
        data = base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError):
        raise InsightError("frame_jpeg_b64", "base64 text (RFC 4648, standard alphabet)",
                           _short(value)) from None
    return jpeg(data, max_frame_bytes)


def jpeg(data: bytes, max_frame_bytes: int) -> bytes:
    if len(data) > max_frame_bytes:
        raise TooLarge("frame_jpeg_b64", f"a JPEG of at most {max_frame_bytes} bytes", f"{len(data)} bytes")
    if not data.startswith(JPEG_MAGIC):
        raise InsightError("frame_jpeg_b64", "a JPEG (starting FF D8 FF)",
                           data[:3].hex(" ").upper() or "0 bytes")
    return data


@dataclass(frozen=True)
class NewRequest:
    """A help request as a robot raised it, checked."""

    request_id: str
    robot_id: str
    episode_id: str
    step: int
    probability: float | None
    reason: str
    task: str
    model_version: str
    decisions: list[list[Any]]
    frame: bytes | None

    @property
    def decisions_json(self) -> str:
        return json.dumps(self.decisions, separators=(",", ":"))


def new_request(rid: Any, body: Any, max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES) -> NewRequest:
    """The PUT body of /api/v1/requests/{rid}, checked field by field (unknown fields refused)."""
    rid = request_id(rid)
    if not isinstance(body, dict):
        raise InsightError("body", "a JSON object", type(body).__name__)
    unknown = sorted(set(body) - set(REQUEST_FIELDS))
    if unknown:
        raise InsightError(unknown[0], f"only the fields {list(REQUEST_FIELDS)}", _short(unknown[0]))
    for name in ("robot_id", "episode_id", "step", "reason"):
        if name not in body:
            raise InsightError(name, "present", "missing")
    return NewRequest(
        request_id=rid,
        robot_id=text("robot_id", body["robot_id"], MAX_ID_CHARS, empty_ok=False),
        episode_id=text("episode_id", body["episode_id"], MAX_ID_CHARS, empty_ok=False),
        step=integer("step", body["step"], 0, MAX_STEP),
        probability=probability("probability", body.get("probability")),
        reason=text("reason", body["reason"], MAX_REASON_CHARS, empty_ok=False),
        task=text("task", body.get("task", ""), MAX_TASK_CHARS, empty_ok=True),
        model_version=text("model_version", body.get("model_version", ""), MAX_MODEL_VERSION_CHARS,
                           empty_ok=True),
        decisions=decisions(body.get("decisions", [])),
        frame=frame(body.get("frame_jpeg_b64"), max_frame_bytes),
    )


def answer(body: Any) -> tuple[str, str]:
    """(answer, note) of an operator's POST .../answer body."""
    if not isinstance(body, dict):
        raise InsightError("body", "a JSON object", type(body).__name__)
    kind = body.get("answer")
    if kind not in ANSWERS:
        raise InsightError("answer", f"one of {list(ANSWERS)}", _short(kind))
    return kind, text("note", body.get("note", ""), MAX_NOTE_CHARS, empty_ok=True)


def operator_name(value: Any) -> str:
    return text("answered_by", value, MAX_ID_CHARS, empty_ok=False)


def state(value: Any) -> str:
    if value not in (*STATES, "all"):
        raise InsightError("state", "open, answered or all", _short(value))
    return value
