"""`DeskGates`: what `HelpGatedPolicy` does with the help desk (docs/desk.md) when one is configured:
a help decision raises a request, and the reply tells the robot where it stands, what the person
answered, and whether it may run the chunk. Fail safe: nothing but a *resume* answer, or a step
that asks for no help while no request is unresolved, releases a chunk.

The state is one per episode, keyed by (robot_id, episode_id) and shared by every connection of
the policy server (`DeskGates`, held by the root `HelpGatedPolicy`): a robot that reconnects
mid-wait with the same episode id finds its request still open. Each connection holds a
`DeskGate` that remembers the key it last stepped. Per step of an episode, first match wins:

- the episode was answered *take_over* or *abort* (that answer went out in a reply): withheld
  (`insight_help` True) on every later step of the episode, nothing raised, the reply repeats the
  answer: *take_over*, a person drives and the policy's chunks are not run; *abort*, the episode
  is over. It ends with a new episode id on the connection, or `reset()`.
- its request's answer has arrived: this reply carries it and raises nothing. *resume* releases
  this one chunk (`insight_help` False, whatever the step's own decision); *take_over* and
  *abort* withhold it (and the episode stays withheld, above).
- its request is open (`pending`, `acknowledged`): withheld, whatever the step's decision.
- its request was refused or lost (`rejected`, `dropped`, `closed`; or it could not be raised,
  state `rejected` with "not raised: ..."): a help step raises a new request; any other step is
  withheld, `insight_desk_error` saying why.
- no request, or the last one was answered *resume* and delivered: a help step raises a request
  (withheld); any other step proceeds on its own decision.

A request carries the step's task, robot and episode id truncated to the desk's bounds
(`insight_client.desk_contract`: 256 characters of task, 128 of each id and of the model
version): a longer one never breaks the websocket. Any other request the SDK refuses (an id the
desk would not take: empty, a lone surrogate) is reported in `insight_desk_error` and withheld.

Bounded: an episode ends (its state dropped, its request forgotten by the DeskClient) when a
connection that stepped it steps another episode or is `reset()`. At most `max_episodes` are
held; a new one over the bound first evicts the least recently stepped episode with nothing
unresolved (no request, or *resume* delivered). Unresolved ones are never evicted (that would
turn an open request into "proceed"): when all are unresolved, the new episode's steps are
withheld with `insight_desk_error` saying so until one ends or resolves.

Fields added to every reply (scalars, as the chunk broker needs), describing the episode's latest
request: `insight_desk_request` (its id, "" when none), `insight_desk_state` ("", `pending`,
`acknowledged`, `answered`, `rejected`, `dropped`, `closed`), `insight_desk_answer` (`take_over`,
`resume`, `abort`, or "" until answered), `insight_desk_note`, `insight_desk_answered_by`,
`insight_desk_error` (why it was refused, dropped or not raised, or why the episode is not held).
The observation may carry `insight_frame_jpeg` (bytes: the robot's latest camera frame), sent with
a request it raises.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import OrderedDict, deque
from typing import Any

from insight_client.decision import HelpDecision
from insight_client.desk import DeskClient, DeskRequest
from insight_client.desk_contract import MAX_DECISIONS, MAX_ID_CHARS, MAX_MODEL_VERSION_CHARS, MAX_TASK_CHARS
from insight_core.errors import InsightError

log = logging.getLogger(__name__)

DESK_FIELDS = ("insight_desk_request", "insight_desk_state", "insight_desk_answer", "insight_desk_note",
               "insight_desk_answered_by", "insight_desk_error")
OPEN_STATES = ("pending", "acknowledged")
HALTING = ("take_over", "abort")  # answers after which the episode's chunks stay withheld
DEFAULT_MAX_EPISODES = 4096


class Episode:
    """One episode's desk state: its latest request and whether its answer went out."""

    def __init__(self) -> None:
        self.request: DeskRequest | None = None
        self.delivered = False  # the request's answer went out in a reply
        self.halted = ""  # "take_over" or "abort" once delivered: the episode stays withheld
        self.error = ""  # the last help step's request could not be raised: why
        self.decisions: deque[list] = deque(maxlen=MAX_DECISIONS)  # for the operator's plot

    @property
    def resolved(self) -> bool:
        """Nothing here may withhold a chunk: safe to forget."""
        return not self.halted and not self.error and (self.request is None or self.delivered)


class DeskGates:
    """Every episode's desk state for one DeskClient, shared by all connections (module docstring)."""

    def __init__(self, desk: DeskClient, max_episodes: int = DEFAULT_MAX_EPISODES):
        if isinstance(max_episodes, bool) or not isinstance(max_episodes, int) or max_episodes < 1:
            raise InsightError("max_episodes", "an integer >= 1", repr(max_episodes))
        self.desk, self.max_episodes = desk, max_episodes
        self._episodes: OrderedDict[tuple[str, str], Episode] = OrderedDict()  # least recently stepped first
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._episodes)

    def end(self, key: tuple[str, str]) -> None:
        """The episode is over: drop its state and forget its request in the DeskClient."""
        with self._lock:
            episode = self._episodes.pop(key, None)
        if episode is not None and episode.request is not None:
            self.desk.forget(episode.request)

    def _episode(self, key: tuple[str, str]) -> Episode | None:
        """The key's state (made when new); None when over max_episodes with none resolved."""
        episode = self._episodes.get(key)
        if episode is not None:
            self._episodes.move_to_end(key)
            return episode
        if len(self._episodes) >= self.max_episodes:
            old = next((k for k, e in self._episodes.items() if e.resolved), None)
            if old is None:
                return None
            gone = self._episodes.pop(old)
            if gone.request is not None:
                self.desk.forget(gone.request)
        episode = self._episodes[key] = Episode()
        return episode

    def step(self, decision: HelpDecision, robot_id: str, episode_id: str, task: str,
             frame_jpeg: bytes | None) -> dict[str, Any]:
        """The desk fields of this step's reply, with `insight_help` where the gate decides it."""
        with self._lock:
            episode = self._episode((robot_id, episode_id))
            if episode is None:
                log.warning("help desk: %d episodes with unresolved requests held: a new one is withheld",
                            self.max_episodes)
                return {**fields(None), "insight_help": True,
                        "insight_desk_error": f"over max_episodes ({self.max_episodes}) episodes with "
                                              "unresolved desk requests: withheld"}
            return self._step(episode, decision, robot_id, episode_id, task, frame_jpeg)

    def _step(self, ep: Episode, decision: HelpDecision, robot_id: str, episode_id: str, task: str,
              frame_jpeg: bytes | None) -> dict[str, Any]:
        if decision.reason != "rejected":  # a refused step is not part of the episode
            p = decision.probability
            p = p if p is not None and math.isfinite(p) and 0 <= p <= 1 else None
            ep.decisions.append([decision.step_index, p, int(bool(decision.help))])
        request = ep.request
        if ep.halted:  # take_over or abort went out: the episode's chunks stay withheld
            return {**fields(request), "insight_help": True}
        if request is not None and not ep.delivered:
            answer = self.desk.poll_answer(request)
            if answer is not None:  # this step's answer: nothing is raised at this step
                ep.delivered = True
                if answer.answer in HALTING:
                    ep.halted = answer.answer
                return {**fields(request), "insight_help": answer.answer != "resume"}
            if request.state in OPEN_STATES:
                return {**fields(request), "insight_help": True}  # still open: withheld
        if decision.help:
            return self._raise(ep, decision, robot_id, episode_id, task, frame_jpeg)
        if ep.error:  # the last help step's request could not be raised
            return {**not_raised(ep.error), "insight_help": True}
        if request is not None and not ep.delivered:  # refused, dropped, closed
            return {**fields(request), "insight_help": True}
        return fields(request)  # nothing unresolved: the step's own decision stands

    def _raise(self, ep: Episode, decision: HelpDecision, robot_id: str, episode_id: str, task: str,
               frame_jpeg: bytes | None) -> dict[str, Any]:
        version = str(decision.model_version or "")[:MAX_MODEL_VERSION_CHARS]
        try:  # truncated to the desk's bounds: a long task or id never breaks the connection
            request = self.desk.raise_help(
                decision, robot_id=robot_id[:MAX_ID_CHARS], episode_id=episode_id[:MAX_ID_CHARS],
                task=task[:MAX_TASK_CHARS], model_version=version, decisions=list(ep.decisions),
                frame_jpeg=frame_jpeg)
        except InsightError as e:  # any other request the desk would refuse: withheld, said why
            if ep.request is not None:
                self.desk.forget(ep.request)
            ep.request, ep.delivered, ep.error = None, False, f"not raised: {e}"
            return {**not_raised(ep.error), "insight_help": True}
        if ep.request is not None:
            self.desk.forget(ep.request)
        ep.request, ep.delivered, ep.error = request, False, ""
        self.desk.poll_answer(request)  # the watcher polls it from now on
        return {**fields(request), "insight_help": True}


class DeskGate:
    """One connection's view of the shared DeskGates: the episode it last stepped."""

    def __init__(self, gates: DeskGates):
        self.gates = gates
        self.key: tuple[str, str] | None = None

    def reset(self) -> None:
        """The connection's episode is over (its state dropped, its request forgotten)."""
        if self.key is not None:
            self.gates.end(self.key)
            self.key = None

    def step(self, decision: HelpDecision, robot_id: str, episode_id: str, task: str,
             frame_jpeg: bytes | None) -> dict[str, Any]:
        key = (robot_id, episode_id)
        if self.key is not None and self.key != key:  # this connection moved on: that episode ended
            self.gates.end(self.key)
        self.key = key
        return self.gates.step(decision, robot_id, episode_id, task, frame_jpeg)


def not_raised(error: str) -> dict[str, Any]:
    """The fields of a help step whose request could not be raised (withheld, never proceed)."""
    return {**fields(None, error), "insight_desk_state": "rejected"}


def fields(request: DeskRequest | None, error: str = "") -> dict[str, Any]:
    if request is None:
        return {**dict.fromkeys(DESK_FIELDS, ""), "insight_desk_error": error}
    a = request.answer
    return {"insight_desk_request": request.request_id, "insight_desk_state": request.state,
            "insight_desk_answer": a.answer if a else "", "insight_desk_note": a.note if a else "",
            "insight_desk_answered_by": a.answered_by if a else "",
            "insight_desk_error": error or request.error}
