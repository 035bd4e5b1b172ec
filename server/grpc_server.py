"""The gRPC transport on `grpc.aio`: HelpService + AdminService over the scoring core, with health,
optional reflection, message-size limits, keepalive, deadlines and graceful shutdown.

No thread per call: every RPC is a coroutine on one event loop (its own thread), and an open but
idle stream costs a few KiB, not a worker. Under load the batcher's model thread runs the model,
so health and other calls answer while it is busy; a lone step runs inline on the loop
(`insight_server.batcher`: it saves the hand-off, and nothing else is waiting).

The servicer only translates: bytes -> proto -> `insight_server.wire` -> `ScoringCore` -> proto,
and any exception -> `core.failure` -> `context.abort(code, message)`. Requests arrive as raw
bytes and are parsed here, so that an undecodable message is an INVALID_ARGUMENT (reason
`malformed`, logged at most once a second) instead of a traceback inside gRPC. A step whose
caller gave up (deadline, cancellation) is counted as reason `deadline`. `ScoreSteps` answers
each of its steps with a reply or an `Error` entry (`ScoringCore.score_steps_async`: the steps
share forward passes); only a call over the size bound, undecodable or while draining fails as a
whole. Health reports SERVING
for the services once the server is built around a loaded model, NOT_SERVING while draining.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from typing import Any

import grpc
import grpc.aio
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_core.errors import InsightError
from insight_server import wire
from insight_server.config import GrpcOptions
from insight_server.errors import DeadlineExceeded, Malformed
from insight_server.model_holder import ReloadResult
from insight_server.service import ScoringCore

log = logging.getLogger(__name__)
SERVICES = tuple(pb.DESCRIPTOR.services_by_name[name].full_name
                 for name in ("HelpService", "AdminService", "LabelService"))
START_TIMEOUT_S = 30.0


class _EveryNSeconds:
    """Rate limit for a log line: at most once per `period_s`, saying how many were suppressed."""

    def __init__(self, period_s: float = 1.0):
        self.period_s, self.last, self.suppressed = period_s, -float("inf"), 0

    def __call__(self, emit: Callable[[int], None]) -> None:
        now = time.monotonic()
        if now - self.last < self.period_s:
            self.suppressed += 1
            return
        emit(self.suppressed)
        self.last, self.suppressed = now, 0


class HelpServicer:
    """Both services' methods as coroutines over raw request bytes."""

    def __init__(self, core: ScoringCore, reload: Callable[[], ReloadResult] | None = None):
        self.core = core
        self.reload_fn = reload or core.reload
        self._malformed_log = _EveryNSeconds()

    def parse(self, cls: type, data: bytes) -> Any:
        try:
            return cls.FromString(data)
        except DecodeError:
            self._malformed_log(lambda n: log.warning(
                "undecodable gRPC request", extra={"message_type": cls.DESCRIPTOR.full_name,
                                                   "bytes": len(data), "suppressed": n}))
            raise Malformed("message", f"a serialized {cls.DESCRIPTOR.full_name}",
                            f"{len(data)} undecodable bytes") from None

    async def _abort(self, context: grpc.aio.ServicerContext, exc: BaseException) -> None:
        f = self.core.failure(exc)  # every failure becomes a status with a message, never a traceback
        # Counted and logged: its traceback (and its chain's) goes now. It holds this call's frames,
        # the model that served the step among their locals, and the abort below closes a cycle
        # (AbortError -> this exception -> its traceback -> the call's context -> AbortError) that
        # only a full collection frees: across reloads, old models piled up (bench/soak.py).
        seen: set[int] = set()
        while exc is not None and id(exc) not in seen:
            seen.add(id(exc))
            exc.__traceback__ = None
            exc = exc.__cause__ or exc.__context__
        await context.abort(getattr(grpc.StatusCode, f.code), f.message)

    async def _answered(self, context: grpc.aio.ServicerContext, work: Awaitable[Any]) -> Any:
        """`work`'s reply; its exception as the call's status (a cancelled call is counted)."""
        try:
            return await work
        except asyncio.CancelledError:  # the client cancelled, or its deadline passed: counted
            self.core.failure(DeadlineExceeded("deadline: expected the client to wait for the "
                                               "reply, got a cancelled call"))
            raise
        except grpc.aio.AbortError:
            raise
        except Exception as e:
            await self._abort(context, e)
            raise  # not reached: abort raises

    async def _score(self, data: bytes, context: grpc.aio.ServicerContext, transport: str) -> pb.StepReply:
        return await self._answered(context, self._score_one(data, context, transport))

    async def _score_one(self, data: bytes, context: grpc.aio.ServicerContext, transport: str
                         ) -> pb.StepReply:
        t0 = time.perf_counter()
        request = self.parse(pb.StepRequest, data)
        result = await self.core.score_step_async(wire.step_from_proto(request), transport, t0,
                                                  context.time_remaining())
        return wire.reply_to_proto(result)

    async def _score_many(self, data: bytes, context: grpc.aio.ServicerContext) -> pb.ScoreStepsResponse:
        # Parsed once; the core checks the size bound before it decodes any step, then decodes,
        # checks and scores each (a bad step is its own error entry, the others are answered).
        t0 = time.perf_counter()
        request = self.parse(pb.ScoreStepsRequest, data)
        results = await self.core.score_steps_async(request.steps, "grpc_batch", t0,
                                                    context.time_remaining(), wire.step_from_proto)
        return wire.steps_response_to_proto(results)

    async def ScoreStep(self, data: bytes, context):
        return await self._score(data, context, "grpc")

    async def ScoreSteps(self, data: bytes, context):
        return await self._answered(context, self._score_many(data, context))

    async def StreamSteps(self, requests: AsyncIterator[bytes], context):
        # One reply per request, in order; a bad step ends the stream with its status.
        async for data in requests:
            yield await self._score(data, context, "grpc_stream")

    async def _call(self, context, fn: Callable[[], Any]) -> Any:
        # In a thread: an EndEpisode waits (bounded) for the recorder's end row.
        try:
            return await asyncio.to_thread(fn)
        except Exception as e:
            await self._abort(context, e)

    async def _parsed(self, context, cls: type, data: bytes) -> Any:
        try:
            return self.parse(cls, data)
        except Exception as e:
            await self._abort(context, e)

    async def StartEpisode(self, data: bytes, context):
        request = await self._parsed(context, pb.StartEpisodeRequest, data)

        def start() -> pb.StartEpisodeReply:
            state, sealed = self.core.start_episode(request.robot_id, request.episode_id, request.task)
            return pb.StartEpisodeReply(episode=wire.episode_to_proto(state), episode_state=sealed,
                                        model_version=self.core.models.current.version)
        return await self._call(context, start)

    async def EndEpisode(self, data: bytes, context):
        request = await self._parsed(context, pb.EndEpisodeRequest, data)
        return await self._call(context, lambda: wire.summary_to_proto(self.core.end_episode(
            request.robot_id, request.episode_id, wire.outcome_from_proto(request.outcome),
            request.episode_state)))

    async def GetModelInfo(self, data: bytes, context):
        def info() -> pb.ModelInfo:
            self.parse(pb.GetModelInfoRequest, data)
            return wire.model_info_to_proto(self.core.models.current)
        return await self._call(context, info)

    async def LabelSteps(self, data: bytes, context):
        request = await self._parsed(context, pb.LabelStepsRequest, data)

        def label() -> pb.LabelStepsReply:
            r = request
            lab = self.core.label_steps(r.robot_id, r.episode_id, r.first_step, r.last_step, r.help,
                                        r.labeller)
            return pb.LabelStepsReply(steps_labelled=lab.last_step - lab.first_step + 1)
        return await self._call(context, label)

    async def ReloadModel(self, data: bytes, context):
        try:
            self.parse(pb.ReloadModelRequest, data)
            r = await asyncio.to_thread(self.reload_fn)  # loads and warms up: off the loop
            return pb.ReloadModelReply(reloaded=r.reloaded, model_version=r.version, error=r.error)
        except Exception as e:
            await self._abort(context, e)


def _handlers(servicer: HelpServicer) -> list[grpc.GenericRpcHandler]:
    """Both services from the proto descriptors, with raw-bytes requests (parsed by the servicer)."""
    out = []
    for name in SERVICES:
        service = pb.DESCRIPTOR.services_by_name[name.rpartition(".")[2]]
        methods = {}
        for m in service.methods:
            serialize = getattr(pb, m.output_type.name).SerializeToString
            kind = (grpc.stream_stream_rpc_method_handler if m.client_streaming
                    else grpc.unary_unary_rpc_method_handler)
            methods[m.name] = kind(getattr(servicer, m.name), request_deserializer=None,
                                   response_serializer=serialize)
        out.append(grpc.method_handlers_generic_handler(name, methods))
    return out


class GrpcServer:
    """A started grpc.aio server on its own event-loop thread; `stop` drains it gracefully."""

    def __init__(self, loop: asyncio.AbstractEventLoop, thread: threading.Thread,
                 server: grpc.aio.Server, health_servicer: health.aio.HealthServicer, core: ScoringCore):
        self.loop = loop
        self.thread = thread
        self.server = server
        self.health = health_servicer
        self.core = core
        self._stopped = False

    def call(self, coro: Any, timeout_s: float | None = None) -> Any:
        """Run a coroutine on the server's loop from another thread and return its result."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    def status(self, service: str = "") -> int:
        """The health status of `service` (health_pb2.HealthCheckResponse.SERVING, ...)."""
        return self.call(self.health.Check(health_pb2.HealthCheckRequest(service=service), None)).status

    def stop(self, grace_s: float = 5.0, drain_s: float = 0.0) -> None:
        """NOT_SERVING and refuse new steps (UNAVAILABLE) for `drain_s`, so that health checks
        and load balancers notice; then close the listener and let in-flight calls finish for
        up to `grace_s`. Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        self.call(self.health.enter_graceful_shutdown())
        self.core.drain()
        if drain_s > 0:
            time.sleep(drain_s)
        try:
            self.call(self.server.stop(grace_s), timeout_s=grace_s + 5.0)
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(5.0)


def build_grpc_server(core: ScoringCore, options: GrpcOptions | None = None,
                      server_credentials: grpc.ServerCredentials | None = None,
                      interceptors: Sequence[grpc.aio.ServerInterceptor] = (),
                      reload: Callable[[], ReloadResult] | None = None) -> tuple[GrpcServer, int]:
    """Build, bind and start the server on a new event-loop thread; returns it and the bound port.

    `server_credentials` None listens in plaintext; `interceptors` run around every call;
    `reload` replaces `core.reload` for ReloadModel (several workers reload together); `options`
    None listens as `GrpcOptions()` does."""
    options = GrpcOptions() if options is None else options
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, name="insight-grpc-loop", daemon=True)
    thread.start()

    async def start() -> tuple[grpc.aio.Server, health.aio.HealthServicer, int]:
        server = grpc.aio.server(options=options.channel_options(), interceptors=tuple(interceptors),
                                 maximum_concurrent_rpcs=options.max_concurrent_rpcs)
        server.add_generic_rpc_handlers(_handlers(HelpServicer(core, reload)))
        health_servicer = health.aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
        if options.reflection:
            reflection.enable_server_reflection(
                (*SERVICES, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
                 reflection.SERVICE_NAME), server)
        try:
            port = (server.add_insecure_port(options.address) if server_credentials is None
                    else server.add_secure_port(options.address, server_credentials))
        except RuntimeError:
            port = 0
        if port == 0:
            raise InsightError("grpc_address", "an address this process can bind (is the port free?)",
                               options.address)
        await server.start()
        for name in ("", *SERVICES):
            await health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
        return server, health_servicer, port

    try:
        server, health_servicer, port = asyncio.run_coroutine_threadsafe(start(), loop).result(
            START_TIMEOUT_S)
    except BaseException:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5.0)
        raise
    log.info("gRPC listening", extra={"address": options.address, "port": port})
    return GrpcServer(loop, thread, server, health_servicer, core), port
