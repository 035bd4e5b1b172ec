"""/metrics without a thread per connection (server/metrics_http.py): idle connections hold no
thread, are bounded in number and closed after the idle timeout; scrapes keep working."""

from __future__ import annotations

import socket
import threading
import time
import urllib.error
import urllib.request

import pytest
from prometheus_client import CollectorRegistry, Counter

from insight_server.metrics_http import start_metrics_server


@pytest.fixture
def registry() -> CollectorRegistry:
    r = CollectorRegistry()
    Counter("insight_probe", "a counter to find in the scrape", registry=r).inc(3)
    return r


def _scrape(port: int, path: str = "/metrics") -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10) as r:
        return r.read().decode()


def _until(cond, what: str, limit_s: float = 20.0) -> None:
    end = time.monotonic() + limit_s
    while not cond():
        assert time.monotonic() < end, what
        time.sleep(0.05)


def test_idle_connections_hold_no_thread(registry):
    server, _ = start_metrics_server(0, registry=registry, max_connections=1000, idle_timeout_s=30)
    try:
        threads = threading.active_count()
        idle = [socket.create_connection(("127.0.0.1", server.server_port)) for _ in range(300)]
        _until(lambda: server.open == 300, "the server never saw the 300 connections")
        # prometheus_client's server: one thread each (+300); other tests' threads may come and go
        assert threading.active_count() - threads < 20
        assert "insight_probe_total 3.0" in _scrape(server.server_port)
        for s in idle:
            s.close()
    finally:
        server.shutdown()


def test_connections_are_bounded_and_idle_ones_time_out(registry):
    server, _ = start_metrics_server(0, registry=registry, max_connections=20, idle_timeout_s=0.5)
    try:
        idle = [socket.create_connection(("127.0.0.1", server.server_port)) for _ in range(30)]
        _until(lambda: server.open + server.shed == 30, "not all connections were seen")
        # beyond the cap the oldest idle ones are shed, not the new ones refused
        assert server.shed == 10 and server.refused == 0 and server.open == 20
        _until(lambda: server.open == 0, "idle connections were never closed")
        assert "insight_probe_total 3.0" in _scrape(server.server_port)
        for s in idle:
            s.close()
    finally:
        server.shutdown()


def test_only_get_metrics(registry):
    server, _ = start_metrics_server(0, registry=registry)
    try:
        assert "insight_probe" in _scrape(server.server_port, "/")
        with pytest.raises(urllib.error.HTTPError) as err:
            _scrape(server.server_port, "/other")
        assert err.value.code == 404
        url = f"http://127.0.0.1:{server.server_port}/metrics"
        req = urllib.request.Request(url, data=b"x", method="POST")
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(req, timeout=10)
        assert err.value.code == 405
    finally:
        server.shutdown()
    with pytest.raises(OSError):  # the port is closed after shutdown
        socket.create_connection(("127.0.0.1", server.server_port), timeout=2).close()
