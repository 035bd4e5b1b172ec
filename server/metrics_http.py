"""`/metrics` on one event-loop thread with a bounded number of connections and an idle timeout.

prometheus_client's `start_http_server` holds one thread per open connection (800 idle
connections gave 843 threads). This server is a drop-in for it: `start_metrics_server(port,
addr, registry)` returns `(server, thread)`, the server has `server_port`, `shutdown()` and
`server_close()`. Each connection gets `idle_timeout_s` to send its request line and headers,
then it is closed. `max_connections` bounds the open ones (memory): a new connection beyond it
sheds the oldest connection still waiting for its request (counted in `shed`), so idle sockets
cannot lock a scrape out; only when every open one is being answered is the new one closed at
once (counted in `refused`). `GET /metrics` (and `/`) is answered with the text exposition
format, `GET /livez` with `ok` (the process answers: the liveness probe, which stays ok while
the sidecar drains); anything else is 404 or 405.
"""

from __future__ import annotations

import asyncio
import threading
from collections import OrderedDict
from typing import Any

from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

MAX_REQUEST_BYTES = 8192  # request line + headers
BACKLOG = 1024  # connections the kernel queues before they are accepted (and perhaps shed)


class MetricsServer:
    def __init__(self, registry: Any, addr: str, port: int, max_connections: int, idle_timeout_s: float):
        self.registry, self.max_connections, self.idle_timeout_s = registry, max_connections, idle_timeout_s
        self.open = 0  # connections open now
        self.refused = 0  # connections closed at once: over max_connections, none of them idle
        self.shed = 0  # idle connections closed to admit a new one
        self._idle: OrderedDict[asyncio.Task, asyncio.StreamWriter] = OrderedDict()  # oldest first
        self._shed: set[asyncio.Task] = set()  # shed, already counted off `open`
        self.loop = asyncio.new_event_loop()
        self._server = self.loop.run_until_complete(
            asyncio.start_server(self._handle, addr, port, limit=MAX_REQUEST_BYTES, backlog=BACKLOG))
        self.server_port = self._server.sockets[0].getsockname()[1]
        self._closed = threading.Event()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if self.open >= self.max_connections:
            if not self._idle:
                self.refused += 1
                writer.transport.abort()
                return
            victim, victim_writer = self._idle.popitem(last=False)
            self.shed += 1
            self.open -= 1  # counted off now: its task sees the cancel and does not count again
            self._shed.add(victim)
            victim_writer.transport.abort()
            victim.cancel()
        self.open += 1
        try:
            self._idle[task] = writer
            try:
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), self.idle_timeout_s)
            except (TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, ConnectionError,
                    asyncio.CancelledError):
                return
            finally:
                self._idle.pop(task, None)
            method, _, rest = head.split(b"\r\n", 1)[0].decode("latin-1").partition(" ")
            path = rest.split(" ", 1)[0].split("?", 1)[0]
            if method != "GET":
                status, body, ctype = "405 Method Not Allowed", b"GET only\n", "text/plain"
            elif path == "/livez":
                status, body, ctype = "200 OK", b"ok\n", "text/plain"
            elif path not in ("/metrics", "/"):
                status, body, ctype = "404 Not Found", b"see /metrics\n", "text/plain"
            else:
                # collecting reads the registry (and a multiprocess directory): off the loop
                body = await asyncio.to_thread(generate_latest, self.registry)
                status, ctype = "200 OK", CONTENT_TYPE_LATEST
            writer.write(f"HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {len(body)}\r\n"
                         "Connection: close\r\n\r\n".encode() + body)
            await asyncio.wait_for(writer.drain(), self.idle_timeout_s)
        except (TimeoutError, ConnectionError):
            pass
        finally:
            if task in self._shed:
                self._shed.discard(task)
            else:
                self.open -= 1
            writer.close()

    def serve_forever(self) -> None:
        asyncio.set_event_loop(self.loop)
        try:
            self.loop.run_forever()
            self._server.close()
            pending = asyncio.all_tasks(self.loop)  # open connections: cancelled, then awaited
            for task in pending:
                task.cancel()
            self.loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            self.loop.run_until_complete(self._server.wait_closed())
            self.loop.close()
        finally:
            self._closed.set()

    def shutdown(self, timeout_s: float = 5.0) -> None:
        """Stop serving and close the listening socket (waits up to `timeout_s`)."""
        if not self.loop.is_closed():
            self.loop.call_soon_threadsafe(self.loop.stop)
        self._closed.wait(timeout_s)

    def server_close(self) -> None:
        """Kept for the start_http_server interface: `shutdown` closes the socket."""


def start_metrics_server(port: int, addr: str = "127.0.0.1", registry: Any = None, max_connections: int = 64,
                         idle_timeout_s: float = 5.0) -> tuple[MetricsServer, threading.Thread]:
    """Serve `registry` on addr:port (0: a free port) from one daemon thread."""
    if registry is None:
        from prometheus_client import REGISTRY as registry
    server = MetricsServer(registry, addr, port, max_connections, idle_timeout_s)
    thread = threading.Thread(target=server.serve_forever, daemon=True, name="insight-metrics")
    thread.start()
    return server, thread
