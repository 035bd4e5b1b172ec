"""The desk's alerts and dashboard panels ask only for metrics a real desk exports (the names in
their expressions, checked against a served desk's /metrics after a raise and an answer); promtool
runs their unit tests in tests/deploy/test_deploy_files.py."""

from __future__ import annotations

import json
import re
from pathlib import Path

import yaml

from insight_desk.store import Store
from tests.desk.deskutil import DeskThread, body, new_id

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
NAME = re.compile(r"\binsight_desk_[a-z_]+")


def exported(sqlite_url: str) -> set[str]:
    store = Store(sqlite_url)
    with DeskThread(store) as d:
        rid = new_id()
        d.http.put(rid, body())
        d.http.answer(rid, "resume")
        text = d.http.call("GET", "/metrics").raw.decode()
    store.close()
    return set(re.findall(r"^(insight_desk_[a-z_]+)", text, re.M))


def test_desk_alerts_and_panels_use_exported_metrics(sqlite_url: str) -> None:
    names = exported(sqlite_url)
    rules = yaml.safe_load((DEPLOY / "prometheus/rules/insight-alerts.yml").read_text())["groups"]
    (group,) = [g for g in rules if g["name"] == "insight-desk-alerts"]
    alerts = {r["alert"]: r["expr"] for r in group["rules"]}
    assert {"InsightDeskRequestWaiting", "InsightDeskDown", "InsightDeskDatabaseDown", "InsightDeskErrors"} \
        <= set(alerts)
    dash = json.loads((DEPLOY / "grafana/dashboards/insight-fleet.json").read_text())
    desk_panels = [p for p in dash["panels"] if p["title"].startswith("Desk: ")]
    assert any(p["type"] == "row" and p["title"] == "Help desk" for p in dash["panels"])
    exprs = list(alerts.values()) + [t["expr"] for p in desk_panels for t in p["targets"]]
    used = {n for e in exprs for n in NAME.findall(e)}
    assert used and used <= names, used - names
    assert "60" in alerts["InsightDeskRequestWaiting"]
    assert 'job="insight-desk"' in alerts["InsightDeskDown"]
