"""`HelpClient`: the blocking gRPC client of HelpService that a robot runtime imports.

Two layers on one channel:
- `decide(request)` / `open_stream()` are for control loops: a per-call deadline
  (`DEFAULT_DEADLINE_S`), never an exception for an unanswered step, one `HelpDecision` per step,
  from the sidecar or the fail-safe policy (see `insight_client.decision`); `decide_steps(requests)`
  the same for many robots' steps in one ScoreSteps call (a fleet gateway, a batching policy server).
- `score`, `score_steps`, `stream`, `start_episode`, `end_episode`, `model_info`, `reload_model` are
  the plain RPCs (raise `grpc.RpcError`), for tools and tests.

Both carry the episode's state for the caller (`insight_client.episodes`): a step goes out with
the state of the episode's previous reply, and `end_episode` sends the last one.

The channel reconnects on its own after the sidecar restarts; its reconnect backoff is capped at
`reconnect_max_s` so a restarted sidecar is found again within about that long. Calls never wait
for a connection beyond their deadline (`wait_for_ready` is off).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import grpc

from insight_client.decision import (
    DEFAULT_DEADLINE_S,
    DecidingClient,
    HelpDecision,
    StepDecider,
    batch_entries,
    check_deadline,
    pick_deadline,
)
from insight_client.grpc_stream import HelpStream
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_client.proto.insight.v1 import help_pb2_grpc as pb_grpc

OUTCOMES = {"success": pb.OUTCOME_SUCCESS, "failure": pb.OUTCOME_FAILURE,
            "unknown": pb.OUTCOME_UNKNOWN}
DEFAULT_MAX_MESSAGE_BYTES = 4 * 1024 * 1024


def default_options(max_message_bytes: int, reconnect_max_s: float) -> list[tuple[str, int]]:
    """Message limits and a short reconnect backoff (shared by the sync and asyncio clients)."""
    backoff_ms = max(1, int(reconnect_max_s * 1000))
    return [("grpc.max_send_message_length", max_message_bytes),
            ("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.initial_reconnect_backoff_ms", min(100, backoff_ms)),
            ("grpc.min_reconnect_backoff_ms", min(100, backoff_ms)),
            ("grpc.max_reconnect_backoff_ms", backoff_ms)]


def end_request(robot_id: str, episode_id: str, outcome: str, episode_state: bytes) -> pb.EndEpisodeRequest:
    if outcome not in OUTCOMES:
        raise ValueError(f"outcome: expected one of {list(OUTCOMES)}, got {outcome!r}")
    return pb.EndEpisodeRequest(robot_id=robot_id, episode_id=episode_id, outcome=OUTCOMES[outcome],
                                episode_state=episode_state)


def _read_pem(path: str | None, field: str) -> bytes | None:
    if path is None:
        return None
    try:
        with open(path, "rb") as fh:
            return fh.read()
    except OSError as e:
        raise ValueError(f"{field}: expected a readable PEM file, got {path}: {e}") from None


def channel_credentials(root_cert: str | None = None, client_cert: str | None = None,
                        client_key: str | None = None) -> grpc.ChannelCredentials:
    """TLS credentials from PEM files: the CA to verify the sidecar by (None: the system roots),
    and for mutual TLS this client's certificate and key."""
    if (client_cert is None) != (client_key is None):
        raise ValueError("client_cert, client_key: expected both or neither, got only one")
    return grpc.ssl_channel_credentials(_read_pem(root_cert, "root_cert"),
                                        _read_pem(client_key, "client_key"),
                                        _read_pem(client_cert, "client_cert"))


def auth_metadata(token: str | None) -> tuple[tuple[str, str], ...]:
    """Call metadata carrying a bearer token (empty without one)."""
    return () if token is None else (("authorization", f"Bearer {token}"),)


class _Details(grpc.ClientCallDetails):
    def __init__(self, d: grpc.ClientCallDetails, metadata: list):
        self.method, self.timeout, self.credentials = d.method, d.timeout, d.credentials
        self.wait_for_ready, self.compression, self.metadata = d.wait_for_ready, d.compression, metadata


class TokenAuth(grpc.UnaryUnaryClientInterceptor, grpc.StreamStreamClientInterceptor):
    """Adds `authorization: Bearer <token>` to every call of a channel (TLS or not)."""

    def __init__(self, token: str):
        self._md = auth_metadata(token)

    def _details(self, d: grpc.ClientCallDetails) -> grpc.ClientCallDetails:
        return _Details(d, [*(d.metadata or ()), *self._md])

    def intercept_unary_unary(self, continuation, client_call_details, request):  # noqa: ANN001
        return continuation(self._details(client_call_details), request)

    def intercept_stream_stream(self, continuation, client_call_details, request_iterator):  # noqa: ANN001
        return continuation(self._details(client_call_details), request_iterator)


def status_of(err: grpc.RpcError) -> tuple[str, str]:
    """(status code name, details) of a failed call (a grpc.Call, or grpc.aio.AioRpcError)."""
    return err.code().name, err.details() or ""


class HelpClient(DecidingClient):
    """`HelpClient("127.0.0.1:50051", deadline_s=0.05, fail_safe="ask_for_help")`; a context manager.

    Security (the sidecar's --tls-* and --auth-token-file): `tls=True` (implied by `root_cert`)
    connects over TLS, verifying the sidecar by `root_cert` (PEM path; default the system roots);
    `client_cert` and `client_key` for mutual TLS; `token` is sent as `authorization: Bearer` on
    every call (the AdminService token, for `reload_model`, is a separate client's `token`).
    `strict=True` raises `RequestRejected` from `decide` for a step the sidecar refused (instead
    of a help decision with reason `rejected`); for development. `channel_options` are added to
    the channel's: `[("grpc.lb_policy_name", "round_robin")]` with a `dns:///` target of a
    headless Service balances every call over the replicas (deploy/SCALING.md).
    """

    def __init__(self, address: str, deadline_s: float = DEFAULT_DEADLINE_S,
                 fail_safe: str = "ask_for_help", max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
                 reconnect_max_s: float = 1.0, *, tls: bool = False, root_cert: str | None = None,
                 client_cert: str | None = None, client_key: str | None = None,
                 token: str | None = None, strict: bool = False,
                 channel_options: Sequence[tuple[str, Any]] = ()):
        self.address = address
        self.deadline_s = check_deadline(deadline_s)
        self.decider = StepDecider(fail_safe, strict)
        options = [*default_options(max_message_bytes, reconnect_max_s), *channel_options]
        if tls or root_cert is not None or client_cert is not None:
            creds = channel_credentials(root_cert, client_cert, client_key)
            self.channel = grpc.secure_channel(address, creds, options=options)
        else:
            self.channel = grpc.insecure_channel(address, options=options)
        calls = self.channel if token is None else grpc.intercept_channel(self.channel, TokenAuth(token))
        self.stub = pb_grpc.HelpServiceStub(calls)
        self.admin = pb_grpc.AdminServiceStub(calls)

    @property
    def timeout_s(self) -> float:
        """The per-call deadline (the earlier name of `deadline_s`)."""
        return self.deadline_s

    # -- control-loop calls: one HelpDecision per step, never an exception for an outage --

    def decide(self, request: pb.StepRequest, deadline_s: float | None = None) -> HelpDecision:
        """Score one step within the deadline; the fail-safe decides if the sidecar cannot."""
        start = time.monotonic()
        self.decider.prepare(request)
        try:
            reply = self.stub.ScoreStep(request, timeout=pick_deadline(self.deadline_s, deadline_s))
        except grpc.RpcError as e:
            return self.decider.failed(request, *status_of(e), time.monotonic() - start)
        return self.decider.answered(request, reply, time.monotonic() - start)

    def decide_steps(self, requests: Sequence[pb.StepRequest],
                     deadline_s: float | None = None) -> list[HelpDecision]:
        """Several robots' steps in one ScoreSteps call (at most one per robot and episode), one
        `HelpDecision` per request, in order, each as `decide` would give it; a call that fails
        as a whole (timeout, outage, over the size bound) is the fail-safe's for every step."""
        start = time.monotonic()
        self.decider.prepare_all(requests)
        try:
            response = self.stub.ScoreSteps(pb.ScoreStepsRequest(steps=requests),
                                            timeout=pick_deadline(self.deadline_s, deadline_s))
        except grpc.RpcError as e:
            return self.decider.failed_all(requests, *status_of(e), time.monotonic() - start)
        return self.decider.decide_results(requests, response.results, time.monotonic() - start)

    def open_stream(self, deadline_s: float | None = None) -> HelpStream:
        """A long-lived StreamSteps call with a per-step deadline (`insight_client.grpc_stream`)."""
        return HelpStream(self.stub, pick_deadline(self.deadline_s, deadline_s), self.decider)

    # -- plain RPCs: raise grpc.RpcError --

    def wait_ready(self, timeout_s: float = 5.0) -> None:
        grpc.channel_ready_future(self.channel).result(timeout=timeout_s)

    def score(self, request: pb.StepRequest) -> pb.StepReply:
        self.decider.prepare(request)
        try:
            reply = self.stub.ScoreStep(request, timeout=self.deadline_s)
        except grpc.RpcError:
            self.decider.unsent(request)
            raise
        self.decider.accepted(request, reply)
        return reply

    def score_steps(self, requests: Sequence[pb.StepRequest]) -> list[pb.ScoreStepsResult]:
        """The plain ScoreSteps RPC (raises grpc.RpcError when the call fails as a whole): per
        request, in order, its reply or its error entry; the episodes' states carried as `score`
        carries them."""
        self.decider.prepare_all(requests)
        try:
            response = self.stub.ScoreSteps(pb.ScoreStepsRequest(steps=requests), timeout=self.deadline_s)
        except grpc.RpcError:
            for request in requests:
                self.decider.unsent(request)
            raise
        for request, reply, _, _ in batch_entries(requests, response.results):
            if reply is None:
                self.decider.unsent(request)
            else:
                self.decider.accepted(request, reply)
        return list(response.results)

    def stream(self, requests: Iterable[pb.StepRequest],
               timeout_s: float | None = None) -> Iterator[pb.StepReply]:
        """Replies of a StreamSteps call, one per request, in order (`timeout_s` for the whole
        call). Lockstep: a request goes out once the previous one's reply (and state) is back."""
        sent: queue.SimpleQueue = queue.SimpleQueue()
        answered, ended = threading.Semaphore(0), threading.Event()

        def outgoing() -> Iterator[pb.StepRequest]:
            for i, request in enumerate(requests):
                while i and not answered.acquire(timeout=0.1):  # the previous reply, its state kept
                    if ended.is_set():
                        return
                self.decider.prepare(request)
                sent.put(request)
                yield request

        try:
            for reply in self.stub.StreamSteps(outgoing(), timeout=timeout_s):
                self.decider.accepted(sent.get(), reply)
                answered.release()
                yield reply
        finally:
            ended.set()

    def start_episode(self, robot_id: str, episode_id: str, task: str = "") -> pb.StartEpisodeReply:
        reply = self.stub.StartEpisode(pb.StartEpisodeRequest(robot_id=robot_id, episode_id=episode_id,
                                                              task=task), timeout=self.deadline_s)
        self.decider.episodes.started(robot_id, episode_id, reply.episode_state)
        return reply

    def end_episode(self, robot_id: str, episode_id: str, outcome: str = "unknown",
                    episode_state: bytes | None = None) -> pb.EpisodeSummary:
        """End the episode with its last state (the one this client kept, unless given)."""
        request = end_request(robot_id, episode_id, outcome,
                              self.decider.episodes.last(robot_id, episode_id) if episode_state is None
                              else episode_state)
        summary = self.stub.EndEpisode(request, timeout=self.deadline_s)
        self.decider.episodes.forget(robot_id, episode_id)
        return summary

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
