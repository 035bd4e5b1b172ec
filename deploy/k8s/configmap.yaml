apiVersion: v1
kind: ConfigMap
metadata:
  name: insight-sidecar
  labels:
    app.kubernetes.io/name: insight-sidecar
data:
  # Read by `insight serve` as environment variables (INSIGHT_<SETTING>); see the README.
  # Beyond loopback every listener needs TLS and a token, or `insight serve` refuses to start
  # (deploy/SECURITY.md). The files come from the Secrets mounted in deployment.yaml.
  INSIGHT_GRPC_ADDRESS: "0.0.0.0:50051"
  INSIGHT_TLS_CERT: "/etc/insight/tls/tls.crt"
  INSIGHT_TLS_KEY: "/etc/insight/tls/tls.key"
  # Mutual TLS: robots present a certificate from this CA (and the scoring token); the same CA
  # verifies the Zenoh routers.
  INSIGHT_TLS_CLIENT_CA: "/etc/insight/tls/ca.crt"
  INSIGHT_AUTH_TOKEN_FILE: "/etc/insight/tokens/auth-token"
  # No INSIGHT_ADMIN_TOKEN_FILE: AdminService is off on this non-loopback listener; reload the
  # model by rolling the Deployment (or SIGHUP), see SECURITY.md.
  # Metrics carry no secrets and have no TLS: allowed beyond loopback, reachable only from the
  # monitoring namespace (networkpolicy.yaml) and not through the robots' Service.
  INSIGHT_METRICS_ADDRESS: "0.0.0.0:9464"
  INSIGHT_ALLOW_INSECURE: "metrics"
  # Zenoh over zenoh's own TLS, to the fleet's routers (see SCALING.md).
  INSIGHT_ZENOH_ENDPOINT: "tls/0.0.0.0:7447"
  INSIGHT_ZENOH_CONNECT: "tls/zenoh-router:7447"
  # Queries (insight/<robot>/score) are answered by one pod, whichever; but every pod whose
  # INSIGHT_ZENOH_ROBOTS matches scores each step a robot publishes (insight/<robot>/steps). All
  # pods of this Deployment share this value: robots that publish get one Deployment per robot
  # chunk (an overlay setting, e.g., "site-a-$*"), see SCALING.md.
  INSIGHT_ZENOH_ROBOTS: "*"
