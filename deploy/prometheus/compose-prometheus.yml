# Prometheus config inside deploy/compose.yaml: same rules, the sidecar's service name as target.
global:
  scrape_interval: 5s
  evaluation_interval: 5s
rule_files:
  - rules/insight-recording.yml
  - rules/insight-alerts.yml
scrape_configs:
  # The alerts match this job name (rules/insight-alerts.yml, InsightSidecarDown).
  - job_name: insight-sidecar
    static_configs:
      - targets: ["sidecar:9464"]
