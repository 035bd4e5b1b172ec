apiVersion: v1
kind: ConfigMap
metadata:
  name: insight-sidecar
  labels:
    app.kubernetes.io/name: insight-sidecar
data:
  # Read by `insight serve` as environment variables (INSIGHT_<SETTING>); see the README.
  INSIGHT_GRPC_ADDRESS: "0.0.0.0:50051"
  INSIGHT_METRICS_ADDRESS: "0.0.0.0:9464"
  # Zenoh peers of this replica connect to the fleet's routers (see SCALING.md).
  INSIGHT_ZENOH_ENDPOINT: "tcp/0.0.0.0:7447"
  INSIGHT_ZENOH_CONNECT: "tcp/zenoh-router:7447"
