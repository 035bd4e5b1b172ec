"""`EpisodeStates`: the robot side of the sidecar's episode state, so integrators write no code.

The sidecar keeps no episode table: each reply carries `episode_state`, opaque signed bytes that
the episode's next step must send back (`insight_server.episode_state`). Every client keeps one
`EpisodeStates` and, per open episode, the state that came with the last answered step and the
one that step was sent with:

- `fill(request)` sets `request.episode_state` before a step goes out: the state after the last
  answered step, or, for a retry of that same step index, the state it was first sent with (so a
  retry gets the same answer). An episode this client has not seen keeps what the caller set
  (empty for step 0, or a state the caller carries itself, e.g. across processes);
- `learn(request, reply)` stores the reply's state; `last(robot, episode)` is what EndEpisode
  sends, and `forget(robot, episode)` drops the episode once it has ended.

Bounded: at most `max_episodes` open episodes, the least recently used forgotten beyond (a robot
runs one episode at a time; a policy server a few hundred). Thread-safe.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

from insight_client.proto.insight.v1 import help_pb2 as pb

DEFAULT_MAX_EPISODES = 4096


class EpisodeStates:
    """Per (robot, episode): (last answered step index, state it was sent with, state after it)."""

    def __init__(self, max_episodes: int = DEFAULT_MAX_EPISODES):
        if not isinstance(max_episodes, int) or max_episodes < 1:
            raise ValueError(f"max_episodes: expected an integer >= 1, got {max_episodes!r}")
        self.max_episodes = max_episodes
        self._open: OrderedDict[tuple[str, str], tuple[int, bytes, bytes]] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._open)

    def fill(self, request: pb.StepRequest) -> None:
        with self._lock:
            known = self._open.get((request.robot_id, request.episode_id))
        if known is not None:
            index, before, after = known
            request.episode_state = before if request.step_index == index else after

    def learn(self, request: pb.StepRequest | None, reply: pb.StepReply) -> None:
        """Keep `reply`'s state; `request` is the step it answers (None for a published step whose
        reply arrives on its own: the state it was sent with is then the one this client held)."""
        if not reply.episode_state:
            return
        key = (reply.robot_id, reply.episode_id)
        with self._lock:
            if request is not None:
                sent = request.episode_state
            else:
                known = self._open.get(key)
                sent = b"" if known is None else known[1] if known[0] == reply.step_index else known[2]
            self._open[key] = (reply.step_index, sent, reply.episode_state)
            self._open.move_to_end(key)
            while len(self._open) > self.max_episodes:
                self._open.popitem(last=False)

    def started(self, robot_id: str, episode_id: str, state: bytes) -> None:
        """StartEpisode's state: the episode's step 0 sends it."""
        with self._lock:
            self._open[(robot_id, episode_id)] = (-1, b"", state)

    def last(self, robot_id: str, episode_id: str) -> bytes:
        """The state after the episode's last answered step (b"" when unknown)."""
        with self._lock:
            known = self._open.get((robot_id, episode_id))
        return b"" if known is None else known[2]

    def forget(self, robot_id: str, episode_id: str) -> None:
        with self._lock:
            self._open.pop((robot_id, episode_id), None)
