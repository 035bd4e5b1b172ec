"""The sidecar process: builds the core and its transports from a `ServeConfig` and runs until
SIGTERM/SIGINT (graceful: NOT_SERVING, finish in-flight calls, flush); SIGHUP reloads.

`--workers 1` is one process. With N > 1 the parent starts N worker processes (`python -m
insight_server.worker_main` style: this module run as `__main__`), each a full sidecar on the
same gRPC port through SO_REUSEPORT, so that the kernel spreads connections across them and a
robot's channel stays on one worker. The parent serves one /metrics for all (prometheus_client
multiprocess mode), runs no model, forwards SIGTERM, and broadcasts reloads: a ReloadModel RPC
on any worker (or SIGHUP) reloads every worker before it returns. The workers share nothing else:
an episode's state travels with its steps (`insight_server.episode_state`), so any worker scores
any step, whichever connection it came over. Zenoh runs in worker 0 only, so that each query and
each published step is answered once by this sidecar.

Before anything binds, the parent checks the gRPC port with a plain bind (no SO_REUSEPORT): a
port another server holds refuses the start with a one-line error (exit 2).

Signals never wait on a lock: the C-level handler writes the signal number to a pipe
(`signal.set_wakeup_fd`), a dedicated thread reads it and starts the drain, and a watchdog ends
the process once drain + grace (+ a margin) have passed; a second SIGTERM/SIGINT exits at once.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from insight_core.errors import InsightError
from insight_server.config import DISABLED, ServeConfig

log = logging.getLogger(__name__)
WATCHDOG_MARGIN_S = 3.0  # beyond drain + grace: the batcher, Zenoh and /metrics close
WORKER_START_TIMEOUT_S = 120.0
WORKER_ENV = "INSIGHT_WORKER_SPEC"


def _host_port(address: str) -> tuple[str, int]:
    host, _, port = address.rpartition(":")
    return host.strip("[]") or "127.0.0.1", int(port)


def check_port_free(address: str, field: str = "grpc_address") -> int:
    """Bind `address` without SO_REUSEPORT and release it: the concrete port, or InsightError
    naming `field` when another process holds it (gRPC would otherwise share it silently)."""
    host, port = _host_port(address)
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is no owner
        try:
            s.bind((host, port))
        except OSError as e:
            raise InsightError(field, "a port no other process listens on",
                               f"{address} ({e.strerror})") from None
        return s.getsockname()[1]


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
                host, port = _host_port(config.metrics_address)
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
                self.stopping = True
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


def _deadline_s(config: ServeConfig) -> float:
    return config.drain_s + config.grace_s + WATCHDOG_MARGIN_S


def run(config: ServeConfig, model_path: str | Path) -> int:
    """Serve until SIGTERM or SIGINT; SIGHUP reloads the model. Returns the exit code."""
    from insight_server.security import check_serve_exposure

    check_serve_exposure(config)  # before anything listens: exposed means TLS and a token
    _preflight(config, model_path)
    if config.grpc_address != DISABLED:
        host, _ = _host_port(config.grpc_address)
        port = check_port_free(config.grpc_address)
        config = dataclasses.replace(config, grpc_address=f"{host}:{port}" if ":" not in host
                                     else f"[{host}]:{port}")
    workers = config.worker_count()
    if workers == 1:
        return _run_single(config, model_path)
    return _Supervisor(config, model_path, workers).run()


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
    if config.metrics_address != DISABLED and _host_port(config.metrics_address)[1] != 0:
        check_port_free(config.metrics_address, "metrics_address")
    if config.zenoh_endpoint.startswith(("tcp/", "tls/")):
        address = config.zenoh_endpoint.split("/", 1)[1].split("#", 1)[0]
        if _host_port(address)[1] != 0:
            check_port_free(address, "zenoh_endpoint")


def _run_single(config: ServeConfig, model_path: str | Path) -> int:
    stop = threading.Event()
    holder: list[Sidecar] = []
    Signals(stop.set, lambda: holder[0].core.reload() if holder else None, _deadline_s(config))
    sidecar = Sidecar(config, model_path)
    holder.append(sidecar)
    log.info("sidecar serving", extra={"model_version": sidecar.scorer.version, "kind": sidecar.scorer.kind,
                                       "grpc_port": sidecar.grpc_port, "zenoh": config.zenoh_endpoint,
                                       "metrics_port": sidecar.metrics_port, "workers": 1})
    try:
        while not stop.wait(1.0):
            pass
    finally:
        sidecar.stop()
    return 0


class _Channel:
    """JSON lines over a socket between the parent and one worker; requests carry an id and
    get one reply. `handle(msg) -> reply dict` answers the other side's requests (in a thread)."""

    def __init__(self, sock: socket.socket, handle: Callable[[dict], dict], name: str):
        self.sock = sock
        self.file = sock.makefile("rb")
        self.handle = handle
        self._send_lock = threading.Lock()
        self._pending_lock = threading.Lock()
        self._pending: dict[int, tuple[threading.Event, list]] = {}
        self._next = 0
        self.closed = threading.Event()
        threading.Thread(target=self._read, name=name, daemon=True).start()

    def send(self, msg: dict) -> None:
        data = (json.dumps(msg) + "\n").encode()
        with self._send_lock:
            self.sock.sendall(data)

    def request(self, msg: dict, timeout_s: float) -> dict:
        """The other side's reply; TimeoutError after `timeout_s`, ConnectionError at once when
        the channel closes first (the other process is gone)."""
        done, box = threading.Event(), []
        with self._pending_lock:
            if self.closed.is_set():
                raise ConnectionError(f"channel closed: no reply to {msg.get('op')}")
            self._next += 1
            rid = self._next
            self._pending[rid] = (done, box)
        self.send({**msg, "id": rid})
        if not done.wait(timeout_s):
            self._pending.pop(rid, None)
            raise TimeoutError(f"no reply to {msg.get('op')} within {timeout_s} s")
        if not box:
            raise ConnectionError(f"channel closed before a reply to {msg.get('op')}")
        return box[0]

    def _read(self) -> None:
        try:
            for line in self.file:
                msg = json.loads(line)
                if "reply_to" in msg:
                    waiter = self._pending.pop(msg["reply_to"], None)
                    if waiter is not None:
                        waiter[1].append(msg)
                        waiter[0].set()
                else:
                    threading.Thread(target=self._answer, args=(msg,), daemon=True).start()
        except (OSError, ValueError):
            pass
        finally:
            with self._pending_lock:
                self.closed.set()
                waiting, self._pending = list(self._pending.values()), {}
            for done, _ in waiting:  # they find no reply: ConnectionError
                done.set()

    def _answer(self, msg: dict) -> None:
        reply = self.handle(msg)
        if "id" in msg:
            with contextlib.suppress(OSError):
                self.send({**reply, "reply_to": msg["id"]})


def _reload_reply(r) -> dict:
    return {"reloaded": r.reloaded, "version": r.version, "error": r.error}


class _Supervisor:
    """The parent of N workers: /metrics, reload broadcast, signal forwarding."""

    def __init__(self, config: ServeConfig, model_path: str | Path, workers: int):
        self.config, self.model_path, self.n = config, str(model_path), workers
        self.procs: list[subprocess.Popen] = []
        self.channels: list[_Channel] = []
        self.ready: list[dict | None] = [None] * workers
        self.ready_event = threading.Event()
        self.stop = threading.Event()
        self._reload_lock = threading.Lock()

    def reload_all(self) -> dict:
        """Reload every worker; reloaded only when all did (the reply names any that did not)."""
        with self._reload_lock:
            replies = [self._reload_one(c) for c in self.channels]
        ok = all(r["reloaded"] for r in replies)
        versions = sorted({r["version"] for r in replies})
        errors = [f"worker {i}: {r['error']}" for i, r in enumerate(replies) if r["error"]]
        return {"reloaded": ok, "version": versions[-1] if len(versions) == 1 else ",".join(versions),
                "error": "; ".join(errors)}

    @staticmethod
    def _reload_one(channel: _Channel) -> dict:
        try:
            return channel.request({"op": "reload"}, WORKER_START_TIMEOUT_S)
        except (TimeoutError, OSError) as e:  # ConnectionError: the worker has exited
            return {"reloaded": False, "version": "", "error": str(e)}

    def _handle(self, i: int, msg: dict) -> dict:
        if msg["op"] == "ready":
            self.ready[i] = msg
            if all(self.ready):
                self.ready_event.set()
            return {}
        if msg["op"] == "reload_all":
            return self.reload_all()
        return {"error": f"unknown op {msg['op']!r}"}

    def run(self) -> int:
        from prometheus_client import CollectorRegistry
        from prometheus_client.multiprocess import MultiProcessCollector, mark_process_dead

        from insight_server.metrics_http import start_metrics_server

        metrics_dir = tempfile.mkdtemp(prefix="insight-metrics-")
        Signals(self.stop.set, self.reload_all, _deadline_s(self.config) + WATCHDOG_MARGIN_S,
                on_force=self._kill_workers)
        http = None
        try:
            for i in range(self.n):
                self._start_worker(i, metrics_dir)
            if not self._wait_ready():
                return 0 if self.stop.is_set() else 1  # a stop while starting is still a stop
            metrics_port = None
            if self.config.metrics_address != DISABLED:
                registry = CollectorRegistry()
                MultiProcessCollector(registry, path=metrics_dir)
                host, port = _host_port(self.config.metrics_address)
                http, _ = start_metrics_server(port, addr=host, registry=registry)
                metrics_port = http.server_port
            first = self.ready[0]
            log.info("sidecar serving", extra={
                "model_version": first["version"], "kind": first["kind"],
                "grpc_port": first["grpc_port"], "zenoh": self.config.zenoh_endpoint,
                "metrics_port": metrics_port, "workers": self.n,
                "worker_pids": [p.pid for p in self.procs]})
            while not self.stop.wait(0.5):
                dead = [i for i, p in enumerate(self.procs) if p.poll() is not None]
                if dead:
                    log.error("a worker exited: stopping the sidecar",
                              extra={"worker": dead[0], "exit": self.procs[dead[0]].returncode})
                    return_code = 1
                    break
            else:
                return_code = 0
            log.info("sidecar draining")
            return return_code
        finally:
            for p in self.procs:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in self.procs:
                try:
                    p.wait(_deadline_s(self.config))
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
                mark_process_dead(p.pid, metrics_dir)
            if http is not None:
                http.shutdown()
                http.server_close()
            shutil.rmtree(metrics_dir, ignore_errors=True)
            log.info("sidecar stopped")

    def _kill_workers(self) -> None:
        for p in self.procs:
            with contextlib.suppress(OSError):
                p.kill()

    def _wait_ready(self) -> bool:
        end = time.monotonic() + WORKER_START_TIMEOUT_S
        while not self.ready_event.wait(0.2):
            if self.stop.is_set():
                log.info("stop signal before every worker was ready")
                return False
            if any(p.poll() is not None for p in self.procs) or time.monotonic() > end:
                log.error("workers did not start", extra={"exits": [p.poll() for p in self.procs]})
                return False
        return True

    def _start_worker(self, i: int, metrics_dir: str) -> None:
        parent_sock, child_sock = socket.socketpair()
        overrides = {"metrics_address": DISABLED}
        if i > 0:
            overrides["zenoh_endpoint"] = DISABLED  # one Zenoh owner: each message answered once
        config = dataclasses.replace(self.config, **overrides)
        spec = {"config": dataclasses.asdict(config), "model": self.model_path, "index": i,
                "fd": child_sock.fileno()}
        env = {**os.environ, WORKER_ENV: json.dumps(spec), "PROMETHEUS_MULTIPROC_DIR": metrics_dir}
        proc = subprocess.Popen([sys.executable, "-m", "insight_server.app"], env=env,
                                pass_fds=(child_sock.fileno(),))
        child_sock.close()
        self.procs.append(proc)
        self.channels.append(_Channel(parent_sock, lambda msg, i=i: self._handle(i, msg),
                                      f"insight-worker-{i}-channel"))


def _worker_main() -> int:
    """A worker process (started by `_Supervisor`): one Sidecar, reloads through the parent."""
    from insight_server.logs import setup_logging
    from insight_server.model_holder import ReloadResult

    spec = json.loads(os.environ.pop(WORKER_ENV))
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in spec["config"].items()}
    config = ServeConfig(**fields)
    setup_logging(config.log_level, config.log_format)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C reaches the parent, which stops us
    signal.signal(signal.SIGHUP, signal.SIG_IGN)  # the parent broadcasts reloads
    stop = threading.Event()
    # A worker may get SIGTERM twice (the process group's and the parent's): the parent alone
    # decides that a second signal means "now" (it then kills the workers).
    Signals(stop.set, None, _deadline_s(config), stop_signals=(signal.SIGTERM,), second_exits=False)
    holder: list[Sidecar] = []

    def handle(msg: dict) -> dict:
        if msg["op"] == "reload" and holder:
            return _reload_reply(holder[0].core.reload())
        return {"reloaded": False, "version": "", "error": "worker not ready"}

    channel = _Channel(socket.socket(fileno=spec["fd"]), handle, "insight-parent-channel")

    def reload_all() -> ReloadResult:
        try:
            r = channel.request({"op": "reload_all"}, WORKER_START_TIMEOUT_S * 2)
        except (TimeoutError, OSError) as e:  # ConnectionError: the parent has exited
            return ReloadResult(False, holder[0].core.models.current.version if holder else "", str(e))
        return ReloadResult(r["reloaded"], r["version"], r["error"])

    sidecar = Sidecar(config, spec["model"], reload=reload_all, worker=spec["index"])
    holder.append(sidecar)
    channel.send({"op": "ready", "grpc_port": sidecar.grpc_port, "version": sidecar.scorer.version,
                  "kind": sidecar.scorer.kind, "pid": os.getpid()})
    log.info("worker serving", extra={"worker": spec["index"], "grpc_port": sidecar.grpc_port})
    try:
        while not stop.wait(1.0) and not channel.closed.is_set():
            pass
    finally:
        sidecar.stop()
    return 0


if __name__ == "__main__":
    sys.exit(_worker_main())
