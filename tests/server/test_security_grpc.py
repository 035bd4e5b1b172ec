"""gRPC transport security (server/security.py) on a small real grpc.aio server of the test's own
on 127.0.0.1:0: TLS, mutual TLS, bearer tokens for scoring and AdminService, the exposure check.
Certificates are generated at test time (tests/server/certs.py)."""

from __future__ import annotations

import asyncio
from collections import Counter
from pathlib import Path

import grpc
import grpc.aio
import pytest
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from insight_client.aio_client import AsyncHelpClient
from insight_client.decision import RequestRejected
from insight_client.grpc_client import HelpClient, channel_credentials
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_client.proto.insight.v1 import help_pb2_grpc as pb_grpc
from insight_core.errors import InsightError
from insight_server.config import ServeConfig
from insight_server.security import (
    AuthInterceptor,
    Listener,
    TlsFiles,
    check_exposure,
    check_serve_exposure,
    is_loopback,
    read_token,
    read_tokens,
    server_credentials,
)

from .certs import Pki, make_pki

TOKEN = "scoring-token-0123456789abcdef"
ADMIN = "admin-token-fedcba9876543210xyz"


class Help(pb_grpc.HelpServiceServicer):
    async def ScoreStep(self, request, context):  # noqa: N802 (gRPC method name)
        return pb.StepReply(robot_id=request.robot_id, help=True)

    async def StreamSteps(self, request_iterator, context):  # noqa: N802
        async for r in request_iterator:
            yield pb.StepReply(robot_id=r.robot_id, help=True)


class Admin(pb_grpc.AdminServiceServicer):
    async def ReloadModel(self, request, context):  # noqa: N802
        return pb.ReloadModelReply(reloaded=True)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Pki:
    return make_pki(tmp_path_factory.mktemp("pki"))


async def _server(creds, auth: AuthInterceptor | None) -> tuple[grpc.aio.Server, int]:
    server = grpc.aio.server(interceptors=[auth] if auth else [])
    pb_grpc.add_HelpServiceServicer_to_server(Help(), server)
    pb_grpc.add_AdminServiceServicer_to_server(Admin(), server)
    health_pb2_grpc.add_HealthServicer_to_server(health.aio.HealthServicer(), server)
    port = (server.add_secure_port("127.0.0.1:0", creds) if creds is not None
            else server.add_insecure_port("127.0.0.1:0"))
    await server.start()
    return server, port


def _channel(port: int, creds) -> grpc.aio.Channel:
    target = f"127.0.0.1:{port}"
    return grpc.aio.secure_channel(target, creds) if creds else grpc.aio.insecure_channel(target)


async def _call(channel, rpc: str, token: str | None) -> str:
    md = (("authorization", f"Bearer {token}"),) if token else ()
    try:
        if rpc == "score":
            await pb_grpc.HelpServiceStub(channel).ScoreStep(pb.StepRequest(robot_id="r"), metadata=md,
                                                             timeout=5)
        elif rpc == "stream":
            call = pb_grpc.HelpServiceStub(channel).StreamSteps(metadata=md, timeout=5)
            await call.write(pb.StepRequest(robot_id="r"))
            await call.done_writing()
            async for _ in call:
                pass
        elif rpc == "reload":
            await pb_grpc.AdminServiceStub(channel).ReloadModel(pb.ReloadModelRequest(), metadata=md,
                                                                timeout=5)
        else:
            await health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=5)
        return "OK"
    except grpc.aio.AioRpcError as e:
        return e.code().name


def _run(server_creds, auth, cases):
    """[(client creds, rpc, token)] -> statuses, on a fresh server."""
    async def main():
        server, port = await _server(server_creds, auth)
        try:
            out = []
            for client_creds, rpc, token in cases:
                async with _channel(port, client_creds) as ch:
                    out.append(await _call(ch, rpc, token))
            return out
        finally:
            await server.stop(0)
    return asyncio.run(main())


def test_auth_matrix_scoring_and_admin_tokens():
    rejects: Counter = Counter()
    auth = AuthInterceptor(TOKEN, ADMIN, admin_allowed=False, on_reject=lambda r: rejects.update([r]))
    cases = [  # (rpc, token) -> status
        ("score", None, "UNAUTHENTICATED"), ("score", "wrong-token-0123456789", "UNAUTHENTICATED"),
        ("score", TOKEN, "OK"), ("score", ADMIN, "UNAUTHENTICATED"),
        ("stream", None, "UNAUTHENTICATED"), ("stream", TOKEN, "OK"),
        ("reload", None, "UNAUTHENTICATED"), ("reload", TOKEN, "UNAUTHENTICATED"), ("reload", ADMIN, "OK"),
        ("health", None, "OK"),  # probes carry no secret
    ]
    got = _run(None, auth, [(None, rpc, tok) for rpc, tok, _ in cases])
    assert got == [want for *_, want in cases]
    assert rejects == {"unauthenticated": 6}


def test_label_service_takes_the_admin_token():
    from insight_server.security import decide

    md = lambda tok: (("authorization", f"Bearer {tok}"),)  # noqa: E731
    label = "/insight.v1.LabelService/LabelSteps"
    assert decide(label, md(TOKEN), TOKEN, ADMIN, False) == ("UNAUTHENTICATED", "unauthenticated")
    assert decide(label, md(ADMIN), TOKEN, ADMIN, False) is None
    assert decide(label, (), TOKEN, None, False) == ("PERMISSION_DENIED", "admin_disabled")
    assert decide("/insight.v1.HelpService/ScoreStep", md(TOKEN), TOKEN, ADMIN, False) is None


@pytest.mark.parametrize(("admin_allowed", "want"), [(False, "PERMISSION_DENIED"), (True, "OK")])
def test_admin_without_admin_token_runs_only_on_loopback(admin_allowed, want):
    rejects: Counter = Counter()
    auth = AuthInterceptor(None, None, admin_allowed, on_reject=lambda r: rejects.update([r]))
    assert _run(None, auth, [(None, "reload", None), (None, "score", None)]) == [want, "OK"]
    assert rejects == ({} if admin_allowed else {"admin_disabled": 1})


def test_tls_refuses_a_plaintext_client_and_serves_a_verified_one(pki):
    creds = server_credentials(TlsFiles(str(pki.server_cert), str(pki.server_key)))
    good = channel_credentials(root_cert=str(pki.ca))
    untrusting = grpc.ssl_channel_credentials(pki.read("rogue_cert"))  # trusts another root
    got = _run(creds, AuthInterceptor(TOKEN, ADMIN, False),
               [(None, "health", None), (untrusting, "health", None), (good, "score", TOKEN),
                (good, "score", None)])
    assert got == ["UNAVAILABLE", "UNAVAILABLE", "OK", "UNAUTHENTICATED"]


def test_mutual_tls_refuses_missing_and_wrong_client_certificates(pki):
    creds = server_credentials(TlsFiles(str(pki.server_cert), str(pki.server_key), str(pki.ca)))
    no_cert = channel_credentials(root_cert=str(pki.ca))
    rogue = channel_credentials(str(pki.ca), str(pki.rogue_cert), str(pki.rogue_key))
    good = channel_credentials(str(pki.ca), str(pki.client_cert), str(pki.client_key))
    got = _run(creds, None, [(no_cert, "score", None), (rogue, "score", None), (good, "score", None)])
    assert got == ["UNAVAILABLE", "UNAVAILABLE", "OK"]


def test_tls_file_errors_name_the_field(tmp_path, pki):
    with pytest.raises(InsightError, match="tls_key: expected tls_cert and tls_key given together"):
        TlsFiles(str(pki.server_cert))
    with pytest.raises(InsightError, match="tls_client_ca"):
        TlsFiles(client_ca=str(pki.ca))
    with pytest.raises(InsightError, match="tls_cert: expected a readable PEM file"):
        server_credentials(TlsFiles(str(tmp_path / "missing.pem"), str(pki.server_key)))
    short = tmp_path / "t"
    short.write_text("abc\n")
    with pytest.raises(ValueError, match="auth_token_file: expected tokens of at least 16"):
        read_token(str(short))
    short.write_text(f"  {TOKEN}\n")
    assert read_token(str(short)) == TOKEN
    short.write_text(f"{TOKEN}\n\n{ADMIN}\n")  # two accepted while rotating
    assert read_tokens(str(short)) == (TOKEN, ADMIN)
    short.write_text("")
    with pytest.raises(ValueError, match="an empty file"):
        read_tokens(str(short))


def test_two_tokens_during_rotation():
    auth = AuthInterceptor((TOKEN, ADMIN + "-new"), None, admin_allowed=False)
    got = _run(None, auth, [(None, "score", TOKEN), (None, "score", ADMIN + "-new"), (None, "score", ADMIN)])
    assert got == ["OK", "OK", "UNAUTHENTICATED"]


@pytest.mark.parametrize(("address", "loopback"), [
    ("127.0.0.1:50051", True), ("localhost:1", True), ("[::1]:5", True), ("tcp/127.0.0.1:7447", True),
    ("0.0.0.0:50051", False), ("[::]:50051", False), ("tls/0.0.0.0:7447", False), ("sidecar:50051", False),
    ("10.0.0.4:9464", False),
])
def test_is_loopback(address, loopback):
    assert is_loopback(address) is loopback


def _files(tmp_path: Path, pki: Pki) -> dict:
    tok = tmp_path / "token"
    tok.write_text(TOKEN)
    return {"tls_cert": str(pki.server_cert), "tls_key": str(pki.server_key), "auth_token_file": str(tok)}


def test_exposure_check_refuses_unprotected_public_listeners(tmp_path, pki):
    check_serve_exposure(ServeConfig())  # the defaults are loopback only
    with pytest.raises(InsightError) as info:
        check_serve_exposure(ServeConfig(grpc_address="0.0.0.0:50051"))
    msg = str(info.value)
    assert "\n" not in msg and "0.0.0.0:50051 without TLS and without a token" in msg
    assert "--allow-insecure grpc" in msg
    secure = _files(tmp_path, pki)
    check_serve_exposure(ServeConfig(grpc_address="0.0.0.0:50051", **secure))
    with pytest.raises(InsightError, match="zenoh listener"):  # plain tcp Zenoh beyond loopback
        check_serve_exposure(ServeConfig(zenoh_endpoint="tcp/0.0.0.0:7447", **secure))
    with pytest.raises(InsightError, match="metrics listener"):
        check_serve_exposure(ServeConfig(metrics_address="0.0.0.0:9464", **secure))
    check_serve_exposure(ServeConfig(metrics_address="0.0.0.0:9464", allow_insecure=("metrics",)))
    check_serve_exposure(ServeConfig(zenoh_endpoint="tls/0.0.0.0:7447", tls_client_ca=str(pki.ca), **secure))
    with pytest.raises(InsightError, match="allow_insecure"):
        check_exposure([Listener("grpc", "0.0.0.0:1", False, False)], ("grcp",))



def _status(fn) -> str:
    try:
        fn()
        return "OK"
    except grpc.RpcError as e:
        return e.code().name
    except RequestRejected as e:  # decide() with strict=True: a refusal raised, never hidden
        return f"rejected {e.code}"


def test_the_clients_carry_tls_and_the_token(pki):
    """HelpClient (a channel interceptor) and AsyncHelpClient (call metadata) against mTLS + token."""
    creds = server_credentials(TlsFiles(str(pki.server_cert), str(pki.server_key), str(pki.ca)))
    tls = {"root_cert": str(pki.ca), "client_cert": str(pki.client_cert), "client_key": str(pki.client_key)}
    req = pb.StepRequest(robot_id="r")

    def sync_calls(port: int) -> list[str]:
        out = []
        for token in (TOKEN, None):
            with HelpClient(f"127.0.0.1:{port}", deadline_s=5, token=token, strict=True, **tls) as c:
                out += [_status(lambda: c.score(req)), _status(lambda: list(c.stream([req], timeout_s=5))),
                        _status(lambda: c.decide(req))]
        return out

    async def async_calls(port: int) -> list[str]:
        out = []
        for token in (TOKEN, "wrong-token-0123456789"):
            async with AsyncHelpClient(f"127.0.0.1:{port}", deadline_s=5, token=token, strict=True,
                                       **tls) as c:
                try:
                    await c.score(req)
                    out.append("OK")
                except grpc.aio.AioRpcError as e:
                    out.append(e.code().name)
                stream = c.open_stream()
                try:
                    out.append((await stream.decide(req)).source)
                except RequestRejected as e:
                    out.append(f"rejected {e.code}")
                finally:
                    stream.close()
        return out

    async def main():
        server, port = await _server(creds, AuthInterceptor(TOKEN, ADMIN, False))
        try:
            return await async_calls(port), await asyncio.to_thread(sync_calls, port)
        finally:
            await server.stop(0)

    aio, sync = asyncio.run(main())
    assert aio == ["OK", "sidecar", "UNAUTHENTICATED", "rejected UNAUTHENTICATED"]
    assert sync == ["OK", "OK", "OK", "UNAUTHENTICATED", "UNAUTHENTICATED", "rejected UNAUTHENTICATED"]


def test_wired_into_the_real_server(pki, tmp_path):
    """server_credentials + AuthInterceptor on the sidecar's own build_grpc_server and a real core:
    what `insight serve` will run. Refusals land in insight_requests_rejected_total."""
    from prometheus_client import CollectorRegistry

    from insight_client.payload import features_request
    from insight_core.scoring import Scorer
    from insight_server.config import GrpcOptions
    from insight_server.grpc_server import build_grpc_server
    from insight_server.model_holder import ModelHolder
    from insight_server.prometheus import Metrics
    from insight_server.service import ScoringCore

    from .conftest import make_steps, write_checkpoint

    path = write_checkpoint(tmp_path / "m", 0)
    registry = CollectorRegistry()
    metrics = Metrics(registry)
    core = ScoringCore(ModelHolder(Scorer.from_checkpoint(path), path, metrics), metrics)
    auth = AuthInterceptor(TOKEN, ADMIN, admin_allowed=False,
                           on_reject=lambda reason: metrics.rejected.labels(reason).inc())
    creds = server_credentials(TlsFiles(str(pki.server_cert), str(pki.server_key), str(pki.ca)))
    server, port = build_grpc_server(core, GrpcOptions(address="127.0.0.1:0"), server_credentials=creds,
                                     interceptors=[auth])
    tls = {"root_cert": str(pki.ca), "client_cert": str(pki.client_cert), "client_key": str(pki.client_key)}
    req = features_request(make_steps(1)[0], "robot-1", "e-wired", 0)
    try:
        with HelpClient(f"127.0.0.1:{port}", deadline_s=5, token=TOKEN, **tls) as c:
            d = c.decide(req)
            assert d.scored and d.source == "sidecar"
            assert _status(lambda: c.reload_model()) == "UNAUTHENTICATED"
        with HelpClient(f"127.0.0.1:{port}", deadline_s=5, token=ADMIN, **tls) as admin:
            assert admin.reload_model().reloaded
        with HelpClient(f"127.0.0.1:{port}", deadline_s=5, **tls) as anon:
            refused = anon.decide(req)  # without the token: help, reason rejected, never proceed
            assert refused.help and refused.reason == "rejected"
            assert refused.error.startswith("UNAUTHENTICATED")
        with HelpClient(f"127.0.0.1:{port}", deadline_s=2, token=TOKEN, root_cert=str(pki.ca)) as no_cert:
            assert no_cert.decide(req).error.startswith("UNAVAILABLE")  # mTLS: the fail-safe decides
        counted = registry.get_sample_value("insight_requests_rejected_total", {"reason": "unauthenticated"})
        assert counted == 2
    finally:
        server.stop(0.5)
        core.close()
