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


MANIFESTS = ["configmap.yaml", "deployment.yaml", "service.yaml", "networkpolicy.yaml", "hpa.yaml",
             "pdb.yaml"]


@pytest.mark.parametrize("manifest", MANIFESTS)
def test_kubernetes_manifests_match_the_schema(manifest: str) -> None:
    done = run(sys.executable, "-m", "kubernetes_validate", "--strict", str(DEPLOY / "k8s" / manifest))
    assert done.returncode == 0, done.stdout + done.stderr


def test_deployment_probes_use_grpc_health_over_tls() -> None:
    (deploy,) = yaml.safe_load_all((DEPLOY / "k8s" / "deployment.yaml").read_text())
    container = deploy["spec"]["template"]["spec"]["containers"][0]
    for probe in ("readinessProbe", "startupProbe"):
        cmd = container[probe]["exec"]["command"]  # kubelet's grpc probe cannot speak TLS
        assert cmd[:3] == ["python", "-m", "insight_server.probe"] and "--ca" in cmd and "--cert" in cmd
    mounts = {m["name"]: m for m in container["volumeMounts"]}
    assert mounts["tls"]["readOnly"] and mounts["tokens"]["readOnly"] and mounts["state-key"]["readOnly"]
    secrets = {v["name"]: v["secret"]["secretName"] for v in deploy["spec"]["template"]["spec"]["volumes"]
               if "secret" in v}
    assert secrets == {"tls": "insight-sidecar-tls", "tokens": "insight-sidecar-tokens",
                       "state-key": "insight-sidecar-state-key"}
    # readable by the non-root user: group-readable, the pod's fsGroup owns the files
    assert deploy["spec"]["template"]["spec"]["securityContext"]["fsGroup"] == 10001
    assert all(v["secret"]["defaultMode"] == 0o440 for v in deploy["spec"]["template"]["spec"]["volumes"]
               if "secret" in v)
    assert deploy["spec"]["template"]["spec"]["securityContext"]["runAsNonRoot"] is True
    kustomize = yaml.safe_load((DEPLOY / "k8s" / "kustomization.yaml").read_text())
    assert sorted(kustomize["resources"]) == sorted([*MANIFESTS, "servicemonitor.yaml"])


def test_probes_ask_three_different_questions_and_liveness_is_answered_by_the_metrics_server() -> None:
    """startup: gRPC SERVING, with minutes for the first model compile; readiness: gRPC SERVING
    (NOT_SERVING while draining), failing fast; liveness: GET /livez on the metrics listener, which
    a draining pod still answers, so draining never restarts it. The probe path is served by the
    real metrics server."""
    import urllib.request

    from prometheus_client import CollectorRegistry

    from insight_server.metrics_http import start_metrics_server

    (deploy,) = _k8s("deployment.yaml")
    (cm,) = _k8s("configmap.yaml")
    container = deploy["spec"]["template"]["spec"]["containers"][0]
    startup, ready, live = (container[p] for p in ("startupProbe", "readinessProbe", "livenessProbe"))
    assert startup["exec"] == ready["exec"]  # both gRPC health over mutual TLS
    assert "exec" not in live and set(live["httpGet"]) == {"path", "port"}
    assert live["httpGet"]["path"] == "/livez"
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    assert live["httpGet"]["port"] == "metrics"
    assert cm["data"]["INSIGHT_METRICS_ADDRESS"].rsplit(":", 1) == ["0.0.0.0", str(ports["metrics"])]

    def budget_s(probe: dict) -> int:
        return probe.get("initialDelaySeconds", 0) + probe["periodSeconds"] * probe["failureThreshold"]

    assert budget_s(startup) >= 600  # the compiled runtime builds on first start: minutes
    assert budget_s(ready) <= 30  # a draining pod leaves the Service within seconds
    assert budget_s(live) > budget_s(ready)  # a stall restarts it only well after it left the Service
    assert "initialDelaySeconds" not in live  # the startupProbe gates it instead
    assert deploy["spec"]["template"]["spec"]["terminationGracePeriodSeconds"] < budget_s(live)

    server, _ = start_metrics_server(0, registry=CollectorRegistry())
    try:
        url = f"http://127.0.0.1:{server.server_port}{live['httpGet']['path']}"
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.status == 200 and r.read() == b"ok\n"
    finally:
        server.shutdown()


def test_replicas_spread_across_nodes_and_zones() -> None:
    (deploy,) = _k8s("deployment.yaml")
    pod = deploy["spec"]["template"]
    spread = {c["topologyKey"]: c for c in pod["spec"]["topologySpreadConstraints"]}
    assert set(spread) == {"kubernetes.io/hostname", "topology.kubernetes.io/zone"}
    assert spread["kubernetes.io/hostname"]["whenUnsatisfiable"] == "DoNotSchedule"
    assert spread["topology.kubernetes.io/zone"]["whenUnsatisfiable"] == "ScheduleAnyway"
    for c in spread.values():
        assert c["maxSkew"] == 1
        assert c["labelSelector"]["matchLabels"].items() <= pod["metadata"]["labels"].items()
        assert c["labelSelector"]["matchLabels"] == deploy["spec"]["selector"]["matchLabels"]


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
    assert set(services) == {"sidecar", "desk", "prometheus", "grafana", "fleet"}


def test_dockerfile_is_multistage_cpu_nonroot_with_grpc_healthcheck() -> None:
    from dockerfile_parse import DockerfileParser

    parser = DockerfileParser(path=str(DEPLOY / "Dockerfile"))
    instructions = [i["instruction"] for i in parser.structure]
    assert instructions.count("FROM") >= 2  # build stages, and a final one without them
    users = [i["value"] for i in parser.structure if i["instruction"] == "USER"]
    assert users and users[-1] not in {"root", "0"}
    health = next(i["value"] for i in parser.structure if i["instruction"] == "HEALTHCHECK")
    assert "insight_server.probe" in health  # grpc.health.v1 SERVING, over TLS when configured
    assert re.search(r"TORCH_INDEX_URL=\S+/cpu\b", parser.content)
    for copied in re.findall(r"^COPY (\S+) ", parser.content, re.M):
        if not copied.startswith("--from"):
            assert (ROOT / copied).exists(), copied


def _k8s(name: str) -> list[dict]:
    return list(yaml.safe_load_all((DEPLOY / "k8s" / name).read_text()))


def test_exposed_listeners_are_protected() -> None:
    """The ConfigMap passes the sidecar's own exposure check: TLS, mutual TLS and a token on gRPC
    and Zenoh, no admin token (AdminService off), metrics the only listener allowed insecure."""
    from insight_server.config import load_config
    from insight_server.security import check_serve_exposure, serve_listeners

    (cm,) = _k8s("configmap.yaml")
    env = cm["data"]
    assert "INSIGHT_ADMIN_TOKEN_FILE" not in env and env["INSIGHT_ALLOW_INSECURE"] == "metrics"
    config = load_config(env=env)
    listeners = {li.name: li for li in serve_listeners(config)}
    assert listeners["grpc"].tls and listeners["grpc"].authenticated
    assert listeners["zenoh"].tls and listeners["zenoh"].authenticated
    check_serve_exposure(config)


def _serve_config(args: list[str], env: dict[str, str]):
    """The ServeConfig `insight serve ARGS` builds under `env`, parsed by the command's own parser."""
    import argparse
    import dataclasses

    from insight_cli.serve import add_parser
    from insight_server.config import ServeConfig, load_config, parse_text

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    parsed = parser.parse_args(["serve", *args])
    flags = {}
    for f in dataclasses.fields(ServeConfig):
        value = getattr(parsed, f.name)
        flags[f.name] = (value if value is None or isinstance(value, bool)
                         else parse_text(f.name, value, f.name))
    return load_config(env=env, flags=flags)


def test_state_key_secret_is_mounted_and_passed_and_connections_age() -> None:
    """Every pod signs and opens episode states with the key of one Secret, mounted read-only
    and passed as --state-key-file; --max-connection-age-s makes robots reconnect and re-resolve."""
    from insight_server.security import check_serve_exposure

    (deploy,) = _k8s("deployment.yaml")
    (cm,) = _k8s("configmap.yaml")
    pod = deploy["spec"]["template"]["spec"]
    container = pod["containers"][0]
    config = _serve_config(container["args"], cm["data"])
    mount = next(m for m in container["volumeMounts"] if m["name"] == "state-key")
    assert mount["readOnly"] and config.state_key_file.startswith(mount["mountPath"] + "/")
    volume = next(v for v in pod["volumes"] if v["name"] == "state-key")
    assert volume["secret"] == {"secretName": "insight-sidecar-state-key", "defaultMode": 0o440}
    assert config.state_previous_key_file is None  # only while a key is being rotated
    assert 0 < config.max_connection_age_s <= 300
    check_serve_exposure(config)  # the flags change nothing of the exposure check
    assert deploy["spec"]["replicas"] >= 2
    (hpa,) = _k8s("hpa.yaml")
    assert hpa["spec"]["scaleTargetRef"]["name"] == deploy["metadata"]["name"]


def test_serve_help_lists_the_scale_out_flags() -> None:
    done = run(sys.executable, "-m", "insight_cli.main", "serve", "--help")
    assert done.returncode == 0, done.stderr
    for flag in ("--state-key-file", "--state-previous-key-file", "--max-connection-age-s",
                 "--zenoh-robots", "--workers"):
        assert flag in done.stdout, flag


NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)


@pytest.mark.skipif(NGINX is None, reason="nginx not installed (Debian package `nginx`)")
def test_nginx_grpc_proxy_config_is_accepted_by_nginx(tmp_path) -> None:
    """deploy/nginx/grpc-proxy.conf, rendered by deploy/nginx/render.py, passes `nginx -t`."""
    done = run(sys.executable, str(DEPLOY / "nginx" / "render.py"), "--listen", "127.0.0.1:18080",
               "127.0.0.1:50051", "127.0.0.1:50052")
    assert done.returncode == 0, done.stderr
    assert not [line for line in done.stdout.splitlines() if "@" in line.split("#")[0]]  # all filled
    (tmp_path / "nginx.conf").write_text(done.stdout)
    checked = run(NGINX, "-t", "-p", f"{tmp_path}/", "-c", "nginx.conf", "-e", "error.log")
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert "grpc_pass grpc://insight_sidecars;" in done.stdout
    assert done.stdout.count("server 127.0.0.1:5005") == 2


def test_public_service_carries_no_metrics_and_the_network_policy_limits_who_reaches_what() -> None:
    services = {s["metadata"]["name"]: s for s in _k8s("service.yaml")}
    assert {p["name"] for p in services["insight-sidecar"]["spec"]["ports"]} == {"grpc", "zenoh"}
    assert {p["name"] for p in services["insight-sidecar-metrics"]["spec"]["ports"]} == {"metrics"}
    (policy,) = _k8s("networkpolicy.yaml")
    assert set(policy["spec"]["policyTypes"]) == {"Ingress", "Egress"}
    rules = {tuple(sorted(p["port"] for p in r["ports"])): r["from"] for r in policy["spec"]["ingress"]}
    assert set(rules) == {(7447, 50051), (9464,)}
    assert rules[(9464,)] == [{"namespaceSelector": {"matchLabels": {
        "kubernetes.io/metadata.name": "monitoring"}}}]


def test_compose_sidecar_uses_tls_secrets_and_a_token() -> None:
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    env = compose["services"]["sidecar"]["environment"]
    needed = {"INSIGHT_TLS_CERT", "INSIGHT_TLS_KEY", "INSIGHT_TLS_CLIENT_CA", "INSIGHT_AUTH_TOKEN_FILE",
              "INSIGHT_STATE_KEY_FILE"}
    assert needed <= set(env)
    assert env["INSIGHT_ZENOH_ENDPOINT"].startswith("tls/")
    assert set(compose["services"]["sidecar"]["secrets"]) <= set(compose["secrets"])
    assert all(p.startswith("127.0.0.1:") for p in compose["services"]["sidecar"]["ports"])


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl CLI not installed")
def test_dev_certs_script_gives_a_pki_the_probe_and_clients_accept(tmp_path) -> None:
    """deploy/make-dev-certs.sh's PKI on a real grpc.aio server with mutual TLS: the probe (with
    the sidecar's own certificate) gets SERVING; a robot certificate is accepted; none is refused."""
    import asyncio

    import grpc.aio
    from grpc_health.v1 import health, health_pb2_grpc

    from insight_server.probe import check
    from insight_server.security import TlsFiles, server_credentials

    done = run("sh", str(DEPLOY / "make-dev-certs.sh"), str(tmp_path))
    assert done.returncode == 0, done.stderr
    s = tmp_path

    async def main() -> tuple[bool, bool, bool]:
        server = grpc.aio.server()
        health_pb2_grpc.add_HealthServicer_to_server(health.aio.HealthServicer(), server)
        tls = TlsFiles(str(s / "sidecar.crt"), str(s / "sidecar.key"), str(s / "ca.crt"))
        creds = server_credentials(tls)
        port = server.add_secure_port("127.0.0.1:0", creds)
        await server.start()
        try:
            addr, ca = f"127.0.0.1:{port}", str(s / "ca.crt")
            own = await asyncio.to_thread(check, addr, ca, "sidecar", str(s / "sidecar.crt"),
                                          str(s / "sidecar.key"))
            robot = await asyncio.to_thread(check, addr, ca, None, str(s / "robot.crt"), str(s / "robot.key"))
            none = await asyncio.to_thread(check, addr, ca, None, None, None, 1.0)
            return own, robot, none
        finally:
            await server.stop(0)

    assert asyncio.run(main()) == (True, True, False)
    assert len((s / "auth-token").read_text().strip()) == 64


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl CLI not installed")
def test_the_compose_desk_command_serves_over_tls_with_the_dev_pki(tmp_path) -> None:
    """The desk service's command as compose runs it (its /run/secrets files and volume pointed at
    make-dev-certs.sh's output and a temp folder): it binds beyond loopback, so it needs TLS and both
    tokens; Prometheus' job (the CA, server name `desk`) scrapes it; a robot's token raises."""
    import re
    import ssl
    import time
    import urllib.request

    from tests.desk.deskutil import body, new_id

    assert run("sh", str(DEPLOY / "make-dev-certs.sh"), str(tmp_path)).returncode == 0
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    desk = compose["services"]["desk"]
    assert set(desk["secrets"]) <= set(compose["secrets"]) and "--allow-insecure" not in desk["command"]
    assert all(p.startswith("127.0.0.1:") for p in desk["ports"])
    files = {f"/run/secrets/{k}": str(tmp_path / Path(v["file"]).name) for k, v in compose["secrets"].items()}
    args = [files.get(a, a).replace("/var/lib/insight-desk", str(tmp_path)) for a in desk["command"]]
    args[args.index("--port") + 1] = "0"
    args[args.index("--host") + 1] = "0.0.0.0"  # noqa: S104 (as in the container)
    log = tmp_path / "desk.log"
    with log.open("wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "insight_cli.main", "desk", "serve", *args],
                                stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while not (m := re.search(r"listening on https://[^:]+:(\d+)", log.read_text())):
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
        url = f"https://localhost:{m.group(1)}"
        job = next(c for c in yaml.safe_load((DEPLOY / "prometheus" / "compose-prometheus.yml").read_text())
                   ["scrape_configs"] if c["job_name"] == "insight-desk")
        assert job["scheme"] == "https" and job["tls_config"]["server_name"] == "desk"
        ctx = ssl.create_default_context(cafile=str(tmp_path / "ca.crt"))
        with urllib.request.urlopen(url + "/metrics", context=ctx, timeout=10) as r:
            assert b"insight_desk_open_requests" in r.read()
        token = (tmp_path / "desk-robot-token").read_text().strip()
        req = urllib.request.Request(url + f"/api/v1/requests/{new_id()}", method="PUT",
                                     data=json.dumps(body()).encode(),
                                     headers={"Authorization": f"Bearer {token}",
                                              "Content-Type": "application/json"})
        with urllib.request.urlopen(req, context=ctx, timeout=10) as r:
            assert r.status == 201
        assert re.fullmatch(r"operator:[0-9a-f]{64}\n", (tmp_path / "desk-operators").read_text())
    finally:
        proc.terminate()
        proc.wait(30)
