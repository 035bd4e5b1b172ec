# Grafana datasource provisioning: the fleet's Prometheus with a fixed uid, which the
# dashboards reference directly (no ${DS_...} import placeholders).
apiVersion: 1
datasources:
  - name: Prometheus
    uid: insight-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    jsonData:
      timeInterval: 5s
