"""`DeskClient`: a robot raises a help request with the help desk (`insight desk`, docs/desk.md)
and waits for a person's answer, without ever blocking its control loop on the desk.

    desk = DeskClient("https://desk:8470", token=read_token("robot.token"), ca_file="ca.pem")
    request = desk.raise_help(decision, robot_id="arm-1", episode_id=ep, frame_jpeg=jpeg)  # at once
    answer = desk.wait_for_answer(request, timeout_s=60)  # or desk.poll_answer(request) at 10 Hz
    if answer is None: ...  # no answer yet: the robot stays stopped (and may raise again)

`raise_help` checks the request (bounds as the desk's), chooses its id (`secrets.token_hex(16)`)
and queues it; the client's sender thread PUTs it, retrying every `retry_s` until the desk
acknowledges it (201 created, or 200: the desk already holds it, a retry of a PUT whose reply was
lost). A desk that cannot be reached (refused, timed out, 5xx, 429) is counted in
`stats.unreachable` and retried; a desk that refuses the request (401 a bad token, 400, 409, 413)
marks it `rejected`, is counted in `stats.rejected`, logged once per cause and never retried
(the same bytes would be refused again). Neither reaches the control loop as an exception, and
neither is an answer: `wait_for_answer` and `poll_answer` return None for a request that was not
answered, whatever the reason, so the robot stays in its safe state.

Bounded everywhere: over `max_pending` unacknowledged requests, or over `max_pending_bytes` of
their frames and decisions, a new one is dropped (`stats.dropped`, state `dropped`) rather than
queued; one request that keeps failing (a desk answering 5xx to it) never holds up the others (the
sender rotates the queue: each attempt goes to the next pending request). At most `max_watched`
requests are polled for `poll_answer` (over it the longest-watched is no longer polled, counted in
`stats.unwatched`; asking about it again watches it again); `forget(request)` stops watching
(and sending) a request the robot no longer cares about. A desk that refuses a long poll as
overloaded (503 naming `wait_s`: too many waiters) is asked with plain polls (`wait_s=0`, every
`retry_s`) for a while. A reply whose `request_id` is not the request's is not taken (counted as
unreachable). Only the standard library is used (http.client, ssl, threading, json), so any
robot's Python can carry it.
"""

from __future__ import annotations

import base64
import http.client
import json
import logging
import math
import secrets
import ssl
import threading
import time
import urllib.parse
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

from insight_client.decision import HelpDecision
from insight_client.desk_contract import (  # the desk's bounds, checked here at raise time
    ANSWERS,
    DEFAULT_MAX_FRAME_BYTES,
    JPEG_MAGIC,
    MAX_DECISIONS,
    MAX_ID_CHARS,
    MAX_MODEL_VERSION_CHARS,
    MAX_REASON_CHARS,
    MAX_TASK_CHARS,
    MAX_WAIT_S,
)
from insight_core.errors import InsightError

log = logging.getLogger(__name__)

# Statuses that mean "try again later", not "refused".
_RETRY_STATUSES = frozenset({408, 425, 429, 500, 502, 503, 504})
PLAIN_POLL_S = 30.0  # after a long poll refused as overloaded: plain polls only, this long
REQUEST_OVERHEAD_BYTES = 1024  # a request's ids, task and JSON, over its frame and decisions
DECISION_BYTES = 48  # one [step, probability, help] entry as JSON, at most


@dataclass(frozen=True)
class DeskAnswer:
    """A person's answer to a help request."""

    answer: str  # "take_over" | "resume" | "abort"
    note: str  # the operator's note ("" when none)
    answered_by: str  # the operator's name
    answered_at: float  # Unix seconds, the desk's clock


@dataclass
class DeskStats:
    """What a client did, counted since it started (`DeskClient.stats` returns a copy)."""

    raised: int = 0  # requests queued by raise_help
    acknowledged: int = 0  # requests the desk holds (201 or 200)
    retries: int = 0  # PUT attempts after a request's first
    unreachable: int = 0  # attempts (PUT or answer poll) that got no usable reply: refused, timeout, 5xx
    rejected: int = 0  # requests the desk refused (bad token, bad request, conflict, too large)
    dropped: int = 0  # requests not queued: over max_pending or max_pending_bytes
    answered: int = 0  # answers received
    unwatched: int = 0  # requests no longer polled for poll_answer: over max_watched
    plain_polls: int = 0  # long polls refused as overloaded (503 wait_s): plain polls for a while


class DeskRequest:
    """One help request as the robot sees it; `state` says where it is:
    `pending` (queued, not yet acknowledged), `acknowledged`, `answered`, `rejected` (the desk
    refused it; `error` says why), `dropped` (over max_pending) or `closed` (the client closed
    before the desk acknowledged it)."""

    def __init__(self, request_id: str, robot_id: str, episode_id: str, step: int, body: dict):
        self.request_id, self.robot_id, self.episode_id, self.step = request_id, robot_id, episode_id, step
        self.state = "pending"
        self.error = ""
        self.answer: DeskAnswer | None = None
        self.attempts = 0
        self._body = body
        frame = body.get("frame_jpeg")
        # what it holds in memory while pending (frame as base64, decisions as JSON), at most
        self.size = (REQUEST_OVERHEAD_BYTES + (len(frame) * 4 // 3 if frame else 0)
                     + DECISION_BYTES * len(body.get("decisions") or ()))
        self._encoded: bytes | None = None  # built once, on the sender thread: every retry sends these bytes
        self._settled = threading.Event()  # acknowledged, rejected, dropped or closed
        self._answered = threading.Event()

    @property
    def acknowledged(self) -> bool:
        return self.state in ("acknowledged", "answered")

    def encoded(self) -> bytes:
        if self._encoded is None:
            body = dict(self._body)
            frame = body.pop("frame_jpeg", None)
            if frame is not None:
                body["frame_jpeg_b64"] = base64.b64encode(frame).decode("ascii")
            self._encoded = json.dumps(body, separators=(",", ":")).encode()
            self._body = {}
        return self._encoded

    def __repr__(self) -> str:
        return (f"DeskRequest({self.request_id}, robot {self.robot_id!r}, episode {self.episode_id!r}, "
                f"step {self.step}, {self.state})")


def _text(name: str, value: object, limit: int, *, empty: bool) -> str:
    if not isinstance(value, str) or len(value) > limit or (not empty and not value):
        what = "a string" if empty else "a non-empty string"
        got = f"{len(value)} characters" if isinstance(value, str) and value else repr(value)[:80]
        raise InsightError(name, f"{what} of at most {limit} characters", got)
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as e:  # a lone surrogate: the desk cannot store it (nor JSON carry it)
        raise InsightError(name, "text that encodes as UTF-8 (no lone surrogates)",
                           f"{value[e.start]!r} at character {e.start}") from None
    return value


def _decisions(decisions: Iterable[Sequence]) -> list[list]:
    """`[[step, probability or None, help 0/1], ...]`, checked (the desk refuses anything else)."""
    out = []
    for n, entry in enumerate(decisions):
        if n >= MAX_DECISIONS:
            raise InsightError("decisions", f"at most {MAX_DECISIONS} entries (the episode's latest)",
                               "more")
        try:
            step, prob, help_ = entry
        except (TypeError, ValueError):
            raise InsightError(f"decisions[{n}]", "[step, probability or None, help 0/1]",
                               repr(entry)[:80]) from None
        if isinstance(step, bool) or not isinstance(step, int) or step < 0:
            raise InsightError(f"decisions[{n}].step", "an integer >= 0", repr(step))
        if prob is not None and not (isinstance(prob, int | float) and math.isfinite(prob)
                                     and 0 <= prob <= 1):
            raise InsightError(f"decisions[{n}].probability", "a number in [0, 1] or None", repr(prob))
        if help_ not in (0, 1) or isinstance(help_, float):
            raise InsightError(f"decisions[{n}].help", "0, 1, True or False", repr(help_))
        out.append([step, None if prob is None else float(prob), int(help_)])
    return out


def check_frame(frame_jpeg: object, max_bytes: int = DEFAULT_MAX_FRAME_BYTES) -> bytes:
    """A JPEG of at most `max_bytes`, or InsightError naming `frame_jpeg`."""
    if not isinstance(frame_jpeg, bytes | bytearray | memoryview):
        raise InsightError("frame_jpeg", "JPEG bytes or None", type(frame_jpeg).__name__)
    frame = bytes(frame_jpeg)
    if len(frame) > max_bytes:
        raise InsightError("frame_jpeg", f"a JPEG of at most {max_bytes} bytes", f"{len(frame)} bytes")
    if not frame.startswith(JPEG_MAGIC):
        raise InsightError("frame_jpeg", "a JPEG (it starts with FF D8 FF)", frame[:4].hex(" ") or "0 bytes")
    return frame


def request_body(decision: HelpDecision, robot_id: str, episode_id: str, task: str, model_version: str,
                 decisions: Iterable[Sequence], frame_jpeg: bytes | None, max_frame_bytes: int) -> dict:
    """The PUT body's fields (the frame still as bytes), checked against the desk's bounds."""
    if not isinstance(decision, HelpDecision):
        raise InsightError("decision", "a HelpDecision", type(decision).__name__)
    if not decision.help:
        raise InsightError("decision.help", "True (a decision that asks for help)", False)
    step = decision.step_index
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise InsightError("decision.step_index", "an integer >= 0", repr(step))
    prob = decision.probability
    if prob is not None and not (math.isfinite(prob) and 0 <= prob <= 1):
        prob = None  # not a probability the desk could plot: sent as a fail-safe's
    return {"robot_id": _text("robot_id", robot_id, MAX_ID_CHARS, empty=False),
            "episode_id": _text("episode_id", episode_id, MAX_ID_CHARS, empty=False),
            "step": step, "probability": None if prob is None else float(prob),
            "reason": _text("decision.reason", decision.reason or "unknown", MAX_REASON_CHARS, empty=False),
            "task": _text("task", task, MAX_TASK_CHARS, empty=True),
            "model_version": _text("model_version", model_version, MAX_MODEL_VERSION_CHARS, empty=True),
            "decisions": _decisions(decisions),
            "frame_jpeg": None if frame_jpeg is None else check_frame(frame_jpeg, max_frame_bytes)}


class _Reply:
    """An HTTP reply: status and parsed JSON (None when the body was not JSON)."""

    def __init__(self, status: int, raw: bytes):
        self.status = status
        try:
            self.json = json.loads(raw) if raw else None
        except ValueError:
            self.json = None
        self.raw = raw
        self.retry = False  # a "try again later" status (_RETRY_STATUSES)

    def field(self) -> str:
        """The error's field ("" when none)."""
        got = self.json.get("error") if isinstance(self.json, dict) else None
        return str(got.get("field", "")) if isinstance(got, dict) else ""

    def names(self, request_id: str) -> bool:
        """The reply's body names `request_id` (a reply about another request is not taken)."""
        return isinstance(self.json, dict) and self.json.get("request_id") == request_id

    def error(self) -> str:
        got = self.json.get("error") if isinstance(self.json, dict) else None
        detail = json.dumps(got) if got is not None else self.raw[:200].decode(errors="replace")
        return f"HTTP {self.status}: {detail}"


class DeskClient:
    """The robot's side of the desk (module docstring). Thread-safe; `close()` when done."""

    def __init__(self, url: str, token: str | None = None, ca_file: str | None = None,
                 timeout_s: float = 2.0, retry_s: float = 0.5, max_pending: int = 1024,
                 max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES, max_pending_bytes: int = 64 * 2**20,
                 max_watched: int = 256):
        parts = urllib.parse.urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise InsightError("url", "http://HOST:PORT or https://HOST:PORT (the desk)", url)
        for name, v in (("timeout_s", timeout_s), ("retry_s", retry_s)):
            if not (isinstance(v, int | float) and 0 < v < math.inf):
                raise InsightError(name, "a positive finite number of seconds", repr(v))
        for name, v in (("max_pending", max_pending), ("max_pending_bytes", max_pending_bytes),
                        ("max_watched", max_watched)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InsightError(name, "an integer >= 1", repr(v))
        if token is not None and (not isinstance(token, str) or not token or any(c.isspace() for c in token)):
            raise InsightError("token", "a non-empty token without spaces, or None", "something else")
        self.url, self.timeout_s, self.retry_s = url, float(timeout_s), float(retry_s)
        self.max_pending, self.max_frame_bytes = max_pending, max_frame_bytes
        self.max_pending_bytes, self.max_watched = max_pending_bytes, max_watched
        self._https = parts.scheme == "https"
        self._host, self._port = parts.hostname, parts.port or (443 if self._https else 80)
        self._prefix = parts.path.rstrip("/")
        self._ssl = ssl.create_default_context(cafile=ca_file) if self._https else None
        if ca_file is not None and not self._https:
            raise InsightError("ca_file", "an https:// url (the CA verifies the desk's TLS certificate)", url)
        self._headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if token is not None:
            self._headers["Authorization"] = f"Bearer {token}"
        self._stats = DeskStats()
        self._causes: set[str] = set()  # logged once each
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._pending: deque[DeskRequest] = deque()  # unacknowledged; the next attempt's first
        self._pending_bytes = 0  # their sizes (DeskRequest.size)
        self._watched: dict[str, DeskRequest] = {}  # polled for poll_answer, longest-watched first
        self._plain_until = -math.inf  # monotonic time until which answer polls are plain (wait_s=0)
        self._closed = threading.Event()
        self._sender = threading.Thread(target=self._send_loop, name="desk-sender", daemon=True)
        self._watcher = threading.Thread(target=self._watch_loop, name="desk-watcher", daemon=True)
        self._sender.start()
        self._watcher.start()

    # -- the control loop's calls ---------------------------------------------------------------

    @property
    def stats(self) -> DeskStats:
        with self._lock:
            return replace(self._stats)

    def raise_help(self, decision: HelpDecision, *, robot_id: str | None = None,
                   episode_id: str | None = None, task: str = "", model_version: str | None = None,
                   decisions: Iterable[Sequence] = (),
                   frame_jpeg: bytes | None = None) -> DeskRequest:
        """Queue a help request for `decision`'s step and return it at once (never blocks on the
        desk). `robot_id`, `episode_id` and `model_version` default to the decision's. Bad input
        (an over-long id, a frame that is no JPEG or over the desk's bound, a decision that is not
        help) raises InsightError naming the field: that is the caller's bug, not the desk's."""
        body = request_body(decision, decision.robot_id if robot_id is None else robot_id,
                            decision.episode_id if episode_id is None else episode_id, task,
                            decision.model_version if model_version is None else model_version,
                            decisions, frame_jpeg, self.max_frame_bytes)
        request = DeskRequest(secrets.token_hex(16), body["robot_id"], body["episode_id"], body["step"], body)
        with self._wake:
            if self._closed.is_set():
                self._settle(request, "closed", "the client is closed")
            elif self._queue(request):
                self._stats.raised += 1
        return request

    def forget(self, request: DeskRequest) -> None:
        """Stop polling `request` for `poll_answer`, and stop sending it if the desk has not yet
        acknowledged it (it is then `closed`): the robot no longer waits for its answer (the
        episode ended). An answer that already arrived stays in `request.answer`."""
        with self._wake:
            self._watched.pop(request.request_id, None)
            if request.state == "pending" and self._unqueue(request):
                self._settle(request, "closed", "forgotten before the desk acknowledged it")

    def poll_answer(self, request: DeskRequest) -> DeskAnswer | None:
        """The answer if it has arrived, else None; never blocks (the client's watcher thread
        polls the desk for the requests asked about here)."""
        if request.answer is None and request.state in ("pending", "acknowledged"):
            with self._wake:
                if request.request_id not in self._watched:
                    while len(self._watched) >= self.max_watched:  # the longest-watched: likeliest abandoned
                        self._watched.pop(next(iter(self._watched)))
                        self._stats.unwatched += 1
                        self._note_cause("no longer polled", f"over max_watched ({self.max_watched})")
                    self._watched[request.request_id] = request
                    self._wake.notify_all()
        return request.answer

    def wait_for_answer(self, request: DeskRequest, timeout_s: float) -> DeskAnswer | None:
        """The answer, waiting up to `timeout_s` (long polls of at most 30 s on this thread);
        None when none came in time, or the request cannot be answered (rejected, dropped: see
        `request.state` and `request.error`): the robot stays stopped and may raise again."""
        if not (isinstance(timeout_s, int | float) and 0 <= timeout_s < math.inf):
            raise InsightError("timeout_s", "a finite number of seconds >= 0", repr(timeout_s))
        deadline = time.monotonic() + timeout_s
        while request.answer is None and not self._closed.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                break
            if not request.acknowledged:
                if request.state != "pending":  # rejected, dropped, closed: no answer will come
                    break
                request._settled.wait(left)
                continue
            wait_s, polled_at = min(left, MAX_WAIT_S), time.monotonic()
            reached = self._poll(request, wait_s)
            # unreachable, or "open" long before wait_s (a desk shutting down): pause, never spin
            if not reached or (request.answer is None and time.monotonic() - polled_at < wait_s / 2):
                self._closed.wait(min(self.retry_s, max(deadline - time.monotonic(), 0)))
        return request.answer

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the background threads; requests not yet acknowledged stay unanswered (`closed`)."""
        with self._wake:
            self._closed.set()
            self._wake.notify_all()
        for t in (self._sender, self._watcher):
            if t is not threading.current_thread():
                t.join(timeout_s)
        with self._wake:
            while self._pending:
                request = self._pending[0]
                self._unqueue(request)
                self._settle(request, "closed", "closed before the desk acknowledged it")

    def __enter__(self) -> DeskClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- HTTP ----------------------------------------------------------------------------------

    def _call(self, method: str, path: str, body: bytes | None, timeout_s: float) -> _Reply | None:
        """One request; None when the desk could not be reached (counted in `unreachable`), a
        reply with `retry` set when it answered "try again later" (5xx, 429: also counted)."""
        cls = http.client.HTTPSConnection if self._https else http.client.HTTPConnection
        kwargs = {"context": self._ssl} if self._https else {}
        conn = cls(self._host, self._port, timeout=timeout_s, **kwargs)
        try:
            conn.request(method, self._prefix + path, body=body, headers=self._headers)
            resp = conn.getresponse()
            reply = _Reply(resp.status, resp.read())
        except (OSError, http.client.HTTPException) as e:  # refused, reset, timeout, TLS, a cut reply
            self._unreachable(f"{type(e).__name__}: {e}")
            return None
        finally:
            conn.close()
        if reply.status in _RETRY_STATUSES:
            self._unreachable(reply.error())
            reply.retry = True
        return reply

    def _unreachable(self, why: str) -> None:
        with self._lock:
            self._stats.unreachable += 1
            self._note_cause("unreachable", why.split(":", 1)[0])

    def _note_cause(self, kind: str, cause: str) -> None:
        """Log a cause once (callers hold the lock)."""
        if (kind, cause) not in self._causes:
            self._causes.add((kind, cause))
            log.warning("help desk: %s (%s; logged once per cause, counted in DeskClient.stats)", kind, cause,
                        extra={"desk": self.url})

    def _settle(self, request: DeskRequest, state: str, error: str = "") -> None:
        request.state, request.error = state, error
        request._settled.set()

    def _queue(self, request: DeskRequest) -> bool:
        """Queue `request` for the sender, or drop it over the bounds (callers hold the lock)."""
        if len(self._pending) >= self.max_pending:
            why = f"over max_pending ({self.max_pending}) unacknowledged"
        elif self._pending_bytes + request.size > self.max_pending_bytes:
            why = f"over max_pending_bytes ({self.max_pending_bytes}) of unacknowledged requests"
        else:
            self._pending.append(request)
            self._pending_bytes += request.size
            self._wake.notify_all()
            return True
        self._stats.dropped += 1
        self._settle(request, "dropped", why)
        self._note_cause("dropped", why.split(" (")[0])
        return False

    def _unqueue(self, request: DeskRequest) -> bool:
        """Take `request` off the queue; False when it was not on it (callers hold the lock)."""
        try:
            self._pending.remove(request)
        except ValueError:
            return False
        self._pending_bytes -= request.size
        return True

    # -- raising (the sender thread) ----------------------------------------------------------

    def _send_loop(self) -> None:
        while True:
            with self._wake:
                while not self._pending and not self._closed.is_set():
                    self._wake.wait()
                if self._closed.is_set():
                    return
                request = self._pending[0]
            if not self._put(request):  # not acknowledged nor refused: wait, then the NEXT request
                with self._wake:  # (one the desk keeps failing on never holds up the others)
                    if self._pending and self._pending[0] is request:
                        self._pending.rotate(-1)
                self._closed.wait(self.retry_s)

    def _put(self, request: DeskRequest) -> bool:
        """One PUT of a pending request; False when the desk could not be reached or answered
        "try again later" (or with a reply about another request)."""
        with self._lock:
            if request.attempts:
                self._stats.retries += 1
            request.attempts += 1
        reply = self._call("PUT", f"/api/v1/requests/{request.request_id}", request.encoded(), self.timeout_s)
        if reply is None or reply.retry:
            return False
        if reply.status in (200, 201) and not reply.names(request.request_id):
            self._unreachable(f"a reply about another request: {reply.error()}")
            return False
        with self._wake:
            if not self._unqueue(request):  # forgotten (or closed) meanwhile
                return True
            if reply.status in (200, 201):
                self._stats.acknowledged += 1
                self._settle(request, "acknowledged")
            else:
                self._stats.rejected += 1
                self._settle(request, "rejected", reply.error())
                self._note_cause("request refused", f"HTTP {reply.status}")
            self._wake.notify_all()
        return True

    # -- answers ------------------------------------------------------------------------------

    def _poll(self, request: DeskRequest, wait_s: float) -> bool:
        """One (long) poll for the answer; False when the desk could not be reached. A long poll
        the desk refuses as overloaded (503 naming wait_s) makes the next PLAIN_POLL_S of polls
        plain ones (wait_s=0)."""
        if time.monotonic() < self._plain_until:
            wait_s = 0.0
        reply = self._call("GET", f"/api/v1/requests/{request.request_id}/answer?wait_s={wait_s:.3f}", None,
                           wait_s + self.timeout_s)
        if reply is None:
            return False
        if reply.retry:
            if reply.status == 503 and reply.field() == "wait_s" and wait_s > 0:
                with self._lock:
                    self._plain_until = time.monotonic() + PLAIN_POLL_S
                    self._stats.plain_polls += 1
                    self._note_cause("long polls refused (too many waiters), polling plainly", "HTTP 503")
            return False
        body = reply.json if isinstance(reply.json, dict) else {}
        if reply.status == 200 and not reply.names(request.request_id):
            self._unreachable(f"an answer about another request: {reply.error()}")
            return False
        if reply.status == 200 and body.get("state") == "answered":
            self._answered(request, body)
        elif reply.status == 404:  # the desk lost it (a new database): raise it again, same id
            with self._wake:
                if request.state == "acknowledged":
                    request._settled.clear()
                    request.state = "pending"
                    if self._queue(request):  # within max_pending, or dropped like a new one
                        self._note_cause("request unknown to the desk, raised again", "HTTP 404")
        elif reply.status != 200:
            with self._lock:
                self._note_cause("answer poll refused", reply.error())
            return False
        return True

    def _answered(self, request: DeskRequest, body: dict) -> None:
        answer = body.get("answer")
        if answer not in ANSWERS:  # never taken as any answer, least of all "resume"
            with self._lock:
                self._note_cause("unknown answer from the desk", repr(answer)[:40])
            return
        at = body.get("answered_at")
        result = DeskAnswer(answer, str(body.get("note") or ""), str(body.get("answered_by") or ""),
                            float(at) if isinstance(at, int | float) else 0.0)
        with self._wake:
            if request.answer is None:
                request.answer, request.state = result, "answered"
                self._stats.answered += 1
                request._answered.set()
            self._watched.pop(request.request_id, None)

    def _watch_loop(self) -> None:
        """Poll the desk for the requests `poll_answer` asked about: a short long poll when one is
        watched, plain polls each `retry_s` when several are."""
        while True:
            with self._wake:
                while not self._watched and not self._closed.is_set():
                    self._wake.wait()
                if self._closed.is_set():
                    return
                watched = [r for r in self._watched.values() if r.answer is None]
                for r in list(self._watched.values()):
                    if r.answer is not None or r.state not in ("pending", "acknowledged"):
                        self._watched.pop(r.request_id)
            ready = [r for r in watched if r.state == "acknowledged"]
            if not ready:
                self._closed.wait(self.retry_s)
                continue
            wait_s, polled_at = (min(1.0, self.retry_s) if len(ready) == 1 else 0.0), time.monotonic()
            reached = all([self._poll(r, wait_s) for r in ready])
            if not reached or len(ready) > 1 or time.monotonic() - polled_at < wait_s / 2:
                self._closed.wait(self.retry_s)
