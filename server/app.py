"""The sidecar process: builds the core and its transports from a `ServeConfig`, runs until
SIGTERM/SIGINT (graceful: NOT_SERVING, finish in-flight calls, flush), reloads on SIGHUP.
"""

from __future__ import annotations

import logging
import signal
import threading
from pathlib import Path

import torch
from prometheus_client import CollectorRegistry, start_http_server

from insight_core.scoring import Scorer
from insight_server.config import DISABLED, ServeConfig
from insight_server.grpc_server import GrpcServer, build_grpc_server
from insight_server.metrics import Metrics
from insight_server.models import ModelHolder
from insight_server.service import ScoringCore

log = logging.getLogger(__name__)
SWEEP_INTERVAL_S = 5.0


def _host_port(address: str) -> tuple[str, int]:
    host, _, port = address.rpartition(":")
    return host.strip("[]") or "127.0.0.1", int(port)


class Sidecar:
    """A running sidecar; `stop()` shuts it down gracefully (idempotent)."""

    def __init__(self, config: ServeConfig, model_path: str | Path,
                 registry: CollectorRegistry | None = None):
        self.config = config
        torch.set_num_threads(config.torch_threads)
        self.registry = registry or CollectorRegistry()
        self.metrics = Metrics(self.registry, config.robot_label_cap)
        scorer = Scorer.from_checkpoint(model_path)
        self.core = ScoringCore(ModelHolder(scorer, model_path, self.metrics), self.metrics,
                                config.core_config())
        self.grpc: GrpcServer | None = None
        self.grpc_port: int | None = None
        self.zenoh = None
        self.metrics_port: int | None = None
        self._http = None
        self._stopped = threading.Event()
        try:
            if config.metrics_address != DISABLED:
                host, port = _host_port(config.metrics_address)
                self._http, _ = start_http_server(port, addr=host, registry=self.registry)
                self.metrics_port = self._http.server_port
            if config.zenoh_endpoint != DISABLED:
                from insight_server.zenoh_bridge import ZenohBridge

                self.zenoh = ZenohBridge(self.core, [config.zenoh_endpoint], config.zenoh_connect,
                                         max_message_bytes=config.max_message_bytes)
            if config.grpc_address != DISABLED:
                self.grpc, self.grpc_port = build_grpc_server(self.core, config.grpc_options())
        except BaseException:
            self.stop()
            raise
        log.info("sidecar serving", extra={"model_version": scorer.version, "kind": scorer.kind,
                                           "grpc_port": self.grpc_port,
                                           "zenoh": config.zenoh_endpoint,
                                           "metrics_port": self.metrics_port})

    def stop(self) -> None:
        if self._stopped.is_set():
            return
        self._stopped.set()
        log.info("sidecar draining")
        if self.grpc is not None:
            self.grpc.stop(self.config.grace_s, self.config.drain_s)
        if self.zenoh is not None:
            self.zenoh.stop()
        self.core.close()
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
        log.info("sidecar stopped")


def run(config: ServeConfig, model_path: str | Path) -> int:
    """Serve until SIGTERM or SIGINT; SIGHUP reloads the model. Returns the exit code."""
    sidecar = Sidecar(config, model_path)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGHUP, lambda *_: threading.Thread(target=sidecar.core.reload,
                                                             name="insight-reload").start())
    try:
        while not stop.wait(SWEEP_INTERVAL_S):
            sidecar.core.sweep()
    finally:
        sidecar.stop()
    return 0
