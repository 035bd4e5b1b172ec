"""Episode sessions: bounded in number, expired when idle, with per-episode bookkeeping.

A session counts scored steps and flags, remembers the first flagged step, the weak model's
running pooled episode logit, the running means a context model reads (`insight_core.context`),
and the last `retry_window` replies so that a retried step index
gets the same answer. The table is bounded twice: by count (the least recently used session is
evicted beyond) and by an estimate of the bytes its sessions hold (`session_bytes`: a fixed cost
per session and per kept reply, measured with tracemalloc, plus the ids and the task), evicting the
same way beyond the budget. Every pooling of `insight_core.models.pool_episode` is associative over
its own output (log-sum-exp, max, noisy-OR), so the running value is `pool([running, new])`.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from insight_core.context import StepContext
from insight_server.errors import DuplicateStep, OutOfOrderStep, SessionTooLarge, UnknownEpisode

# pool(running, new) -> new running value.
PoolFn = Callable[[float, float], float]

# Measured with tracemalloc (about 680 B per empty session, 350 B more for its step context once
# a step is observed, and 720 B per kept StepResult), rounded up: what one session costs besides
# its strings.
SESSION_BYTES = 1536
REPLY_BYTES = 1024


def session_bytes(robot_id: str, episode_id: str, task: str, retry_window: int) -> int:
    """The bytes a session is accounted for: fixed costs, its full retry window, its strings."""
    strings = len(robot_id.encode()) + len(episode_id.encode()) + len(task.encode())
    return SESSION_BYTES + retry_window * REPLY_BYTES + strings


@dataclass(frozen=True)
class EpisodeState:
    """A snapshot of an episode's bookkeeping (what replies carry)."""

    steps: int  # scored steps
    flags: int  # steps that asked for help
    first_help_step: int | None  # step_index of the first flag
    first_help_ordinal: int | None  # 1-based count of scored steps up to the first flag
    pooled_logit: float | None  # weak model: running pooled episode logit; else None


@dataclass
class Session:
    """One open episode. Callers hold `lock` while reading or changing it."""

    robot_id: str
    episode_id: str
    task: str
    retry_window: int
    last_seen: float
    steps: int = 0
    flags: int = 0
    first_help_step: int | None = None
    first_help_ordinal: int | None = None
    pooled_logit: float | None = None
    last_index: int | None = None
    replies: OrderedDict[int, tuple[bytes, Any]] = field(default_factory=OrderedDict)
    # The episode's steps so far, for a model with context across steps (kept for every model, so
    # a reload to one mid-episode reads the whole episode).
    context: StepContext = field(default_factory=StepContext)
    lock: threading.Lock = field(default_factory=threading.Lock)
    nbytes: int = 0  # accounted size (session_bytes), set by the table

    def replay(self, step_index: int, digest: bytes) -> Any | None:
        """The stored reply of an identical retry; None for a new step; raises otherwise."""
        if step_index in self.replies:
            stored_digest, reply = self.replies[step_index]
            if stored_digest != digest:
                raise DuplicateStep("step_index", "a new index, or a retry with the identical payload",
                                    f"{step_index} again with a different payload")
            return reply
        if self.last_index is not None and step_index <= self.last_index:
            raise OutOfOrderStep("step_index", f"> {self.last_index} (the last answered step) "
                                 f"or a retry of one of the last {self.retry_window}", step_index)
        return None

    def record(self, step_index: int, help_: bool, logit: float | None, pool: PoolFn | None) -> None:
        self.steps += 1
        if help_:
            self.flags += 1
            if self.first_help_step is None:
                self.first_help_step, self.first_help_ordinal = step_index, self.steps
        if pool is not None and logit is not None:
            self.pooled_logit = logit if self.pooled_logit is None else pool(self.pooled_logit, logit)
        self.last_index = step_index

    def remember(self, step_index: int, digest: bytes, reply: Any) -> None:
        self.replies[step_index] = (digest, reply)
        while len(self.replies) > self.retry_window:
            self.replies.popitem(last=False)

    def state(self) -> EpisodeState:
        return EpisodeState(self.steps, self.flags, self.first_help_step, self.first_help_ordinal,
                            self.pooled_logit)


class SessionTable:
    """Open sessions by (robot, episode), least recently used first; thread-safe."""

    def __init__(self, max_sessions: int, idle_s: float, retry_window: int,
                 on_close: Callable[[Session, str], None], clock: Callable[[], float] = time.monotonic,
                 max_bytes: int | None = None):
        self._max = max_sessions
        self._max_bytes = max_bytes  # budget of the accounted bytes of all sessions (None: none)
        self._bytes = 0
        self._idle_s = idle_s
        self._retry_window = retry_window
        self._on_close = on_close  # (session, outcome) for expired / evicted / ended sessions
        self._clock = clock
        self._sessions: OrderedDict[tuple[str, str], Session] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._sessions)

    @property
    def nbytes(self) -> int:
        """Accounted bytes of the open sessions."""
        return self._bytes

    def open(self, robot_id: str, episode_id: str, task: str = "") -> Session:
        """The session, created if new (evicting the least recently used one when full)."""
        closed: list[tuple[Session, str]] = []
        with self._lock:
            now = self._clock()
            closed += self._expire(now)
            key = (robot_id, episode_id)
            session = self._sessions.get(key)
            if session is None:
                cost = session_bytes(robot_id, episode_id, task, self._retry_window)
                if self._max_bytes is not None and cost > self._max_bytes:
                    raise SessionTooLarge("session", f"at most session_memory_bytes = {self._max_bytes} "
                                          "bytes (ids, task and retry window)", f"{cost} bytes")
                while self._sessions and (len(self._sessions) >= self._max or (
                        self._max_bytes is not None and self._bytes + cost > self._max_bytes)):
                    closed.append((self._pop_oldest(), "evicted"))
                session = Session(robot_id, episode_id, task, self._retry_window, now, nbytes=cost)
                self._sessions[key] = session
                self._bytes += cost
            session.last_seen = now
            self._sessions.move_to_end(key)
        for s, outcome in closed:
            self._on_close(s, outcome)
        return session

    def end(self, robot_id: str, episode_id: str) -> Session:
        """Remove and return the session (UnknownEpisode when there is none)."""
        with self._lock:
            closed = self._expire(self._clock())
            session = self._sessions.pop((robot_id, episode_id), None)
            if session is not None:
                self._bytes -= session.nbytes
        for s, outcome in closed:
            self._on_close(s, outcome)
        if session is None:
            raise UnknownEpisode("episode", "an open episode (started, or with a scored step, and "
                                 "not expired)", f"robot {robot_id!r} episode {episode_id!r}")
        return session

    def sweep(self) -> None:
        """Close the sessions idle for longer than the idle time."""
        with self._lock:
            closed = self._expire(self._clock())
        for s, outcome in closed:
            self._on_close(s, outcome)

    def _expire(self, now: float) -> list[tuple[Session, str]]:
        out = []
        while self._sessions:
            oldest = next(iter(self._sessions.values()))
            if now - oldest.last_seen <= self._idle_s:
                break
            out.append((self._pop_oldest(), "expired"))
        return out

    def _pop_oldest(self) -> Session:
        session = self._sessions.popitem(last=False)[1]
        self._bytes -= session.nbytes
        return session
