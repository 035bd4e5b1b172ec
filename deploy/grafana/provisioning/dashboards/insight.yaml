# Grafana dashboard provisioning: loads every JSON file of /var/lib/grafana/dashboards/insight.
apiVersion: 1
providers:
  - name: insight
    folder: INSIGHT
    type: file
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards/insight
