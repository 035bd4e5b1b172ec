"""A small blocking gRPC client of HelpService (one channel, a deadline on every call)."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import grpc

from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_client.proto.insight.v1 import help_pb2_grpc as pb_grpc

OUTCOMES = {"success": pb.OUTCOME_SUCCESS, "failure": pb.OUTCOME_FAILURE,
            "unknown": pb.OUTCOME_UNKNOWN}


class GrpcClient:
    """`GrpcClient("127.0.0.1:50051", timeout_s=1.0)`; use as a context manager."""

    def __init__(self, address: str, timeout_s: float = 1.0, max_message_bytes: int = 4 * 1024 * 1024):
        self.timeout_s = timeout_s
        self.channel = grpc.insecure_channel(address, options=[
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.max_receive_message_length", max_message_bytes),
        ])
        self.stub = pb_grpc.HelpServiceStub(self.channel)
        self.admin = pb_grpc.AdminServiceStub(self.channel)

    def wait_ready(self, timeout_s: float = 5.0) -> None:
        grpc.channel_ready_future(self.channel).result(timeout=timeout_s)

    def score(self, request: pb.StepRequest) -> pb.StepReply:
        return self.stub.ScoreStep(request, timeout=self.timeout_s)

    def stream(self, requests: Iterable[pb.StepRequest],
               timeout_s: float | None = None) -> Iterator[pb.StepReply]:
        """Replies of a StreamSteps call, one per request, in order."""
        return self.stub.StreamSteps(iter(requests), timeout=timeout_s)

    def start_episode(self, robot_id: str, episode_id: str, task: str = "") -> pb.StartEpisodeReply:
        return self.stub.StartEpisode(pb.StartEpisodeRequest(robot_id=robot_id, episode_id=episode_id,
                                                             task=task), timeout=self.timeout_s)

    def end_episode(self, robot_id: str, episode_id: str, outcome: str = "unknown") -> pb.EpisodeSummary:
        return self.stub.EndEpisode(pb.EndEpisodeRequest(robot_id=robot_id, episode_id=episode_id,
                                                         outcome=OUTCOMES[outcome]),
                                    timeout=self.timeout_s)

    def model_info(self) -> pb.ModelInfo:
        return self.stub.GetModelInfo(pb.GetModelInfoRequest(), timeout=self.timeout_s)

    def reload_model(self) -> pb.ReloadModelReply:
        return self.admin.ReloadModel(pb.ReloadModelRequest(), timeout=max(self.timeout_s, 30.0))

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> GrpcClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
