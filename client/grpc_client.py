"""`HelpClient`: the blocking gRPC client of HelpService that a robot runtime imports.

Two layers on one channel:
- `decide(request)` / `open_stream()` are for control loops: a per-call deadline
  (`DEFAULT_DEADLINE_S`), never an exception for an unanswered step, one `HelpDecision` per step,
  from the sidecar or the fail-safe policy (see `insight_client.decision`).
- `score`, `stream`, `start_episode`, `end_episode`, `model_info`, `reload_model` are the plain
  RPCs (raise `grpc.RpcError`), for tools and tests.

The channel reconnects on its own after the sidecar restarts; its reconnect backoff is capped at
`reconnect_max_s` so a restarted sidecar is found again within about that long. Calls never wait
for a connection beyond their deadline (`wait_for_ready` is off).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator

import grpc

from insight_client.decision import (
    DEFAULT_DEADLINE_S,
    HelpDecision,
    check_deadline,
    check_fail_safe,
    from_failure,
    from_reply,
    pick_deadline,
)
from insight_client.grpc_stream import HelpStream
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_client.proto.insight.v1 import help_pb2_grpc as pb_grpc

OUTCOMES = {"success": pb.OUTCOME_SUCCESS, "failure": pb.OUTCOME_FAILURE,
            "unknown": pb.OUTCOME_UNKNOWN}
DEFAULT_MAX_MESSAGE_BYTES = 4 * 1024 * 1024


def channel_options(max_message_bytes: int, reconnect_max_s: float) -> list[tuple[str, int]]:
    """Message limits and a short reconnect backoff (shared by the sync and asyncio clients)."""
    backoff_ms = max(1, int(reconnect_max_s * 1000))
    return [("grpc.max_send_message_length", max_message_bytes),
            ("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.initial_reconnect_backoff_ms", min(100, backoff_ms)),
            ("grpc.min_reconnect_backoff_ms", min(100, backoff_ms)),
            ("grpc.max_reconnect_backoff_ms", backoff_ms)]


def status_of(err: grpc.RpcError) -> tuple[str, str]:
    """(status code name, details) of a failed call (a grpc.Call, or grpc.aio.AioRpcError)."""
    return err.code().name, err.details() or ""


class HelpClient:
    """`HelpClient("127.0.0.1:50051", deadline_s=0.05, fail_safe="ask_for_help")`; a context manager."""

    def __init__(self, address: str, deadline_s: float = DEFAULT_DEADLINE_S,
                 fail_safe: str = "ask_for_help", max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
                 reconnect_max_s: float = 1.0):
        self.address = address
        self.deadline_s = check_deadline(deadline_s)
        self.fail_safe = check_fail_safe(fail_safe)
        self.channel = grpc.insecure_channel(address, options=channel_options(max_message_bytes,
                                                                              reconnect_max_s))
        self.stub = pb_grpc.HelpServiceStub(self.channel)
        self.admin = pb_grpc.AdminServiceStub(self.channel)

    @property
    def timeout_s(self) -> float:
        """The per-call deadline (the earlier name of `deadline_s`)."""
        return self.deadline_s

    # -- control-loop calls: one HelpDecision per step, never an exception for an outage --

    def decide(self, request: pb.StepRequest, deadline_s: float | None = None) -> HelpDecision:
        """Score one step within the deadline; the fail-safe decides if the sidecar cannot."""
        start = time.monotonic()
        try:
            reply = self.stub.ScoreStep(request, timeout=pick_deadline(self.deadline_s, deadline_s))
        except grpc.RpcError as e:
            return from_failure(request, self.fail_safe, *status_of(e), time.monotonic() - start)
        return from_reply(reply, time.monotonic() - start)

    def open_stream(self, deadline_s: float | None = None) -> HelpStream:
        """A long-lived StreamSteps call with a per-step deadline (`insight_client.grpc_stream`)."""
        return HelpStream(self.stub, pick_deadline(self.deadline_s, deadline_s), self.fail_safe)

    # -- plain RPCs: raise grpc.RpcError --

    def wait_ready(self, timeout_s: float = 5.0) -> None:
        grpc.channel_ready_future(self.channel).result(timeout=timeout_s)

    def score(self, request: pb.StepRequest) -> pb.StepReply:
        return self.stub.ScoreStep(request, timeout=self.deadline_s)

    def stream(self, requests: Iterable[pb.StepRequest],
               timeout_s: float | None = None) -> Iterator[pb.StepReply]:
        """Replies of a StreamSteps call, one per request, in order (`timeout_s` for the whole call)."""
        return self.stub.StreamSteps(iter(requests), timeout=timeout_s)

    def start_episode(self, robot_id: str, episode_id: str, task: str = "") -> pb.StartEpisodeReply:
        return self.stub.StartEpisode(pb.StartEpisodeRequest(robot_id=robot_id, episode_id=episode_id,
                                                             task=task), timeout=self.deadline_s)

    def end_episode(self, robot_id: str, episode_id: str, outcome: str = "unknown") -> pb.EpisodeSummary:
        if outcome not in OUTCOMES:
            raise ValueError(f"outcome: expected one of {list(OUTCOMES)}, got {outcome!r}")
        return self.stub.EndEpisode(pb.EndEpisodeRequest(robot_id=robot_id, episode_id=episode_id,
                                                         outcome=OUTCOMES[outcome]),
                                    timeout=self.deadline_s)

    def model_info(self) -> pb.ModelInfo:
        return self.stub.GetModelInfo(pb.GetModelInfoRequest(), timeout=self.deadline_s)

    def reload_model(self) -> pb.ReloadModelReply:
        return self.admin.ReloadModel(pb.ReloadModelRequest(), timeout=max(self.deadline_s, 30.0))

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> HelpClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
