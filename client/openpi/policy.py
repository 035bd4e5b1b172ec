"""`HelpGatedPolicy`: an openpi policy (`infer(obs) -> dict`, `reset()`, `metadata`) that asks
the sidecar about every inferred action chunk and adds the answer as scalar fields.

It wraps the whole policy, so the fields are added AFTER the policy's output transforms (robot
output transforms usually keep only `actions`). Per-token arrays are removed from the reply, so
openpi-client's `ActionChunkBroker` (which slices every array along axis 0) keeps working; the
added fields are plain Python scalars, which the broker passes through unchanged.

Where a step's tokens come from, first match wins:
- `tokens()`, a callable given to the wrapper, returning the step's token dict (for policies whose
  output transforms drop them, e.g. an `InsightLogitsProcessor` or a LeRobot hook);
- the reply's own keys: the release's openpi contract (`au`, `eu`, `entropy`, `perplexity`) or the
  exact top-K payload (`insight_top_k`, `insight_log_normalizer`, `insight_entropy`, optional
  `insight_chosen_logit`). `decode_failed` (bool) may accompany either.
The observation may carry `insight_robot_id`, `insight_episode_id` (a new id starts a new
episode: step indices restart at 0), `insight_task` and `insight_frame_jpeg` (the camera frame a
desk request carries); they are removed before the inner policy sees the observation.

With `desk` (an `insight_client.desk.DeskClient`), a help decision raises a request with the help
desk and the reply says where it stands and what the person answered (`DeskGates`, DESK_FIELDS);
while the request is open, refused, or answered *take_over* / *abort*, the chunk stays withheld;
a *resume* answer releases the chunk of the step that delivers it. The desk state is per
(robot_id, episode_id) and shared by every connection (`for_connection`), so a reconnect mid-wait
keeps withholding.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Mapping
from typing import Any, Protocol

from insight_client.decision import HelpDecision
from insight_client.desk import DeskClient, check_frame
from insight_client.openpi.contract import OPENPI_KEYS, openpi_request
from insight_client.openpi.desk_gate import DESK_FIELDS, DeskGate, DeskGates
from insight_client.payload import top_k_request
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_core.errors import InsightError

TOP_K_KEYS = ("insight_top_k", "insight_log_normalizer", "insight_entropy", "insight_chosen_logit")
TOKEN_KEYS = (*OPENPI_KEYS, *TOP_K_KEYS, "decode_failed")
OBS_KEYS = ("insight_robot_id", "insight_episode_id", "insight_task", "insight_frame_jpeg")
HELP_FIELDS = ("insight_help", "insight_scored", "insight_reason", "insight_probability",
               "insight_model_version", "insight_step_index", "insight_episode_id", "insight_error",
               "insight_score_ms", "insight_episode_state")


class Decides(Protocol):
    """What the wrapper needs of a client: `HelpClient`, `ZenohHelpClient`."""

    def decide(self, request: pb.StepRequest) -> HelpDecision: ...


def step_request(tokens: Mapping[str, Any], robot_id: str, episode_id: str, step_index: int,
                 task: str = "") -> pb.StepRequest:
    """The StepRequest for one step's token dict (either form above)."""
    decode_failed = bool(tokens.get("decode_failed", False))
    if all(k in tokens for k in OPENPI_KEYS):
        return openpi_request(tokens, robot_id, episode_id, step_index, task, decode_failed)
    if all(k in tokens for k in TOP_K_KEYS[:3]):
        return top_k_request(tokens["insight_top_k"], tokens["insight_log_normalizer"],
                             tokens["insight_entropy"], robot_id, episode_id, step_index,
                             chosen_logit=tokens.get("insight_chosen_logit"), task=task,
                             decode_failed=decode_failed)
    raise InsightError("policy output", f"per-token arrays {list(OPENPI_KEYS)} or {list(TOP_K_KEYS[:3])}",
                       f"keys {sorted(tokens)}")


def help_fields(d: HelpDecision, score_ms: float) -> dict[str, Any]:
    """The scalars added to a reply (no arrays: the chunk broker leaves them alone)."""
    return {"insight_help": bool(d.help), "insight_scored": bool(d.scored), "insight_reason": d.reason,
            "insight_probability": float("nan") if d.probability is None else float(d.probability),
            "insight_model_version": d.model_version, "insight_step_index": int(d.step_index),
            "insight_episode_id": d.episode_id, "insight_error": d.error, "insight_score_ms": score_ms,
            # the episode's state after this step: what the robot's EndEpisode sends
            "insight_episode_state": d.reply.episode_state if d.reply is not None else b""}


class HelpGatedPolicy:
    """`HelpGatedPolicy(policy, HelpClient(addr), robot_id="arm-1")`: same interface as `policy`."""

    def __init__(self, policy: Any, client: Decides, robot_id: str = "robot",
                 tokens: Callable[[], Mapping[str, Any]] | None = None,
                 metadata: Mapping[str, Any] | None = None, desk: DeskClient | None = None,
                 desk_gates: DeskGates | None = None):
        self._policy, self._client, self._tokens = policy, client, tokens
        self.desk = desk  # shared by every connection, and so is the episodes' desk state
        if desk is not None and desk_gates is None:
            desk_gates = DeskGates(desk)
        self.desk_gates = desk_gates
        self._gate = DeskGate(desk_gates) if desk_gates is not None else None
        self.robot_id = robot_id  # default when the observation names none
        self._metadata = dict(metadata if metadata is not None else getattr(policy, "metadata", {}) or {})
        self._episode = uuid.uuid4().hex[:12]
        self._step = 0

    @property
    def metadata(self) -> dict[str, Any]:
        fields = [*HELP_FIELDS, *(DESK_FIELDS if self.desk is not None else ())]
        return {**self._metadata, "insight_help_fields": fields}

    def for_connection(self) -> HelpGatedPolicy:
        """A wrapper with its own episode state over the same policy and client (the openpi server
        gives each websocket connection one: a bad frame on one never affects another); the desk
        state of each (robot_id, episode_id) is shared with every other connection."""
        return HelpGatedPolicy(self._policy, self._client, self.robot_id, self._tokens, self._metadata,
                               self.desk, self.desk_gates)

    def infer(self, obs: dict) -> dict:
        obs = dict(obs)
        robot = str(obs.pop("insight_robot_id", self.robot_id))
        episode = obs.pop("insight_episode_id", None)
        task = str(obs.pop("insight_task", ""))
        frame = obs.pop("insight_frame_jpeg", None)
        if frame is not None and self.desk is not None:
            try:
                frame = check_frame(frame, self.desk.max_frame_bytes)
            except InsightError as e:
                raise InsightError("insight_frame_jpeg", e.expected, e.got) from None
        # The episode changes only once a step of it was not refused: a refused id changes nothing.
        episode_id, step = self._episode, self._step
        if episode is not None and str(episode) != self._episode:
            episode_id, step = str(episode), 0
        start = time.monotonic()
        out = dict(self._policy.infer(obs))
        if "policy_timing" not in out:
            out["policy_timing"] = {"infer_ms": (time.monotonic() - start) * 1e3}
        tokens = self._tokens() if self._tokens is not None else out
        request = step_request(tokens, robot, episode_id, step, task)
        for key in TOKEN_KEYS:
            out.pop(key, None)
        scored_at = time.monotonic()
        decision = self._client.decide(request)
        out.update(help_fields(decision, (time.monotonic() - scored_at) * 1e3))
        if self._gate is not None:
            out.update(self._gate.step(decision, robot, episode_id, task, frame))
        if decision.reason != "rejected":  # a refused step (a bad id, say) is not part of the episode
            self._episode, self._step = episode_id, step + 1
        return out

    def reset(self) -> None:
        """A new episode (fresh id, step 0) and the inner policy's reset; the episode left ends
        (its desk state dropped, its request no longer watched)."""
        self._episode, self._step = uuid.uuid4().hex[:12], 0
        if self._gate is not None:
            self._gate.reset()
        if hasattr(self._policy, "reset"):
            self._policy.reset()
