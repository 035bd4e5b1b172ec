"""An openpi-compatible websocket policy server (REFERENCE.md section 3) for any openpi policy.

Speaks what openpi-client's `WebsocketClientPolicy` expects: on connect the policy's metadata is
sent first; then each binary frame is an observation and each reply an action dict (msgpack with
numpy arrays, `insight_client.openpi_msgpack`), no compression; every reply carries
`server_timing: {infer_ms, prev_total_ms}` (the latter from the second reply on). Plain HTTP
`GET /healthz` answers `200 OK`. On an exception the error is sent as a text frame (the client
raises it) and the socket is closed with 1011; unlike openpi's server the frame carries the
exception's message, not the traceback (which goes to the log). The policy is called in a worker
thread, one call at a time, so `/healthz` answers during inference. `websockets` is imported
when serving (`pip install websockets`).
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from insight_client.openpi_msgpack import packb, unpackb

log = logging.getLogger(__name__)


def _websockets() -> Any:
    try:
        import websockets.asyncio.server as ws_server
    except ImportError:
        raise ImportError("the openpi policy server needs websockets: pip install 'websockets>=13'") from None
    return ws_server


class PolicyServer:
    """`PolicyServer(policy, "127.0.0.1", 8000).run()`; `with server.running() as port:` in a thread."""

    def __init__(self, policy: Any, host: str = "127.0.0.1", port: int = 8000):
        self.policy, self.host, self.port = policy, host, port
        self._lock = threading.Lock()  # one inference at a time across connections

    def _infer(self, obs: dict) -> dict:
        with self._lock:
            return dict(self.policy.infer(obs))

    async def _handle(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        await ws.send(packb(dict(getattr(self.policy, "metadata", {}) or {})))
        prev_total_s: float | None = None
        while True:
            try:
                frame = await ws.recv()
            except ConnectionClosed:
                return
            start = time.monotonic()
            try:
                obs = unpackb(frame) if isinstance(frame, bytes) else None
                if not isinstance(obs, dict):
                    raise ValueError("observation: expected a msgpack map in a binary frame")
                action = await asyncio.to_thread(self._infer, obs)
                timing = {"infer_ms": (time.monotonic() - start) * 1e3}
                if prev_total_s is not None:
                    timing["prev_total_ms"] = prev_total_s * 1e3
                action["server_timing"] = timing
                await ws.send(packb(action))
            except ConnectionClosed:
                return
            except Exception as e:
                log.exception("policy inference failed")
                await ws.send(f"{type(e).__name__}: {e}")
                await ws.close(code=1011, reason="internal server error (message in the previous frame)")
                return
            prev_total_s = time.monotonic() - start

    @staticmethod
    def _health(connection: Any, request: Any) -> Any:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    async def serve(self, on_listening: Callable[[int], None] | None = None,
                    stop: asyncio.Event | None = None) -> None:
        """Serve until `stop` is set (forever without one); `self.port` is the bound port."""
        ws_server = _websockets()
        async with ws_server.serve(self._handle, self.host, self.port, compression=None, max_size=None,
                                   process_request=self._health) as server:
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
