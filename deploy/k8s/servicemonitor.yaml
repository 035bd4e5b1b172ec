# For the Prometheus Operator (CRD monitoring.coreos.com/v1). Without the operator, use
# deploy/prometheus/prometheus.yml with kubernetes_sd_configs instead.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: insight-sidecar
  labels:
    app.kubernetes.io/name: insight-sidecar
spec:
  # Only the ClusterIP Service, not its headless twin (the same pods would be scraped twice).
  selector:
    matchLabels:
      app.kubernetes.io/name: insight-sidecar
      app.kubernetes.io/component: api
  endpoints:
    - port: metrics
      path: /metrics
      interval: 15s
