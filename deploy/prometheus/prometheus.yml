# Prometheus scrape config for the INSIGHT sidecar fleet.
# Local use: `prometheus --config.file=deploy/prometheus/prometheus.yml` beside `insight serve`
# (metrics on 127.0.0.1:9464 by default) and `insight desk serve` (127.0.0.1:8470). In compose and Kubernetes the targets differ (see
# deploy/compose.yaml and the ServiceMonitor in deploy/k8s/).
global:
  scrape_interval: 5s
  evaluation_interval: 5s

rule_files:
  - rules/insight-recording.yml
  - rules/insight-alerts.yml

scrape_configs:
  # The alerts match this job name (rules/insight-alerts.yml, InsightSidecarDown).
  - job_name: insight-sidecar
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:9464"]
  # The desk's alerts match this job name (rules/insight-alerts.yml, InsightDeskDown).
  - job_name: insight-desk
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:8470"]
