"""/metrics under a flood of idle connections (server/metrics_http.py): 1,100 sockets that never
send a request, held open, do not lock a scrape out. Beyond the connection cap (64, a memory
bound) the oldest idle connection is shed for the new one, and idle ones are closed after the
idle timeout; `/livez` (the Kubernetes liveness probe) answers the same way."""

from __future__ import annotations

import resource
import socket
import time
import urllib.request

import pytest
from prometheus_client import CollectorRegistry, Counter

from insight_server.metrics_http import start_metrics_server

N_IDLE = 1100
FDS_NEEDED = N_IDLE + 200  # the idle clients, the server's (at most 64) and the test process's own


@pytest.fixture
def nofile():
    """Raise the soft RLIMIT_NOFILE to the hard limit for the test, restored after."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and hard < FDS_NEEDED:
        pytest.skip(f"RLIMIT_NOFILE hard limit {hard} < {FDS_NEEDED} file descriptors this test needs")
    if soft != resource.RLIM_INFINITY and soft < FDS_NEEDED:
        resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    yield
    resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


def _get(port: int, path: str) -> tuple[int, str]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=15) as r:
        return r.status, r.read().decode()


def _until(cond, what: str, limit_s: float = 60.0) -> None:
    end = time.monotonic() + limit_s
    while not cond():
        assert time.monotonic() < end, what
        time.sleep(0.05)


def test_a_scrape_succeeds_while_1100_idle_connections_are_held_open(nofile):
    registry = CollectorRegistry()
    Counter("insight_probe", "a counter to find in the scrape", registry=registry).inc(3)
    # the defaults the sidecar runs with: 64 connections, a 5 s idle timeout
    server, thread = start_metrics_server(0, registry=registry)
    idle: list[socket.socket] = []
    try:
        for _ in range(N_IDLE):
            idle.append(socket.create_connection(("127.0.0.1", server.server_port), timeout=30))
        # every connection was accepted, the server never held more than its cap, and it shed
        # the oldest idle ones rather than refusing new ones
        _until(lambda: server.open + server.shed >= N_IDLE, "the server never saw the connections")
        assert server.open <= server.max_connections and server.refused == 0
        status, body = _get(server.server_port, "/metrics")  # the idle sockets are still open
        assert status == 200 and "insight_probe_total 3.0" in body
        assert _get(server.server_port, "/livez") == (200, "ok\n")
        assert server.refused == 0
    finally:
        for s in idle:
            s.close()
        server.shutdown()
    thread.join(10)
    assert not thread.is_alive()


def test_an_idle_connection_is_closed_after_the_idle_timeout():
    server, _ = start_metrics_server(0, registry=CollectorRegistry(), idle_timeout_s=0.5)
    try:
        with socket.create_connection(("127.0.0.1", server.server_port), timeout=30) as s:
            assert s.recv(1) == b""  # EOF: the server closed it, never having had a request
        _until(lambda: server.open == 0, "the idle connection was never counted off")
    finally:
        server.shutdown()
