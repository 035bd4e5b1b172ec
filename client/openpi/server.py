"""An openpi-compatible websocket policy server (REFERENCE.md section 3) for any openpi policy.

Speaks what openpi-client's `WebsocketClientPolicy` expects: on connect the policy's metadata is
sent first; then each binary frame is an observation and each reply an action dict (msgpack with
numpy arrays, `insight_client.openpi.msgpack`), no compression; every reply carries
`server_timing: {infer_ms, prev_total_ms}` (the latter from the second reply on). Plain HTTP
`GET /healthz` answers `200 OK`. On an exception the error is sent as a text frame (the client
raises it) and the socket is closed with 1011; unlike openpi's server the frame carries the
exception's message, not the traceback (which goes to the log). The policy is called in a worker
thread, one call at a time, so `/healthz` answers during inference. `websockets` is imported
when serving (`pip install websockets`).

Hardening: frames over `max_frame_bytes` close the connection (1009) before they are buffered;
with `token` every websocket upgrade must carry `Authorization: Api-Key <token>` (what
openpi-client's `api_key` sends) or `Bearer <token>`, else HTTP 401 (counted in `rejected`);
`ssl` (an `ssl.SSLContext`, see `server_ssl_context`) serves wss://. A policy with a
`for_connection()` method (HelpGatedPolicy) gets one per connection, so one connection's episode
state or bad frame never affects another. A non-loopback host without TLS and a token refuses to
start unless `allow_insecure`.
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import logging
import signal
import ssl as _ssl
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from insight_client.net import bearer, is_loopback, token_ok
from insight_client.openpi.msgpack import packb, unpackb
from insight_core.errors import InsightError

# Largest observation frame (openpi observations: a few camera images, well under this).
DEFAULT_MAX_FRAME_BYTES = 32 * 1024 * 1024

log = logging.getLogger(__name__)


def _websockets() -> Any:
    try:
        import websockets.asyncio.server as ws_server
    except ImportError:
        raise ImportError("the openpi policy server needs websockets: pip install 'websockets>=13'") from None
    return ws_server


def server_ssl_context(cert: str, key: str, client_ca: str | None = None) -> _ssl.SSLContext:
    """TLS for wss:// from PEM files; with `client_ca`, clients must present a certificate from it."""
    ctx = _ssl.SSLContext(_ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = _ssl.TLSVersion.TLSv1_2
    ctx.load_cert_chain(cert, key)
    if client_ca is not None:
        ctx.load_verify_locations(client_ca)
        ctx.verify_mode = _ssl.CERT_REQUIRED
    return ctx


def _observation(frame: object) -> dict:
    """One frame's observation; any frame that does not decode is bad input (InsightError, one
    line naming the field), refused and counted as a bad frame, never logged as a traceback."""
    if not isinstance(frame, bytes):
        raise InsightError("observation", "a msgpack map in a binary frame", "a text frame")
    try:
        obs = unpackb(frame)
    except InsightError:
        raise
    except Exception as e:  # the codec raises InsightError only; anything else is still the frame's
        got = " ".join(f"{type(e).__name__}: {e}".split())[:200]
        raise InsightError("frame", "a msgpack-numpy message", got) from None
    if not isinstance(obs, dict):
        raise InsightError("observation", "a msgpack map in a binary frame",
                           f"a msgpack {type(obs).__name__}")
    return obs


class PolicyServer:
    """`PolicyServer(policy, "127.0.0.1", 8000).run()`; `with server.running() as port:` in a thread."""

    def __init__(self, policy: Any, host: str = "127.0.0.1", port: int = 8000, *,
                 max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES, token: str | Sequence[str] | None = None,
                 ssl: _ssl.SSLContext | None = None, allow_insecure: bool = False):
        if not isinstance(max_frame_bytes, int) or max_frame_bytes < 1:
            raise ValueError(f"max_frame_bytes: expected an integer >= 1, got {max_frame_bytes!r}")
        self.policy, self.host, self.port = policy, host, port
        self.max_frame_bytes, self.token, self.ssl = max_frame_bytes, token, ssl
        self.allow_insecure = allow_insecure
        self.rejected: Counter[str] = Counter()  # refused upgrades and frames, by reason
        self._lock = threading.Lock()  # one inference at a time across connections

    def check_exposure(self) -> None:
        """InsightError (one line) for a non-loopback host without TLS and a token."""
        if is_loopback(self.host) or self.allow_insecure:
            return
        missing = [what for what, ok in (("TLS", self.ssl is not None), ("a token", self.token is not None))
                   if not ok]
        if missing:
            raise InsightError("openpi listener", "TLS and a token (or a loopback-only address)",
                               f"{self.host} without {' and without '.join(missing)} "
                               "(pass --allow-insecure to accept)")

    def _infer(self, policy: Any, obs: dict) -> dict:
        with self._lock:
            return dict(policy.infer(obs))

    async def _handle(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        fork = getattr(self.policy, "for_connection", None)
        policy = fork() if callable(fork) else self.policy  # this connection's own state
        await ws.send(packb(dict(getattr(policy, "metadata", {}) or {})))
        prev_total_s: float | None = None
        while True:
            try:
                frame = await ws.recv()
            except ConnectionClosed as e:
                if e.sent is not None and e.sent.code == 1009:
                    self.rejected["too_large"] += 1  # over max_frame_bytes: closed by websockets
                return
            start = time.monotonic()
            try:
                obs = _observation(frame)
                action = await asyncio.to_thread(self._infer, policy, obs)
                timing = {"infer_ms": (time.monotonic() - start) * 1e3}
                if prev_total_s is not None:
                    timing["prev_total_ms"] = prev_total_s * 1e3
                action["server_timing"] = timing
                await ws.send(packb(action))
            except ConnectionClosed:
                return
            except Exception as e:
                if isinstance(e, ValueError):  # bad input (a frame that does not decode, InsightError,
                    # RequestRejected): one line, no traceback
                    self.rejected["bad_frame"] += 1
                    n = self.rejected["bad_frame"]
                    if n & (n - 1) == 0:  # the 1st, 2nd, 4th, ...: bounded log volume under a flood
                        log.warning("frame refused", extra={"error": str(e)[:300], "refused": n})
                else:
                    log.exception("policy inference failed")
                await ws.send(f"{type(e).__name__}: {e}"[:1000])
                await ws.close(code=1011, reason="internal server error (message in the previous frame)")
                return
            prev_total_s = time.monotonic() - start

    def _health(self, connection: Any, request: Any) -> Any:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if not token_ok(self.token, bearer(request.headers.get("Authorization"))):
            self.rejected["unauthenticated"] += 1
            n = self.rejected["unauthenticated"]
            if n & (n - 1) == 0:  # the 1st, 2nd, 4th, 8th, ...: bounded log volume under a flood
                log.warning("openpi connection refused: missing or wrong token", extra={"refused": n})
            return connection.respond(http.HTTPStatus.UNAUTHORIZED,
                                      "Authorization: expected 'Api-Key <token>' or 'Bearer <token>' "
                                      "with a valid token\n")
        return None

    async def serve(self, on_listening: Callable[[int], None] | None = None,
                    stop: asyncio.Event | None = None) -> None:
        """Serve until `stop` is set (forever without one); `self.port` is the bound port."""
        self.check_exposure()
        ws_server = _websockets()
        async with ws_server.serve(self._handle, self.host, self.port, compression=None,
                                   max_size=self.max_frame_bytes, process_request=self._health,
                                   ssl=self.ssl) as server:
            self.port = next(s.getsockname()[1] for s in server.sockets)
            log.info("openpi policy server listening", extra={"host": self.host, "port": self.port})
            if on_listening is not None:
                on_listening(self.port)
            await (stop.wait() if stop is not None else asyncio.Future())

    def run(self, on_listening: Callable[[int], None] | None = None) -> None:
        """Serve in this thread until SIGINT or SIGTERM."""

        async def main() -> None:
            stop = asyncio.Event()
            for sig in (signal.SIGINT, signal.SIGTERM):
                asyncio.get_running_loop().add_signal_handler(sig, stop.set)
            await self.serve(on_listening, stop)

        asyncio.run(main())

    @contextlib.contextmanager
    def running(self, timeout_s: float = 10.0) -> Iterator[int]:
        """Serve in a background thread; yields the bound port (use port 0 for a free one)."""
        started = threading.Event()
        loop = asyncio.new_event_loop()
        stop = asyncio.Event()
        errors: list[BaseException] = []

        def main() -> None:
            try:
                loop.run_until_complete(self.serve(lambda _: started.set(), stop))
            except BaseException as e:  # reported to the caller below
                errors.append(e)
                started.set()
            finally:
                loop.close()

        thread = threading.Thread(target=main, daemon=True, name="openpi-server")
        thread.start()
        if not started.wait(timeout_s) or errors:
            raise RuntimeError(f"openpi policy server did not start: {errors}")
        try:
            yield self.port
        finally:
            loop.call_soon_threadsafe(stop.set)
            thread.join(timeout_s)
