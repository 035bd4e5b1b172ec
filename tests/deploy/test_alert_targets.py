"""The sidecar-down alerts match the targets as each shipped scrape setup labels them: the compose
and local Prometheus configs (job_name) and the Prometheus Operator's ServiceMonitor (the job from
the metrics Service's label named by jobLabel, else the Service's name); alerts_test.yml fires
InsightSidecarDown on each of those label sets (promtool runs it in test_deploy_files.py). The help
desk's job (`insight-desk`, read by InsightDeskDown) is in both configs and is no sidecar's."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
PROM = DEPLOY / "prometheus"
TARGET_ALERTS = ("InsightSidecarDown", "InsightSidecarAbsent")
DESK_JOB = "insight-desk"


def _load(path: Path) -> dict:
    return yaml.safe_load(path.read_text())


def _alert(name: str) -> dict:
    return next(r for g in _load(PROM / "rules" / "insight-alerts.yml")["groups"] for r in g["rules"]
                if r.get("alert") == name)


def _job_regex(expr: str) -> re.Pattern:
    (value,) = re.findall(r'up\{job=~"([^"]+)"\}', expr)
    return re.compile(value)  # PromQL regex matchers are anchored: fullmatch


def _operator_jobs() -> set[str]:
    """The job a target gets from the ServiceMonitor as shipped, and without its jobLabel."""
    monitor = _load(DEPLOY / "k8s" / "servicemonitor.yaml")
    wanted = monitor["spec"]["selector"]["matchLabels"]
    (service,) = [s for s in yaml.safe_load_all((DEPLOY / "k8s" / "service.yaml").read_text())
                  if wanted.items() <= s["metadata"]["labels"].items()]
    name, labels = service["metadata"]["name"], service["metadata"]["labels"]
    return {labels.get(monitor["spec"].get("jobLabel", ""), name), name}


def _jobs_of(config: str) -> set[str]:
    return {c["job_name"] for c in _load(PROM / config)["scrape_configs"]}


def _config_jobs() -> set[str]:
    """The sidecar's jobs in the local and compose configs."""
    return (_jobs_of("prometheus.yml") | _jobs_of("compose-prometheus.yml")) - {DESK_JOB}


def test_the_target_alerts_match_every_shipped_job_label() -> None:
    jobs = _config_jobs() | _operator_jobs()
    assert len(jobs) >= 2  # insight-sidecar and the metrics Service's name
    for name in TARGET_ALERTS:
        pattern = _job_regex(_alert(name)["expr"])
        assert all(pattern.fullmatch(j) for j in jobs), (name, jobs)
        assert not pattern.fullmatch("node")


def test_the_service_monitor_sets_the_same_job_as_compose() -> None:
    monitor = _load(DEPLOY / "k8s" / "servicemonitor.yaml")
    assert monitor["spec"]["jobLabel"] == "app.kubernetes.io/name"
    assert _config_jobs() <= _operator_jobs()


def test_promtool_cases_cover_compose_and_operator_labels() -> None:
    """InsightSidecarDown fires in alerts_test.yml with the compose target and with the Operator's
    target labels (namespace, service, pod, container, endpoint) for every job the Operator may set."""
    compose_target = _load(PROM / "compose-prometheus.yml")["scrape_configs"][0]["static_configs"][0]
    fired = []
    for t in _load(PROM / "tests" / "alerts_test.yml")["tests"]:
        for case in t["alert_rule_test"]:
            if case["alertname"] == "InsightSidecarDown":
                fired += [a["exp_labels"] for a in case["exp_alerts"]]
    compose = [a for a in fired if a.get("instance") in compose_target["targets"]]
    assert compose and all(a["job"] in _config_jobs() for a in compose)
    operator_keys = {"namespace", "service", "pod", "container", "endpoint"}
    operator_jobs = {a["job"] for a in fired if operator_keys <= a.keys()}
    assert operator_jobs == _operator_jobs()


def test_both_configs_scrape_the_desk_as_its_alert_reads_it() -> None:
    assert _alert("InsightDeskDown")["expr"] == f'up{{job="{DESK_JOB}"}} == 0'
    assert all(DESK_JOB in _jobs_of(f) for f in ("prometheus.yml", "compose-prometheus.yml"))
    for name in TARGET_ALERTS:
        assert not _job_regex(_alert(name)["expr"]).fullmatch(DESK_JOB)  # a desk is no sidecar
