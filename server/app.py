"""The sidecar process: builds the core and its transports from a `ServeConfig` and runs until
SIGTERM/SIGINT (graceful: NOT_SERVING, finish in-flight calls, flush); SIGHUP reloads.

`--workers 1` is one process (`Sidecar` here). With N > 1 the parent is the supervisor of N
worker processes, each a `Sidecar` (`insight_server.supervisor`).

Before anything binds, the parent checks the gRPC port with a plain bind (no SO_REUSEPORT): a
port another server holds refuses the start with a one-line error (exit 2).

Signals never wait on a lock: the C-level handler writes the signal number to a pipe
(`signal.set_wakeup_fd`), a dedicated thread reads it and starts the drain, and a watchdog ends
the process once drain + grace (+ a margin) have passed; a second SIGTERM/SIGINT exits at once.
SIGTERM (an orchestrator's stop) announces NOT_SERVING for `drain_s` before the listener closes,
so that load balancers notice; SIGINT (Ctrl-C in a terminal) skips that announcement. Either way
new steps are refused at once and in-flight calls get `grace_s` to finish, so an idle sidecar
stops at once and a busy one still answers every step it accepted. The process then ends without
the interpreter's teardown (`end_process`: torch's alone takes 0.5-1.5 s per process).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import logging
import os
import platform
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from insight_core.errors import InsightError
from insight_server.config import DISABLED, ServeConfig

log = logging.getLogger(__name__)
WATCHDOG_MARGIN_S = 3.0  # beyond drain + grace: the batcher, Zenoh and /metrics close
M_ARENA_MAX = -8  # glibc's mallopt parameter (malloc.h)


def host_port(address: str) -> tuple[str, int]:
    host, _, port = address.rpartition(":")
    return host.strip("[]") or "127.0.0.1", int(port)


def check_port_free(address: str, field: str = "grpc_address") -> int:
    """Bind `address` without SO_REUSEPORT and release it: the concrete port, or InsightError
    naming `field` when another process holds it (gRPC would otherwise share it silently)."""
    host, port = host_port(address)
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is no owner
        try:
            s.bind((host, port))
        except OSError as e:
            raise InsightError(field, "a port no other process listens on",
                               f"{address} ({e.strerror})") from None
        return s.getsockname()[1]


def limit_malloc_arenas(arenas: int) -> bool:
    """Cap this process's glibc malloc arenas at `arenas` (mallopt M_ARENA_MAX; 0: leave glibc's
    default). True when the cap was set; False for 0 or a C library other than glibc.

    glibc gives each thread that allocates while another holds an arena a new one, up to 8 per
    core, and keeps what is freed in each. The serving path's threads (gRPC's, the model's) free
    the old model's buffers and the reload's scratch in their own arenas, so a worker's memory
    settles 35-50 % above its warm-up level within 25 minutes of reloads under load; with two
    arenas, 10 % (bench/soak.py, docs/serving-engine.md). Takes effect for arenas made after the
    call: call it before the serving threads start."""
    if arenas == 0:
        return False
    if platform.libc_ver()[0] != "glibc":
        log.info("malloc_arenas left as they are: not glibc", extra={"libc": platform.libc_ver()[0]})
        return False
    return ctypes.CDLL(None).mallopt(M_ARENA_MAX, arenas) == 1


class Sidecar:
    """One process's serving stack; `stop()` shuts it down gracefully (idempotent)."""

    def __init__(self, config: ServeConfig, model_path: str | Path, registry=None,
                 reload: Callable | None = None, worker: int = 0):
        import torch
        from prometheus_client import CollectorRegistry

        from insight_server import security
        from insight_server.episode_state import load_keys
        from insight_server.grpc_server import build_grpc_server
        from insight_server.metrics_http import start_metrics_server
        from insight_server.model_holder import ModelHolder, checkpoint_loader
        from insight_server.prometheus import Metrics
        from insight_server.service import ScoringCore

        self.config = config
        limit_malloc_arenas(config.malloc_arenas)
        torch.set_num_threads(config.torch_threads)
        self.registry = registry or CollectorRegistry()
        self.metrics = Metrics(self.registry, config.robot_label_cap)
        load = checkpoint_loader(config.runtime, config.runtime_cache)  # first load and reloads
        scorer = load(model_path)
        self.scorer = scorer
        self.core = ScoringCore(ModelHolder(scorer, model_path, self.metrics, loader=load), self.metrics,
                                config.core_config(),
                                load_keys(config.state_key_file, config.state_previous_key_file))
        self.grpc = None
        self.grpc_port: int | None = None
        self.zenoh = None
        self.metrics_port: int | None = None
        self._http = None
        self._stopped = threading.Event()
        try:
            if config.record:
                from insight_server.recorder import Recorder

                self.core.recorder = Recorder(config.record, config.record_max_bytes, self.registry,
                                              str(worker))
            if config.metrics_address != DISABLED:
                host, port = host_port(config.metrics_address)
                self._http, _ = start_metrics_server(port, addr=host, registry=self.registry)
                self.metrics_port = self._http.server_port
            if config.zenoh_endpoint != DISABLED:
                from insight_server.zenoh_bridge import ZenohBridge

                self.zenoh = ZenohBridge(self.core, [config.zenoh_endpoint], config.zenoh_connect,
                                         max_message_bytes=config.max_message_bytes,
                                         tls=security.zenoh_tls(config), robots=config.zenoh_robots)
            if config.grpc_address != DISABLED:
                auth = security.AuthInterceptor(
                    security.read_tokens(config.auth_token_file),
                    security.read_tokens(config.admin_token_file, "admin_token_file"),
                    admin_allowed=security.is_loopback(config.grpc_address),
                    on_reject=lambda reason: self.metrics.rejected.labels(reason).inc())
                self.grpc, self.grpc_port = build_grpc_server(
                    self.core, config.grpc_options(), server_credentials=security.server_credentials(config),
                    interceptors=[auth], reload=reload)
        except BaseException:
            self.stop()
            raise

    def stop(self, announce: bool = True) -> None:
        """Refuse new steps, let in-flight ones finish (up to `grace_s`), close everything.
        `announce` first reports NOT_SERVING for `drain_s` with the listener still open (SIGTERM:
        an orchestrator's load balancer is watching); off for SIGINT, a terminal's Ctrl-C."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        log.info("sidecar draining")
        if self.grpc is not None:
            self.grpc.stop(self.config.grace_s, self.config.drain_s if announce else 0.0)
        if self.zenoh is not None:
            self.zenoh.stop()
        self.core.close()
        if self.core.recorder is not None:  # after the transports: every answered step is queued
            self.core.recorder.close()
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
        log.info("sidecar stopped")


class Signals:
    """SIGTERM/SIGINT -> `on_stop` (once; the second exits at once unless `second_exits` is off)
    and a watchdog that ends the process `deadline_s` later; SIGHUP -> `on_reload` in a thread.
    Call from the main thread."""

    def __init__(self, on_stop: Callable[[], None], on_reload: Callable[[], object] | None,
                 deadline_s: float, stop_signals: tuple[int, ...] = (signal.SIGTERM, signal.SIGINT),
                 second_exits: bool = True, on_force: Callable[[], None] | None = None):
        self.on_stop, self.on_reload, self.deadline_s = on_stop, on_reload, deadline_s
        self.on_force = on_force  # before a forced exit (second signal, watchdog)
        self.stop_signals, self.second_exits = stop_signals, second_exits
        self.stopping = False
        self.signal: int | None = None  # the stop signal that started the stop
        r, w = os.pipe()
        os.set_blocking(w, False)
        self._read = r
        for sig in (*stop_signals, signal.SIGHUP):
            signal.signal(sig, lambda *_: None)  # the wakeup fd does the work
        signal.set_wakeup_fd(w, warn_on_full_buffer=False)
        threading.Thread(target=self._loop, name="insight-signals", daemon=True).start()

    def _loop(self) -> None:
        while True:
            sig = os.read(self._read, 1)[0]
            if sig == signal.SIGHUP:
                if self.on_reload is not None:  # a daemon: a stop does not wait for a reload
                    threading.Thread(target=self.on_reload, name="insight-reload", daemon=True).start()
            elif sig in self.stop_signals:
                if self.stopping and not self.second_exits:
                    continue  # the same stop again (a process group's and the parent's SIGTERM)
                if self.stopping:
                    log.warning("second stop signal: exiting now", extra={"signal": sig})
                    self._exit(128 + sig)
                self.stopping, self.signal = True, sig
                log.info("stop signal: draining", extra={"signal": sig})
                threading.Thread(target=self._watchdog, name="insight-watchdog", daemon=True).start()
                self.on_stop()

    def _watchdog(self) -> None:
        time.sleep(self.deadline_s)
        log.error("shutdown watchdog: drain and grace are over, exiting",
                  extra={"after_s": self.deadline_s})
        self._exit(1)

    def _exit(self, code: int) -> None:
        if self.on_force is not None:
            self.on_force()
        os._exit(code)

    def announce(self) -> bool:
        """Whether the stop announces NOT_SERVING for drain_s first: not for SIGINT (`Sidecar.stop`)."""
        return self.signal != signal.SIGINT


def shutdown_deadline_s(config: ServeConfig) -> float:
    return config.drain_s + config.grace_s + WATCHDOG_MARGIN_S


def end_process(code: int) -> NoReturn:
    """End a serving process whose stop has closed everything (transports, batcher, recorder):
    flush the logs and exit without the interpreter's teardown, which only frees memory the
    kernel frees anyway and, with torch loaded, takes 0.5-1.5 s (several workers: each)."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):  # a closed or broken pipe: nothing left to say
            stream.flush()
    os._exit(code)


def run(config: ServeConfig, model_path: str | Path) -> NoReturn:
    """Serve until SIGTERM or SIGINT; SIGHUP reloads the model. Ends the process with the exit
    code (`end_process`) once the stop has closed everything; a refused start raises InsightError."""
    from insight_server.security import check_serve_exposure

    check_serve_exposure(config)  # before anything listens: exposed means TLS and a token
    _preflight(config, model_path)
    if config.grpc_address != DISABLED:
        host, _ = host_port(config.grpc_address)
        port = check_port_free(config.grpc_address)
        config = dataclasses.replace(config, grpc_address=f"{host}:{port}" if ":" not in host
                                     else f"[{host}]:{port}")
    workers = config.worker_count()
    if workers == 1:
        end_process(_run_single(config, model_path))
    from insight_server.supervisor import Supervisor  # it builds on this module's Sidecar and Signals

    end_process(Supervisor(config, model_path, workers).run())


def _preflight(config: ServeConfig, model_path: str | Path) -> None:
    """What would otherwise fail inside a worker, as one-line errors before anything starts: the
    checkpoint folder, the state keys (the generated one is made here, once, for every worker),
    and the metrics and Zenoh ports (gRPC's is checked by `run`)."""
    from insight_core.checkpoint import read_meta
    from insight_core.errors import CheckpointError
    from insight_server.episode_state import load_keys

    load_keys(config.state_key_file, config.state_previous_key_file)
    try:
        read_meta(model_path)
    except CheckpointError as e:
        raise InsightError("model", "a checkpoint folder holding insight.json and model.safetensors",
                           f"{model_path} ({e})") from None
    if config.metrics_address != DISABLED and host_port(config.metrics_address)[1] != 0:
        check_port_free(config.metrics_address, "metrics_address")
    if config.zenoh_endpoint.startswith(("tcp/", "tls/")):
        address = config.zenoh_endpoint.split("/", 1)[1].split("#", 1)[0]
        if host_port(address)[1] != 0:
            check_port_free(address, "zenoh_endpoint")


def _run_single(config: ServeConfig, model_path: str | Path) -> int:
    stop = threading.Event()
    holder: list[Sidecar] = []
    signals = Signals(stop.set, lambda: holder[0].core.reload() if holder else None,
                      shutdown_deadline_s(config))
    sidecar = Sidecar(config, model_path)
    holder.append(sidecar)
    log.info("sidecar serving", extra={"model_version": sidecar.scorer.version, "kind": sidecar.scorer.kind,
                                       "grpc_port": sidecar.grpc_port, "zenoh": config.zenoh_endpoint,
                                       "metrics_port": sidecar.metrics_port, "workers": 1})
    try:
        while not stop.wait(1.0):
            pass
    finally:
        sidecar.stop(announce=signals.announce())
    return 0
