"""The deployment files, validated with real tools (no Docker engine or cluster here).

promtool comes from Debian's `prometheus` package (CI installs it); the Kubernetes and compose
schemas ship inside the `kubernetes-validate` and `check-jsonschema` packages (no download).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
PROM = DEPLOY / "prometheus"
DASHBOARD = DEPLOY / "grafana" / "dashboards" / "insight-fleet.json"
DATASOURCE_UID = "insight-prometheus"

needs_promtool = pytest.mark.skipif(
    shutil.which("promtool") is None, reason="promtool not installed (Debian package `prometheus`)"
)


def run(*cmd: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)


@needs_promtool
@pytest.mark.parametrize("config", ["prometheus.yml", "compose-prometheus.yml"])
def test_promtool_check_config(config: str) -> None:
    done = run("promtool", "check", "config", str(PROM / config))
    assert done.returncode == 0, done.stdout + done.stderr


@needs_promtool
def test_promtool_check_rules() -> None:
    done = run("promtool", "check", "rules", *map(str, sorted((PROM / "rules").glob("*.yml"))))
    assert done.returncode == 0, done.stdout + done.stderr


@needs_promtool
def test_promtool_unit_tests_fire_and_clear_every_alert() -> None:
    done = run("promtool", "test", "rules", str(PROM / "tests" / "alerts_test.yml"))
    assert done.returncode == 0, done.stdout + done.stderr
    alerts = {
        r["alert"]
        for g in yaml.safe_load((PROM / "rules" / "insight-alerts.yml").read_text())["groups"]
        for r in g["rules"]
    }
    tests = yaml.safe_load((PROM / "tests" / "alerts_test.yml").read_text())["tests"]
    fired, cleared = set(), set()
    for t in tests:
        for case in t["alert_rule_test"]:
            (fired if case["exp_alerts"] else cleared).add(case["alertname"])
    assert alerts <= fired and alerts <= cleared, (alerts - fired, alerts - cleared)


def test_every_alert_has_summary_description_runbook() -> None:
    for group in yaml.safe_load((PROM / "rules" / "insight-alerts.yml").read_text())["groups"]:
        for rule in group["rules"]:
            assert {"summary", "description", "runbook"} <= set(rule["annotations"]), rule["alert"]
            assert rule["labels"]["severity"] in {"warning", "critical"}


def test_dashboard_uses_a_fixed_datasource_uid() -> None:
    text = DASHBOARD.read_text()
    assert "${DS_" not in text
    dash = json.loads(text)
    refs = [p["datasource"] for p in dash["panels"]] + [
        t["datasource"] for p in dash["panels"] for t in p["targets"]
    ]
    refs += [v["datasource"] for v in dash["templating"]["list"] if "datasource" in v]
    assert refs and all(r == {"type": "prometheus", "uid": DATASOURCE_UID} for r in refs)
    provisioned = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yaml").read_text())
    assert provisioned["datasources"][0]["uid"] == DATASOURCE_UID
    titles = {p["title"] for p in dash["panels"]}
    for needed in (
        "Help-trigger rate by reason",
        "Time to first help (steps, failed episodes)",
        "Help requests per episode by outcome",
        "Episodes by outcome",
        "Score latency p50 / p99",
        "Throughput by transport",
        "Rejected requests by reason",
        "Active episodes",
        "Model version",
        "Help-trigger rate per robot",
    ):
        assert needed in titles
    assert [v["name"] for v in dash["templating"]["list"]] == ["robot"]
    assert len({p["id"] for p in dash["panels"]}) == len(dash["panels"])


MANIFESTS = ["configmap.yaml", "deployment.yaml", "service.yaml", "hpa.yaml", "pdb.yaml"]


@pytest.mark.parametrize("manifest", MANIFESTS)
def test_kubernetes_manifests_match_the_schema(manifest: str) -> None:
    done = run(sys.executable, "-m", "kubernetes_validate", "--strict", str(DEPLOY / "k8s" / manifest))
    assert done.returncode == 0, done.stdout + done.stderr


def test_deployment_probes_use_grpc_health() -> None:
    (deploy,) = yaml.safe_load_all((DEPLOY / "k8s" / "deployment.yaml").read_text())
    container = deploy["spec"]["template"]["spec"]["containers"][0]
    for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
        assert container[probe]["grpc"]["port"] == 50051
    assert deploy["spec"]["template"]["spec"]["securityContext"]["runAsNonRoot"] is True
    kustomize = yaml.safe_load((DEPLOY / "k8s" / "kustomization.yaml").read_text())
    assert sorted(kustomize["resources"]) == sorted([*MANIFESTS, "servicemonitor.yaml"])


def test_service_monitor_selects_one_service_by_port_name() -> None:
    monitor = yaml.safe_load((DEPLOY / "k8s" / "servicemonitor.yaml").read_text())
    assert monitor["apiVersion"] == "monitoring.coreos.com/v1" and monitor["kind"] == "ServiceMonitor"
    services = list(yaml.safe_load_all((DEPLOY / "k8s" / "service.yaml").read_text()))
    wanted = monitor["spec"]["selector"]["matchLabels"]
    chosen = [s for s in services if wanted.items() <= s["metadata"]["labels"].items()]
    assert len(chosen) == 1
    port_names = {p["name"] for p in chosen[0]["spec"]["ports"]}
    assert {e["port"] for e in monitor["spec"]["endpoints"]} <= port_names


def test_compose_file_matches_the_compose_spec() -> None:
    done = run(
        sys.executable,
        "-m",
        "check_jsonschema",
        "--builtin-schema",
        "vendor.compose-spec",
        str(DEPLOY / "compose.yaml"),
    )
    assert done.returncode == 0, done.stdout + done.stderr
    services = yaml.safe_load((DEPLOY / "compose.yaml").read_text())["services"]
    assert set(services) == {"sidecar", "prometheus", "grafana", "fleet"}


def test_dockerfile_is_multistage_cpu_nonroot_with_grpc_healthcheck() -> None:
    from dockerfile_parse import DockerfileParser

    parser = DockerfileParser(path=str(DEPLOY / "Dockerfile"))
    instructions = [i["instruction"] for i in parser.structure]
    assert instructions.count("FROM") == 2
    users = [i["value"] for i in parser.structure if i["instruction"] == "USER"]
    assert users and users[-1] not in {"root", "0"}
    health = next(i["value"] for i in parser.structure if i["instruction"] == "HEALTHCHECK")
    assert "grpc_health.v1" in health and "SERVING" in health
    assert re.search(r"TORCH_INDEX_URL=\S+/cpu\b", parser.content)
    for copied in re.findall(r"^COPY (\S+) ", parser.content, re.M):
        if not copied.startswith("--from"):
            assert (ROOT / copied).exists(), copied
