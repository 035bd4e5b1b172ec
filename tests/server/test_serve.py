"""`insight serve`: settings (file < env < flags), the no-model exit, and the real process:
health SERVING, a scored step, SIGHUP reload, SIGTERM graceful exit, JSON log lines."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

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
    from insight_server.process import spawn_sidecar

    assert shipped_checkpoint() is not None, "the package ships its default checkpoint"
    with spawn_sidecar(None) as sidecar, HelpClient(sidecar.grpc_address, deadline_s=1.0) as client:
        info = client.model_info()
    assert info.version == Scorer.from_checkpoint(shipped_checkpoint()).version
    assert info.kind == "strong"


def _wait_serving(address: str, timeout_s: float = 60.0) -> HelpClient:
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    c = HelpClient(address, deadline_s=1.0)
    end = time.monotonic() + timeout_s
    while True:
        try:
            resp = health_pb2_grpc.HealthStub(c.channel).Check(health_pb2.HealthCheckRequest(), timeout=1)
            if resp.status == health_pb2.HealthCheckResponse.SERVING:
                return c
        except Exception:
            if time.monotonic() > end:
                raise
        time.sleep(0.2)


@pytest.mark.slow
def test_serve_process_reload_and_graceful_exit(tmp_path):
    ckpt = write_checkpoint(tmp_path / "ck", seed=11)
    grpc_port, metrics_port = free_port(), free_port()
    env = {**os.environ, "INSIGHT_METRICS_ADDRESS": f"127.0.0.1:{metrics_port}"}
    cmd = [sys.executable, "-m", "insight_cli.main", "serve", "--model", str(ckpt),
           "--grpc-address", f"127.0.0.1:{grpc_port}", "--zenoh-endpoint", "none",
           "--drain-s", "0.2", "--grace-s", "2"]
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
    try:
        c = _wait_serving(f"127.0.0.1:{grpc_port}")
        v1 = c.model_info().version
        step = make_steps(1)[0]
        assert c.score(features_request(step, "p", "e", 0)).model_version == v1
        write_checkpoint(ckpt, seed=12)
        proc.send_signal(signal.SIGHUP)
        end = time.monotonic() + 30
        while c.model_info().version == v1:
            assert time.monotonic() < end, "SIGHUP did not reload the model"
            time.sleep(0.1)
        c.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    logs = [json.loads(line) for line in proc.stderr.read().splitlines() if line.startswith("{")]
    msgs = [entry["msg"] for entry in logs]
    for expected in ("sidecar serving", "model reloaded", "sidecar draining", "sidecar stopped"):
        assert expected in msgs
    serving = logs[msgs.index("sidecar serving")]
    assert serving["grpc_port"] == grpc_port and serving["metrics_port"] == metrics_port
