# For the Prometheus Operator (CRD monitoring.coreos.com/v1). Without the operator, use
# deploy/prometheus/prometheus.yml with kubernetes_sd_configs instead.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: insight-sidecar
  labels:
    app.kubernetes.io/name: insight-sidecar
spec:
  # The job label: the Service's app.kubernetes.io/name (insight-sidecar), as in the compose and
  # local scrape configs, so the alerts' job matcher holds everywhere (without it the Operator
  # names the job after the Service, insight-sidecar-metrics; the alerts match that too).
  jobLabel: app.kubernetes.io/name
  # Only the metrics Service (the robots' Service does not carry the metrics port).
  selector:
    matchLabels:
      app.kubernetes.io/name: insight-sidecar
      app.kubernetes.io/component: metrics
  endpoints:
    - port: metrics
      path: /metrics
      interval: 15s
