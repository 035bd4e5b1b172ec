"""Transport security of the sidecar: TLS / mutual-TLS credentials, bearer-token auth for gRPC,
and the exposure check that refuses an unprotected non-loopback listener.

Wiring (server/app.py):

    creds = server_credentials(config)                       # None: plaintext
    auth = AuthInterceptor(read_tokens(config.auth_token_file),
                           read_tokens(config.admin_token_file, "admin_token_file"),
                           admin_allowed=is_loopback(config.grpc_address),
                           on_reject=lambda reason: metrics.rejected.labels(reason).inc())
    check_serve_exposure(config)                              # before anything listens
    build_grpc_server(core, options, server_credentials=creds, interceptors=[auth])
    ZenohBridge(core, [config.zenoh_endpoint], ..., tls=zenoh_tls(config))
    start_metrics_server(port, addr=host, registry=registry)  # insight_server.metrics_http,
                                                              # instead of prometheus_client's

What a token grants, rotation and logging: deploy/SECURITY.md.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from insight_client.net import MIN_TOKEN_CHARS, bearer, is_loopback, read_token, read_tokens, token_ok
from insight_core.errors import InsightError

log = logging.getLogger(__name__)

ADMIN_SERVICE = "insight.v1.AdminService"
# Operator services: the admin token (labels decide what the next model learns, like a reload).
ADMIN_SERVICES = frozenset({ADMIN_SERVICE, "insight.v1.LabelService"})
# Services any caller may use: the health check (kubelet probes, load balancers) carries nothing.
OPEN_SERVICES = frozenset({"grpc.health.v1.Health"})
LISTENERS = ("grpc", "zenoh", "metrics", "openpi")
__all__ = ["MIN_TOKEN_CHARS", "AuthInterceptor", "Listener", "TlsFiles", "check_exposure",
           "check_serve_exposure", "is_loopback", "read_token", "read_tokens", "server_credentials",
           "zenoh_tls"]


def _read(path: str, field: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise InsightError(field, "a readable PEM file", f"{path}: {e}") from None


@dataclass(frozen=True)
class TlsFiles:
    """PEM files of a TLS listener: its certificate chain and key, and (mTLS) the CA its clients'
    certificates must chain to."""

    cert: str | None = None
    key: str | None = None
    client_ca: str | None = None

    def __post_init__(self) -> None:
        if (self.cert is None) != (self.key is None):
            raise InsightError("tls_key" if self.key is None else "tls_cert",
                               "tls_cert and tls_key given together", "only one of them")
        if self.client_ca is not None and self.cert is None:
            raise InsightError("tls_client_ca", "tls_cert and tls_key as well (mutual TLS is TLS)",
                               "a client CA alone")

    @property
    def enabled(self) -> bool:
        return self.cert is not None

    @classmethod
    def of(cls, config: Any) -> TlsFiles:
        """From a ServeConfig (or anything with tls_cert, tls_key, tls_client_ca)."""
        return cls(config.tls_cert, config.tls_key, config.tls_client_ca)


def server_credentials(config: Any) -> Any:
    """grpc.ServerCredentials for the config's TLS files (mTLS with a client CA); None: plaintext."""
    tls = config if isinstance(config, TlsFiles) else TlsFiles.of(config)
    if not tls.enabled:
        return None
    import grpc

    ca = _read(tls.client_ca, "tls_client_ca") if tls.client_ca else None
    return grpc.ssl_server_credentials([(_read(tls.key, "tls_key"), _read(tls.cert, "tls_cert"))],
                                       root_certificates=ca, require_client_auth=ca is not None)


def bearer_of(metadata: Sequence[tuple[str, Any]] | None) -> str | None:
    """The bearer token of a call's `authorization` metadata entry."""
    for key, value in metadata or ():
        if key.lower() == "authorization":
            return bearer(value)
    return None


class _RateLimitedLog:
    """At most one warning per `period_s` per reason, with the count suppressed meanwhile."""

    def __init__(self, period_s: float = 10.0):
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warn(self, reason: str, method: str) -> None:
        now = time.monotonic()
        if now - self._last.get(reason, -1e9) < self.period_s:
            self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
            return
        self._last[reason] = now
        log.warning("request refused", extra={"reason": reason, "method": method,
                                              "suppressed_since_last": self._suppressed.pop(reason, 0)})


Tokens = str | Sequence[str] | None  # one token, or several accepted at once (rotation)


def decide(method: str, metadata: Sequence[tuple[str, Any]] | None, scoring_token: Tokens,
           admin_token: Tokens, admin_allowed: bool) -> tuple[str, str] | None:
    """None when `method` may run; else (status code name, reject reason)."""
    service = method.strip("/").split("/")[0]
    if service in OPEN_SERVICES:
        return None
    if service in ADMIN_SERVICES:
        if admin_token is None:
            return None if admin_allowed else ("PERMISSION_DENIED", "admin_disabled")
        return None if token_ok(admin_token, bearer_of(metadata)) else ("UNAUTHENTICATED", "unauthenticated")
    return None if token_ok(scoring_token, bearer_of(metadata)) else ("UNAUTHENTICATED", "unauthenticated")


_MESSAGES = {
    "unauthenticated": "authorization: expected 'Bearer <token>' with a valid token, got none or a wrong one",
    "admin_disabled": "AdminService / LabelService: expected an admin token configured "
                      "(--admin-token-file) or a loopback-only listener, got neither (they are off)",
}


def _grpc_aio() -> Any:
    import grpc.aio

    return grpc.aio


class AuthInterceptor(_grpc_aio().ServerInterceptor):
    """Bearer-token auth for a grpc.aio server.

    `scoring_token` guards every service but health (None: no token needed; several tokens: any
    of them, for rotation, see read_tokens); `admin_token` guards the operator services
    (insight.v1.AdminService, insight.v1.LabelService); without one, they run only when
    `admin_allowed` (the listener is loopback-only). A refused call gets UNAUTHENTICATED (or
    PERMISSION_DENIED), its bytes are never parsed, `on_reject(reason)` counts it, and a warning
    is logged at most every 10 s per reason. Tokens are compared with hmac.compare_digest.
    """

    def __init__(self, scoring_token: Tokens, admin_token: Tokens, admin_allowed: bool,
                 on_reject: Callable[[str], None] | None = None):
        self.scoring_token = scoring_token
        self.admin_token = admin_token
        self.admin_allowed = admin_allowed
        self.on_reject = on_reject
        self._log = _RateLimitedLog()

    async def intercept_service(self, continuation: Any, handler_call_details: Any) -> Any:
        method = handler_call_details.method
        refused = decide(method, handler_call_details.invocation_metadata, self.scoring_token,
                         self.admin_token, self.admin_allowed)
        handler = await continuation(handler_call_details)
        if refused is None or handler is None:
            return handler
        code, reason = refused
        if self.on_reject is not None:
            self.on_reject(reason)
        self._log.warn(reason, method)
        return _refusing(handler, code, _MESSAGES[reason])


def _refusing(handler: Any, code: str, message: str) -> Any:
    """A handler of the same shape as `handler` that aborts with `code` without parsing the request."""
    import grpc

    status = grpc.StatusCode[code]

    async def unary(request: Any, context: Any) -> Any:
        await context.abort(status, message)

    async def streaming(request_iterator: Any, context: Any) -> Any:
        await context.abort(status, message)
        yield  # pragma: no cover (an async generator that never yields)

    if handler.unary_unary:
        return grpc.unary_unary_rpc_method_handler(unary)
    if handler.unary_stream:
        return grpc.unary_stream_rpc_method_handler(streaming)
    if handler.stream_unary:
        return grpc.stream_unary_rpc_method_handler(unary)
    return grpc.stream_stream_rpc_method_handler(streaming)


# --- exposure -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Listener:
    """One listening socket and what protects it."""

    name: str  # one of LISTENERS
    address: str  # host:port, or a Zenoh endpoint
    tls: bool  # traffic encrypted, server authenticated
    authenticated: bool  # callers must prove who they are (a token, or a client certificate)


def exposure_problems(listeners: Sequence[Listener],
                      allow_insecure: Sequence[str] = ()) -> list[InsightError]:
    """One error per non-loopback listener lacking TLS or authentication (and not allowed insecure)."""
    allowed = set(allow_insecure)
    out = []
    for li in listeners:
        if is_loopback(li.address) or li.name in allowed or "all" in allowed:
            continue
        missing = [what for what, ok in (("TLS", li.tls), ("a token", li.authenticated)) if not ok]
        if missing:
            out.append(InsightError(
                f"{li.name} listener", "TLS and a token (or a loopback-only address)",
                f"{li.address} without {' and without '.join(missing)} "
                f"(pass --allow-insecure {li.name} to accept)"))
    return out


def check_exposure(listeners: Sequence[Listener], allow_insecure: Sequence[str] = ()) -> None:
    """Refuse to start (InsightError, one line) when a listener is exposed unprotected."""
    bad = [a for a in allow_insecure if a not in (*LISTENERS, "all")]
    if bad:
        raise InsightError("allow_insecure", f"names among {[*LISTENERS, 'all']}", bad)
    problems = exposure_problems(listeners, allow_insecure)
    if problems:
        raise problems[0]


def serve_listeners(config: Any) -> list[Listener]:
    """The listeners `insight serve` opens for a ServeConfig (disabled ones left out)."""
    tls = TlsFiles.of(config)
    token = config.auth_token_file is not None
    out = []
    if config.grpc_address != "none":
        out.append(Listener("grpc", config.grpc_address, tls.enabled, token or tls.client_ca is not None))
    if config.zenoh_endpoint != "none":
        secure = config.zenoh_endpoint.startswith(("tls/", "quic/")) and tls.enabled
        out.append(Listener("zenoh", config.zenoh_endpoint, secure, secure and tls.client_ca is not None))
    if config.metrics_address != "none":
        out.append(Listener("metrics", config.metrics_address, False, False))
    return out


def zenoh_tls(config: Any) -> Any:
    """The bridge's ZenohTls for a ServeConfig: the --tls-* files on a tls/ (or quic/) endpoint,
    mutual with --tls-client-ca, access control with --zenoh-allowed-names; None for a plain
    endpoint."""
    from insight_client.zenoh_client import ZenohTls

    tls = TlsFiles.of(config)
    if not (config.zenoh_endpoint.startswith(("tls/", "quic/")) and tls.enabled):
        return None
    mtls = tls.client_ca is not None
    names = tuple(config.zenoh_allowed_names) if mtls else ()
    if config.zenoh_allowed_names and not mtls:
        raise InsightError("zenoh_allowed_names", "tls_client_ca as well (names come from client "
                           "certificates)", list(config.zenoh_allowed_names))
    return ZenohTls(root_ca=tls.client_ca, cert=tls.cert, key=tls.key, mtls=mtls, allowed_common_names=names)


def check_serve_exposure(config: Any) -> None:
    """check_exposure for `insight serve`'s listeners and its --allow-insecure."""
    check_exposure(serve_listeners(config), tuple(config.allow_insecure))

