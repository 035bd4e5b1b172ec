"""Several worker processes behind one sidecar: the parent (`Supervisor`), the channel between
it and each worker, and the worker's entry point (this module run as `__main__`).

With N > 1 workers the parent starts N processes (`python -m insight_server.supervisor`), each a
full `insight_server.app.Sidecar` on the same gRPC port through SO_REUSEPORT, so that the kernel
spreads connections across them and a robot's channel stays on one worker. The parent serves one
/metrics for all (prometheus_client multiprocess mode), runs no model, forwards SIGTERM, and
broadcasts reloads: a ReloadModel RPC on any worker (or SIGHUP) reloads every worker before it
returns. The workers share nothing else: an episode's state travels with its steps
(`insight_server.episode_state`), so any worker scores any step, whichever connection it came
over. Zenoh runs in worker 0 only, so that each query and each published step is answered once
by this sidecar.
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

from insight_server.app import (
    WATCHDOG_MARGIN_S,
    Sidecar,
    Signals,
    end_process,
    host_port,
    shutdown_deadline_s,
)
from insight_server.config import DISABLED, ServeConfig

log = logging.getLogger(__name__)
WORKER_START_TIMEOUT_S = 120.0
WORKER_ENV = "INSIGHT_WORKER_SPEC"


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


class Supervisor:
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
        signals = Signals(self.stop.set, self.reload_all,
                          shutdown_deadline_s(self.config) + WATCHDOG_MARGIN_S, on_force=self._kill_workers)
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
                host, port = host_port(self.config.metrics_address)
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
                # A terminal's Ctrl-C reaches the workers too: one may be gone before our own
                # signal thread has set `stop`, and that is still a stop.
                if dead and not self.stop.wait(0.2):
                    log.error("a worker exited: stopping the sidecar",
                              extra={"worker": dead[0], "exit": self.procs[dead[0]].returncode})
                    return_code = 1
                    break
            else:
                return_code = 0
            log.info("sidecar draining")
            return return_code
        finally:
            forward = signal.SIGINT if signals.signal == signal.SIGINT else signal.SIGTERM
            for p in self.procs:
                if p.poll() is None:
                    p.send_signal(forward)  # a Ctrl-C stays one: no NOT_SERVING announcement
            for p in self.procs:
                try:
                    p.wait(shutdown_deadline_s(self.config))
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
        proc = subprocess.Popen([sys.executable, "-m", "insight_server.supervisor"], env=env,
                                pass_fds=(child_sock.fileno(),))
        child_sock.close()
        self.procs.append(proc)
        self.channels.append(_Channel(parent_sock, lambda msg, i=i: self._handle(i, msg),
                                      f"insight-worker-{i}-channel"))


def _worker_main() -> int:
    """A worker process (started by `Supervisor`): one Sidecar, reloads through the parent."""
    from insight_server.logs import setup_logging
    from insight_server.model_holder import ReloadResult

    spec = json.loads(os.environ.pop(WORKER_ENV))
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in spec["config"].items()}
    config = ServeConfig(**fields)
    setup_logging(config.log_level, config.log_format)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)  # the parent broadcasts reloads
    stop = threading.Event()
    # A worker may get its stop signal twice (a terminal's Ctrl-C or a process group's SIGTERM,
    # then the parent's forwarded one): the first says how to stop (SIGINT: no NOT_SERVING
    # announcement), and the parent alone decides that a second means "now" (it kills the workers).
    signals = Signals(stop.set, None, shutdown_deadline_s(config), second_exits=False)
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
        sidecar.stop(announce=signals.announce())
    return 0


if __name__ == "__main__":
    end_process(_worker_main())
