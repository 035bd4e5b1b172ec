# Prometheus config inside deploy/compose.yaml: same rules, the services' names as targets.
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
  # The desk's alerts match this job name (rules/insight-alerts.yml, InsightDeskDown); the desk
  # serves /metrics on its TLS port.
  - job_name: insight-desk
    scheme: https
    tls_config:
      ca_file: /run/secrets/ca_crt
      server_name: desk
    static_configs:
      - targets: ["desk:8470"]
