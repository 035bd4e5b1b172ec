"""`AsyncHelpClient`: `HelpClient` for asyncio runtimes (grpc.aio), the same decisions and fail-safe.

`await client.decide(request)` for unary steps; `client.open_stream()` gives an `AsyncHelpStream`
whose `await decide(request)` waits at most the per-step deadline on one long-lived StreamSteps
call (cancelled and reopened after a timeout or an error). Create and use the client inside one
running event loop.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Sequence
from typing import Any

import grpc
import grpc.aio

from insight_client.decision import (
    DEFAULT_DEADLINE_S,
    DecidingClient,
    HelpDecision,
    StepDecider,
    check_deadline,
    pick_deadline,
)
from insight_client.grpc_client import (
    DEFAULT_MAX_MESSAGE_BYTES,
    auth_metadata,
    channel_credentials,
    default_options,
    end_request,
    status_of,
)
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_client.proto.insight.v1 import help_pb2_grpc as pb_grpc


class AsyncHelpClient(DecidingClient):
    """`async with AsyncHelpClient("127.0.0.1:50051") as c: d = await c.decide(request)`."""

    def __init__(self, address: str, deadline_s: float = DEFAULT_DEADLINE_S,
                 fail_safe: str = "ask_for_help", max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
                 reconnect_max_s: float = 1.0, *, tls: bool = False, root_cert: str | None = None,
                 client_cert: str | None = None, client_key: str | None = None,
                 token: str | None = None, strict: bool = False,
                 channel_options: Sequence[tuple[str, Any]] = ()):
        """Security arguments, `strict` and `channel_options` as `HelpClient`'s."""
        self.deadline_s = check_deadline(deadline_s)
        self.decider = StepDecider(fail_safe, strict)
        options = [*default_options(max_message_bytes, reconnect_max_s), *channel_options]
        if tls or root_cert is not None or client_cert is not None:
            creds = channel_credentials(root_cert, client_cert, client_key)
            self.channel = grpc.aio.secure_channel(address, creds, options=options)
        else:
            self.channel = grpc.aio.insecure_channel(address, options=options)
        self.metadata = auth_metadata(token)
        self.stub = pb_grpc.HelpServiceStub(self.channel)

    async def decide(self, request: pb.StepRequest, deadline_s: float | None = None) -> HelpDecision:
        start = time.monotonic()
        self.decider.prepare(request)
        try:
            reply = await self.stub.ScoreStep(request, timeout=pick_deadline(self.deadline_s, deadline_s),
                                              metadata=self.metadata)
        except grpc.RpcError as e:
            return self.decider.failed(request, *status_of(e), time.monotonic() - start)
        return self.decider.answered(request, reply, time.monotonic() - start)

    async def decide_steps(self, requests: Sequence[pb.StepRequest],
                           deadline_s: float | None = None) -> list[HelpDecision]:
        """`HelpClient.decide_steps` for asyncio: one ScoreSteps call, one decision per request."""
        start = time.monotonic()
        self.decider.prepare_all(requests)
        try:
            response = await self.stub.ScoreSteps(pb.ScoreStepsRequest(steps=requests),
                                                  timeout=pick_deadline(self.deadline_s, deadline_s),
                                                  metadata=self.metadata)
        except grpc.RpcError as e:
            return self.decider.failed_all(requests, *status_of(e), time.monotonic() - start)
        return self.decider.decide_results(requests, response.results, time.monotonic() - start)

    def open_stream(self, deadline_s: float | None = None) -> AsyncHelpStream:
        return AsyncHelpStream(self.stub, pick_deadline(self.deadline_s, deadline_s), self.decider,
                               self.metadata)

    async def start_episode(self, robot_id: str, episode_id: str, task: str = "") -> pb.StartEpisodeReply:
        reply = await self.stub.StartEpisode(pb.StartEpisodeRequest(
            robot_id=robot_id, episode_id=episode_id, task=task), timeout=self.deadline_s,
            metadata=self.metadata)
        self.decider.episodes.started(robot_id, episode_id, reply.episode_state)
        return reply

    async def end_episode(self, robot_id: str, episode_id: str, outcome: str = "unknown",
                          episode_state: bytes | None = None) -> pb.EpisodeSummary:
        """End the episode with its last state (the one this client kept, unless given)."""
        request = end_request(robot_id, episode_id, outcome,
                              self.decider.episodes.last(robot_id, episode_id) if episode_state is None
                              else episode_state)
        summary = await self.stub.EndEpisode(request, timeout=self.deadline_s, metadata=self.metadata)
        self.decider.episodes.forget(robot_id, episode_id)
        return summary

    async def score(self, request: pb.StepRequest) -> pb.StepReply:
        """The plain RPC (raises grpc.aio.AioRpcError), carrying the episode's state as `decide` does."""
        self.decider.prepare(request)
        try:
            reply = await self.stub.ScoreStep(request, timeout=self.deadline_s, metadata=self.metadata)
        except grpc.RpcError:
            self.decider.unsent(request)
            raise
        self.decider.accepted(request, reply)
        return reply

    async def close(self) -> None:
        await self.channel.close()

    async def __aenter__(self) -> AsyncHelpClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


class AsyncHelpStream:
    """One StreamSteps call with a per-step deadline; not for concurrent use."""

    def __init__(self, stub: pb_grpc.HelpServiceStub, deadline_s: float, decider: StepDecider,
                 metadata: tuple[tuple[str, str], ...] = ()):
        self._stub, self.deadline_s, self.decider = stub, deadline_s, decider
        self._metadata = metadata
        self._call: grpc.aio.StreamStreamCall | None = None
        self.opened = 0  # streams opened so far (1 + reconnects)

    async def decide(self, request: pb.StepRequest, deadline_s: float | None = None) -> HelpDecision:
        start = time.monotonic()
        budget = pick_deadline(self.deadline_s, deadline_s)
        if self._call is None:
            self._call = self._stub.StreamSteps(metadata=self._metadata)
            self.opened += 1
        call = self._call
        key = (request.robot_id, request.episode_id, request.step_index)
        self.decider.prepare(request)
        try:
            async with asyncio.timeout(budget):
                await call.write(request)
                while True:
                    reply = await call.read()
                    if reply is grpc.aio.EOF:
                        code, message = "UNAVAILABLE", "the server closed the stream"
                        break
                    if (reply.robot_id, reply.episode_id, reply.step_index) == key:
                        return self.decider.answered(request, reply, time.monotonic() - start)
        except TimeoutError:
            code, message = "DEADLINE_EXCEEDED", f"no reply on the stream within {budget:.3f} s"
        except grpc.RpcError as e:
            code, message = status_of(e)
        except grpc.aio.UsageError as e:  # the call had already ended
            code, message = "UNAVAILABLE", str(e)
        self.close()
        return self.decider.failed(request, code, message, time.monotonic() - start)

    def close(self) -> None:
        if self._call is not None:
            self._call.cancel()
            self._call = None
