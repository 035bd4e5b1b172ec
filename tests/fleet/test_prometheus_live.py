"""A real Prometheus scraping a real sidecar driven by the fleet simulator, and a real help desk
(`insight_desk` on a SQLite file) with one request refused, one raised and answered.

Every PromQL expression of the Grafana dashboard and of the recording rules must return data;
every series an alert reads must exist and every alert expression must evaluate. Uses Debian's
`prometheus` binary (CI installs it) on loopback.
"""

from __future__ import annotations

import json
import re
import shutil
import socket
import subprocess
import threading
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import yaml

from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request
from insight_fleet.loadgen import FleetConfig, run_fleet
from tests.desk.deskutil import DeskThread, body, new_id

from .conftest import sidecar_process, wait_for

ROOT = Path(__file__).resolve().parents[2]
RULES = sorted((ROOT / "deploy" / "prometheus" / "rules").glob("*.yml"))
DASHBOARD = ROOT / "deploy" / "grafana" / "dashboards" / "insight-fleet.json"
# Grafana's template variables, as the dashboard is opened with "All" robots.
VARIABLES = {"$__rate_interval": "30s", "$robot": ".*"}
SELECTOR = re.compile(r"\b((?:insight|up)[a-zA-Z0-9_:]*)(\{[^}]*\})?(?!\s*\()")

pytestmark = pytest.mark.skipif(
    shutil.which("prometheus") is None, reason="prometheus not installed (Debian package `prometheus`)"
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _query(port: int, expr: str) -> list:
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=10) as r:
        body = json.loads(r.read())
    assert body["status"] == "success", (expr, body)
    return body["data"]["result"]


def _dashboard_exprs() -> list[str]:
    dash = json.loads(DASHBOARD.read_text())
    exprs = [t["expr"] for p in dash["panels"] for t in p["targets"]]
    for v in dash["templating"]["list"]:  # label_values(metric, label): some series has the label
        metric, label = v["query"]["query"].removeprefix("label_values(").rstrip(")").split(", ")
        exprs.append(f'count by ({label}) ({metric}{{{label}!=""}})')
    for name, value in VARIABLES.items():
        exprs = [e.replace(name, value) for e in exprs]
    return exprs


def _rules() -> list[dict]:
    return [r for f in RULES for g in yaml.safe_load(f.read_text())["groups"] for r in g["rules"]]


@pytest.mark.slow
def test_dashboard_and_rules_find_data(checkpoint: Path, dataset: Path, tmp_path: Path) -> None:
    from insight_desk.store import Store

    model = tmp_path / "model"
    shutil.copytree(checkpoint, model)
    store = Store(f"sqlite:///{tmp_path / 'desk.sqlite3'}")
    with sidecar_process(model, "--robot-label-cap", "8") as sidecar, DeskThread(store) as desk:
        config = {
            "global": {"scrape_interval": "1s", "evaluation_interval": "1s"},
            "rule_files": [str(f) for f in RULES],
            "scrape_configs": [
                {
                    "job_name": "insight-sidecar",
                    "static_configs": [{"targets": [f"127.0.0.1:{sidecar.metrics_port}"]}],
                },
                {"job_name": "insight-desk", "static_configs": [{"targets": [desk.url.removeprefix("http://")]}]},
            ],
        }
        (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(config))
        port = _free_port()
        prom = subprocess.Popen(
            [
                "prometheus",
                f"--config.file={tmp_path / 'prometheus.yml'}",
                f"--storage.tsdb.path={tmp_path / 'tsdb'}",
                f"--web.listen-address=127.0.0.1:{port}",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            wait_for(lambda: _ready(port), 30, "Prometheus did not become ready")
            wait_for(lambda: _query(port, 'up{job="insight-sidecar"} == 1'), 30, "no scrape")
            wait_for(lambda: _query(port, 'up{job="insight-desk"} == 1'), 30, "no desk scrape")
            fleet = threading.Thread(
                target=run_fleet,
                args=(
                    FleetConfig(
                        address=sidecar.grpc_address, data=str(dataset), robots=6, rate_hz=10, duration_s=12
                    ),
                ),
            )
            fleet.start()
            with HelpClient(sidecar.grpc_address, deadline_s=1.0) as client:
                # Data for the reject and reload-failure series: a bad payload, a broken model file.
                with pytest.raises(Exception, match="features"):
                    client.score(features_request(np.full((4, 4), np.nan), "bad-robot", "bad-ep", 0))
                meta = (model / "insight.json").read_text()
                (model / "insight.json").write_text("{broken")
                assert not client.reload_model().reloaded
                (model / "insight.json").write_text(meta)
            # Data for the desk's series, raised after its first scrape so that rates see them: a
            # refused request (errors), a raised one answered (time to answer, answers by kind).
            assert desk.http.put(new_id(), body(step=-1)).status == 400
            rid = new_id()
            assert desk.http.put(rid, body()).status == 201
            assert desk.http.answer(rid, "resume").status == 200
            fleet.join(timeout=60)
            wait_for(lambda: _query(port, "insight:score_duration_seconds:p99_5m"), 30, "no recorded rules")
            missing = [e for e in _dashboard_exprs() if not _query(port, e)]
            assert not missing, f"dashboard queries without data: {missing}"
            for rule in _rules():
                if "record" in rule:
                    assert _query(port, rule["record"]), f"recording rule without data: {rule['record']}"
                else:
                    _query(port, rule["expr"])  # evaluates (firing or not)
                    for name, matchers in SELECTOR.findall(rule["expr"]):
                        assert _query(port, name + matchers), (
                            f"{rule['alert']} reads {name}{matchers}: no data"
                        )
        finally:
            prom.terminate()
            prom.wait(timeout=20)


def _ready(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/-/ready", timeout=2) as r:
            return r.status == 200
    except OSError:
        return False
