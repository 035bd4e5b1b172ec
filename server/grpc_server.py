"""The gRPC transport: HelpService + AdminService over the scoring core, with health,
reflection, message-size limits, keepalive, deadlines and graceful shutdown.

The servicer only translates: proto -> `insight_server.wire` -> `ScoringCore` -> proto, and any
exception -> `core.failure` -> `context.abort(code, message)`. Health reports SERVING for the
services once the server is built around a loaded model, NOT_SERVING while draining.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from dataclasses import dataclass
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_client.proto.insight.v1 import help_pb2_grpc as pb_grpc
from insight_core.errors import InsightError
from insight_server import wire
from insight_server.service import ScoringCore

log = logging.getLogger(__name__)
SERVICES = (pb.DESCRIPTOR.services_by_name["HelpService"].full_name,
            pb.DESCRIPTOR.services_by_name["AdminService"].full_name)


@dataclass(frozen=True)
class GrpcOptions:
    """How the gRPC server listens."""

    address: str = "127.0.0.1:50051"  # host:port; port 0 picks a free one
    max_message_bytes: int = 4 * 1024 * 1024  # receive/send limit; beyond: RESOURCE_EXHAUSTED
    workers: int = 16  # handler threads (each open stream holds one)
    max_concurrent_rpcs: int = 64  # beyond: RESOURCE_EXHAUSTED at once
    keepalive_time_s: float = 30.0  # server pings an idle connection this often
    keepalive_timeout_s: float = 10.0  # and drops it when a ping is not answered in time
    min_client_ping_s: float = 5.0  # clients may ping this often without being told off

    def __post_init__(self) -> None:
        for name in ("max_message_bytes", "workers", "max_concurrent_rpcs"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise InsightError(name, "an integer >= 1", v)
        for name in ("keepalive_time_s", "keepalive_timeout_s", "min_client_ping_s"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or isinstance(v, bool) or not v > 0:
                raise InsightError(name, "a number > 0", v)

    def channel_options(self) -> list[tuple[str, Any]]:
        return [
            ("grpc.max_receive_message_length", self.max_message_bytes),
            ("grpc.max_send_message_length", self.max_message_bytes),
            ("grpc.keepalive_time_ms", int(self.keepalive_time_s * 1000)),
            ("grpc.keepalive_timeout_ms", int(self.keepalive_timeout_s * 1000)),
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_recv_ping_interval_without_data_ms", int(self.min_client_ping_s * 1000)),
            ("grpc.http2.max_pings_without_data", 0),
        ]


class HelpServicer(pb_grpc.HelpServiceServicer, pb_grpc.AdminServiceServicer):
    def __init__(self, core: ScoringCore):
        self.core = core

    def _guard(self, context: grpc.ServicerContext, fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except Exception as e:  # every failure becomes a status with a message, never a traceback
            f = self.core.failure(e)
            context.abort(getattr(grpc.StatusCode, f.code), f.message)

    def _score(self, request: pb.StepRequest, context: grpc.ServicerContext, transport: str,
               received: float) -> pb.StepReply:
        step = wire.step_from_proto(request)
        result = self.core.score_step(step, transport, received, context.time_remaining())
        return wire.reply_to_proto(result)

    def ScoreStep(self, request, context):
        t0 = time.perf_counter()
        return self._guard(context, lambda: self._score(request, context, "grpc", t0))

    def StreamSteps(self, request_iterator: Iterator[pb.StepRequest], context):
        # One reply per request, in order; a bad step ends the stream with its status.
        for request in request_iterator:
            t0 = time.perf_counter()
            yield self._guard(context, lambda r=request, t=t0: self._score(r, context, "grpc_stream", t))

    def StartEpisode(self, request, context):
        def start() -> pb.StartEpisodeReply:
            state = self.core.start_episode(request.robot_id, request.episode_id, request.task)
            return pb.StartEpisodeReply(episode=wire.episode_to_proto(state),
                                        model_version=self.core.models.current.version)
        return self._guard(context, start)

    def EndEpisode(self, request, context):
        return self._guard(context, lambda: wire.summary_to_proto(self.core.end_episode(
            request.robot_id, request.episode_id, wire.outcome_from_proto(request.outcome))))

    def GetModelInfo(self, request, context):
        return self._guard(context, lambda: wire.model_info_to_proto(self.core.models.current))

    def ReloadModel(self, request, context):
        def reload() -> pb.ReloadModelReply:
            r = self.core.reload()
            return pb.ReloadModelReply(reloaded=r.reloaded, model_version=r.version, error=r.error)
        return self._guard(context, reload)


class GrpcServer:
    """A started grpc.Server with its health servicer; `stop` drains it gracefully."""

    def __init__(self, server: grpc.Server, health_servicer: health.HealthServicer, core: ScoringCore):
        self.server = server
        self.health = health_servicer
        self.core = core

    def stop(self, grace_s: float = 5.0, drain_s: float = 0.0) -> None:
        """NOT_SERVING and refuse new steps (UNAVAILABLE) for `drain_s`, so that health checks
        and load balancers notice; then close the listener and let in-flight calls finish for
        up to `grace_s`."""
        self.health.enter_graceful_shutdown()
        self.core.drain()
        if drain_s > 0:
            time.sleep(drain_s)
        self.server.stop(grace_s).wait()


def build_grpc_server(core: ScoringCore, options: GrpcOptions = GrpcOptions()) -> tuple[GrpcServer, int]:
    """Build, bind and start the server; returns it and the bound port."""
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=options.workers,
                                                    thread_name_prefix="insight-grpc"),
                         options=options.channel_options(),
                         maximum_concurrent_rpcs=options.max_concurrent_rpcs)
    servicer = HelpServicer(core)
    pb_grpc.add_HelpServiceServicer_to_server(servicer, server)
    pb_grpc.add_AdminServiceServicer_to_server(servicer, server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (*SERVICES, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME),
        server)
    try:
        port = server.add_insecure_port(options.address)
    except RuntimeError:
        port = 0
    if port == 0:
        raise InsightError("grpc_address", "an address this process can bind", options.address)
    server.start()
    for name in ("", *SERVICES):
        health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    log.info("gRPC listening", extra={"address": options.address, "port": port})
    return GrpcServer(server, health_servicer, core), port
