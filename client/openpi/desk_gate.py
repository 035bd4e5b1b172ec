"""`DeskGate`: what `HelpGatedPolicy` does with the help desk (docs/desk.md) when one is configured:
a help decision raises a request, and the reply tells the robot where it stands and what the
person answered.

One request per help streak of an episode: a help step raises a new request only when the
episode has none open (pending or acknowledged, and its answer not yet sent in a reply). While
one is open, every reply withholds the chunk (`insight_help` True, whatever the step's own
decision: an unanswered request never turns into "proceed") and the request is polled without
blocking. The first reply after the
answer arrived carries it and raises nothing (the answer is that step's); the next help step after it starts a
new streak. A request the desk refused or dropped is not open: the next help step raises again.
A new episode id forgets the previous episode's request.

Fields added to every reply (scalars, as the chunk broker needs), describing the episode's latest
request: `insight_desk_request` (its id, "" when none), `insight_desk_state` ("", `pending`,
`acknowledged`, `answered`, `rejected`, `dropped`, `closed`), `insight_desk_answer` (`take_over`,
`resume`, `abort`, or "" until answered), `insight_desk_note`, `insight_desk_answered_by`,
`insight_desk_error` (why it was refused or dropped). The observation may carry
`insight_frame_jpeg` (bytes: the robot's latest camera frame), sent with a request it raises.
"""

from __future__ import annotations

from collections import deque
from typing import Any

from insight_client.decision import HelpDecision
from insight_client.desk import MAX_DECISIONS, DeskClient, DeskRequest

DESK_FIELDS = ("insight_desk_request", "insight_desk_state", "insight_desk_answer", "insight_desk_note",
               "insight_desk_answered_by", "insight_desk_error")
OPEN_STATES = ("pending", "acknowledged")


class DeskGate:
    """One connection's desk state (its current episode and that episode's latest request)."""

    def __init__(self, desk: DeskClient):
        self.desk = desk
        self.episode: tuple[str, str] | None = None
        self.request: DeskRequest | None = None
        self.delivered = False  # the request's answer went out in a reply
        self.decisions: deque[list] = deque(maxlen=MAX_DECISIONS)  # the episode's, for the operator's plot

    def reset(self) -> None:
        self.episode, self.request, self.delivered = None, None, False
        self.decisions.clear()

    def step(self, decision: HelpDecision, robot_id: str, episode_id: str, task: str,
             frame_jpeg: bytes | None) -> dict[str, Any]:
        """The desk fields of this step's reply (and `insight_help` while a request is open)."""
        if self.episode != (robot_id, episode_id):
            self.reset()
            self.episode = (robot_id, episode_id)
        if decision.reason != "rejected":  # a refused step is not part of the episode
            self.decisions.append([decision.step_index, decision.probability, int(decision.help)])
        request = self.request
        if request is not None and not self.delivered:
            if self.desk.poll_answer(request) is not None:
                self.delivered = True  # this step's answer: nothing is raised at this step
                return self.fields(request)
            if request.state in OPEN_STATES:
                return {**self.fields(request), "insight_help": True}  # still open: withheld
        if decision.help:
            self.request = self.desk.raise_help(decision, robot_id=robot_id, episode_id=episode_id, task=task,
                                                decisions=list(self.decisions), frame_jpeg=frame_jpeg)
            self.delivered = False
            self.desk.poll_answer(self.request)  # the watcher polls it from now on
            return {**self.fields(self.request), "insight_help": True}
        return self.fields(request)

    @staticmethod
    def fields(request: DeskRequest | None) -> dict[str, Any]:
        if request is None:
            return dict.fromkeys(DESK_FIELDS, "")
        a = request.answer
        return {"insight_desk_request": request.request_id, "insight_desk_state": request.state,
                "insight_desk_answer": a.answer if a else "", "insight_desk_note": a.note if a else "",
                "insight_desk_answered_by": a.answered_by if a else "", "insight_desk_error": request.error}
