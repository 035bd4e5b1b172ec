"""`insight serve`: settings (file < env < flags), the no-model exit, and the real process:
health SERVING, a scored step, SIGHUP reload, SIGTERM graceful exit, Ctrl-C's prompt exit, JSON
log lines."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from insight_cli.main import main
from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request
from insight_core.errors import InsightError
from insight_server.config import ServeConfig, load_config

from .conftest import free_port, make_steps, write_checkpoint


def test_precedence_file_env_flags(tmp_path):
    toml = tmp_path / "serve.toml"
    toml.write_text('max_batch = 4\nmax_queue = 10\nzenoh_connect = ["tcp/10.0.0.1:7447"]\n'
                    'fail_safe = true\n')
    env = {"INSIGHT_MAX_QUEUE": "20", "INSIGHT_GRPC_ADDRESS": "127.0.0.1:6000"}
    cfg = load_config(str(toml), env=env, flags={"grpc_address": "127.0.0.1:7000", "max_batch": None})
    assert (cfg.max_batch, cfg.max_queue, cfg.grpc_address) == (4, 20, "127.0.0.1:7000")
    assert cfg.zenoh_connect == ("tcp/10.0.0.1:7447",) and cfg.fail_safe is True
    assert load_config(None, env={}) == ServeConfig()


@pytest.mark.parametrize(("source", "field"), [
    ({"env": {"INSIGHT_MAX_BATCH": "many"}}, "INSIGHT_MAX_BATCH"),  # not an integer
    ({"env": {"INSIGHT_FAIL_SAFE": "perhaps"}}, "INSIGHT_FAIL_SAFE"),  # not a boolean
    ({"flags": {"max_queue": 0}}, "config.max_queue"),  # out of range
    ({"flags": {"max_batchsize": 3}}, "config"),  # unknown key
    ({"flags": {"metrics_address": "9464"}}, "config.metrics_address"),  # no host:port
    ({"flags": {"malloc_arenas": -1}}, "config.malloc_arenas"),  # out of range
    ({"flags": {"malloc_arenas": 257}}, "config.malloc_arenas"),  # beyond MAX_MALLOC_ARENAS
])
def test_bad_settings_name_the_field(source, field):
    with pytest.raises(InsightError) as err:
        load_config(None, env=source.get("env", {}), flags=source.get("flags"))
    assert err.value.field == field


def test_serve_without_any_model_exits_2(monkeypatch, capsys):
    """An install without the shipped checkpoint (pinned here) and no --model."""
    monkeypatch.delenv("INSIGHT_MODEL", raising=False)
    monkeypatch.delenv("INSIGHT_CONFIG", raising=False)
    monkeypatch.setattr("insight_core.default_model.default_model_path", lambda: None)
    assert main(["serve"]) == 2
    assert "no model: this install ships no default model; pass --model CKPT" in capsys.readouterr().err


def test_serve_with_no_arguments_serves_the_shipped_model(monkeypatch):
    """The README's main command: `insight serve` alone loads the embedded default model."""
    from insight_core.default_model import shipped_checkpoint
    from insight_core.scoring import Scorer
    from insight_fleet.process import spawn_sidecar

    assert shipped_checkpoint() is not None, "the package ships its default checkpoint"
    with spawn_sidecar(None) as sidecar, HelpClient(sidecar.grpc_address, deadline_s=1.0) as client:
        info = client.model_info()
    assert info.version == Scorer.from_checkpoint(shipped_checkpoint()).version
    assert info.kind == "strong"


class _Serving:
    """`insight serve` as a child process whose JSON log lines are read as they come (so the
    pipe never fills), with `wait_for(msg)`; a failure's message carries the last lines."""

    def __init__(self, cmd: list[str], env: dict | None = None, **popen: object):
        self.proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True, **popen)
        self.logs: list[dict] = []
        self._new = threading.Condition()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        for line in self.proc.stderr:
            with self._new:
                if line.startswith("{"):
                    with contextlib.suppress(json.JSONDecodeError):  # a line that only looks like JSON
                        self.logs.append(json.loads(line))
                self._new.notify_all()
        with self._new:
            self._new.notify_all()

    def msgs(self) -> list[str]:
        return [entry["msg"] for entry in self.logs]

    def wait_for(self, msg: str, timeout_s: float = 180.0) -> dict:
        end = time.monotonic() + timeout_s
        with self._new:
            while msg not in self.msgs():
                assert self.proc.poll() is None, f"{msg!r} never came: {self.explain()}"
                assert time.monotonic() < end, f"no {msg!r} within {timeout_s} s: {self.logs[-8:]}"
                self._new.wait(0.2)
            return self.logs[self.msgs().index(msg)]

    def stop(self, timeout_s: float = 60.0) -> int:
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=timeout_s)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()

    def explain(self) -> str:
        return f"exit {self.proc.returncode}; last log lines: {self.logs[-8:]}"


def _serve_cmd(ckpt: Path, grpc_address: str = "127.0.0.1:0", *flags: str) -> list[str]:
    return [sys.executable, "-m", "insight_cli.main", "serve", "--model", str(ckpt),
            "--grpc-address", grpc_address, "--zenoh-endpoint", "none", "--drain-s", "0.2", *flags]


@pytest.mark.slow
def test_serve_process_reload_and_graceful_exit(tmp_path):
    ckpt = write_checkpoint(tmp_path / "ck", seed=11)
    grpc_port, metrics_port = free_port(), free_port()
    env = {**os.environ, "INSIGHT_METRICS_ADDRESS": f"127.0.0.1:{metrics_port}"}
    sc = _Serving(_serve_cmd(ckpt, f"127.0.0.1:{grpc_port}", "--grace-s", "2"), env=env)
    try:
        serving = sc.wait_for("sidecar serving")  # every worker is up (health answers with the first)
        with HelpClient(f"127.0.0.1:{grpc_port}", deadline_s=5.0) as c:
            v1 = c.model_info().version
            step = make_steps(1)[0]
            assert c.score(features_request(step, "p", "e", 0)).model_version == v1
            write_checkpoint(ckpt, seed=12)
            sc.proc.send_signal(signal.SIGHUP)
            end = time.monotonic() + 60
            while c.model_info().version == v1:
                assert time.monotonic() < end, "SIGHUP did not reload the model"
                time.sleep(0.1)
    finally:
        code = sc.stop()
    assert code == 0, sc.explain()
    for expected in ("model reloaded", "sidecar draining", "sidecar stopped"):
        assert expected in sc.msgs()
    assert serving["grpc_port"] == grpc_port and serving["metrics_port"] == metrics_port


@pytest.mark.slow
def test_a_stop_while_workers_start_or_reload_is_a_clean_exit(tmp_path):
    """SIGTERM as soon as the first of two workers serves (the second is usually still loading
    its model), and SIGTERM right behind a SIGHUP (the reload still running): exit 0 both times,
    never the watchdog's 1 (a reload waiting on a worker that has gone held the parent up)."""
    ckpt = write_checkpoint(tmp_path / "ck", seed=11)
    starting = _Serving(_serve_cmd(ckpt, "127.0.0.1:0", "--workers", "2", "--metrics-address", "none"))
    try:
        starting.wait_for("worker serving")
    finally:
        code = starting.stop()
    assert code == 0, starting.explain()
    assert "sidecar stopped" in starting.msgs()

    reloading = _Serving(_serve_cmd(ckpt, "127.0.0.1:0", "--workers", "2", "--metrics-address", "none"))
    try:
        reloading.wait_for("sidecar serving")
        write_checkpoint(ckpt, seed=12)
        reloading.proc.send_signal(signal.SIGHUP)
    finally:
        code = reloading.stop()
    assert code == 0, reloading.explain()
    assert "sidecar stopped" in reloading.msgs()


@pytest.mark.slow
def test_ctrl_c_on_an_idle_sidecar_exits_without_waiting_out_drain_or_grace(tmp_path):
    """Ctrl-C in a terminal: SIGINT to the whole process group (parent and both workers). Drain
    and grace are 30 s each here, so a stop that waited on either timer would take 30 s or more;
    an idle sidecar has nothing to wait for and exits at once (about 0.2 s on a 2-core machine,
    where the interpreter's teardown alone used to take 0.5-1.5 s per process). The bound is
    generous for a loaded CI machine; the timers are what it rules out."""
    ckpt = write_checkpoint(tmp_path / "ck", seed=11)
    sc = _Serving(_serve_cmd(ckpt, "127.0.0.1:0", "--workers", "2", "--metrics-address", "127.0.0.1:0",
                             "--drain-s", "30", "--grace-s", "30"), process_group=0)
    try:
        sc.wait_for("sidecar serving")
        t0 = time.monotonic()
        os.killpg(sc.proc.pid, signal.SIGINT)
        code = sc.proc.wait(timeout=60)
        took = time.monotonic() - t0
    finally:
        sc.stop()
    assert code == 0, sc.explain()
    assert took < 15.0, f"{took:.1f} s from Ctrl-C to exit: {sc.logs[-8:]}"
    msgs = sc.msgs()
    assert msgs.count("sidecar stopped") == 3, sc.explain()  # both workers and the parent
    assert not any("watchdog" in m for m in msgs)


def test_a_worker_channel_that_closes_fails_a_waiting_request_at_once():
    """The parent's reload broadcast asks each worker over a socketpair; a worker that exits
    mid-request must fail the request now (ConnectionError), not after its 120 s timeout."""
    from insight_server.supervisor import _Channel

    ours, theirs = socket.socketpair()
    channel = _Channel(ours, lambda msg: {}, "test-channel")
    threading.Timer(0.3, lambda: (theirs.shutdown(socket.SHUT_RDWR), theirs.close())).start()
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match="reload"):
        channel.request({"op": "reload"}, timeout_s=120.0)
    assert time.monotonic() - t0 < 60.0  # woken by the close, far inside the timeout
    with pytest.raises(ConnectionError, match="channel closed"):
        channel.request({"op": "reload"}, timeout_s=120.0)
