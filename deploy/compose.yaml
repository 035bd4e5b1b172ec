# Local fleet: sidecar, help desk, Prometheus (with the rules), Grafana (provisioned) and the fleet
# simulator.
#   deploy/make-dev-certs.sh deploy/secrets     # throwaway CA, sidecar + robot certs, tokens
#   docker compose -f deploy/compose.yaml up --build
# Grafana: http://localhost:3000 (anonymous viewer), Prometheus: http://localhost:9090, the desk's
# operator page: https://localhost:8470 (log in with the token in secrets/desk-operators).
# The sidecar serves gRPC and Zenoh over mutual TLS with a scoring token (deploy/SECURITY.md);
# its ports are published on the host's loopback only. Metrics are plaintext on the compose
# network for Prometheus (allowed with INSIGHT_ALLOW_INSECURE=metrics).
name: insight

secrets:
  tls_crt:
    file: ${INSIGHT_SECRETS:-./secrets}/sidecar.crt
  tls_key:
    file: ${INSIGHT_SECRETS:-./secrets}/sidecar.key
  ca_crt:
    file: ${INSIGHT_SECRETS:-./secrets}/ca.crt
  auth_token:
    file: ${INSIGHT_SECRETS:-./secrets}/auth-token
  state_key:
    file: ${INSIGHT_SECRETS:-./secrets}/state.key
  desk_crt:
    file: ${INSIGHT_SECRETS:-./secrets}/desk.crt
  desk_key:
    file: ${INSIGHT_SECRETS:-./secrets}/desk.key
  desk_robot_token:
    file: ${INSIGHT_SECRETS:-./secrets}/desk-robot-token
  desk_operators:
    file: ${INSIGHT_SECRETS:-./secrets}/desk-operators

volumes:
  desk-data:  # the desk's SQLite file: requests survive a restart of the container

services:
  sidecar:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: insight-sidecar:latest
    secrets: [tls_crt, tls_key, ca_crt, auth_token, state_key]
    environment:
      INSIGHT_TLS_CERT: /run/secrets/tls_crt
      INSIGHT_TLS_KEY: /run/secrets/tls_key
      INSIGHT_TLS_CLIENT_CA: /run/secrets/ca_crt
      INSIGHT_AUTH_TOKEN_FILE: /run/secrets/auth_token
      # the key that signs each episode's state: a read-only root has nowhere to generate one
      INSIGHT_STATE_KEY_FILE: /run/secrets/state_key
      INSIGHT_ZENOH_ENDPOINT: tls/0.0.0.0:7447
      INSIGHT_ALLOW_INSECURE: metrics
      INSIGHT_PROBE_CA: /run/secrets/ca_crt
      INSIGHT_PROBE_CERT: /run/secrets/tls_crt
      INSIGHT_PROBE_KEY: /run/secrets/tls_key
      INSIGHT_PROBE_SERVER_NAME: sidecar
    ports:
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:7447:7447"
      - "127.0.0.1:9464:9464"
    stop_grace_period: 15s

  desk:
    # The help desk (docs/desk.md): robots raise help requests, operators answer on its page. One
    # replica on a SQLite file; several replicas need --db postgresql://... (docs/operations.md).
    image: insight-sidecar:latest
    depends_on:
      - sidecar  # which builds the image
    entrypoint: ["insight", "desk", "serve"]
    command: ["--host", "0.0.0.0", "--port", "8470", "--db", "sqlite:////var/lib/insight-desk/desk.sqlite3",
              "--tls-cert", "/run/secrets/desk_crt", "--tls-key", "/run/secrets/desk_key",
              "--robot-token-file", "/run/secrets/desk_robot_token",
              "--operator-token-file", "/run/secrets/desk_operators"]
    secrets: [desk_crt, desk_key, desk_robot_token, desk_operators]
    volumes:
      - desk-data:/var/lib/insight-desk
    ports:
      - "127.0.0.1:8470:8470"
    healthcheck:
      disable: true  # the image's check probes the sidecar's gRPC health; the desk has /livez
    stop_grace_period: 10s

  prometheus:
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --web.enable-lifecycle
    volumes:
      - ./prometheus/compose-prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/rules:/etc/prometheus/rules:ro
    secrets: [ca_crt]  # the desk's /metrics is served over its TLS
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - sidecar
      - desk

  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/insight/insight-fleet.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards/insight:ro
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus

  fleet:
    image: insight-sidecar:latest
    # `insight fleet` has no TLS or token options yet, so it cannot reach this sidecar; it runs
    # only on request (`--profile fleet`) against a sidecar started with --allow-insecure grpc.
    profiles: ["fleet"]
    # Replays a rollout dataset as 10 robots at 10 Hz against the sidecar for 10 minutes.
    entrypoint: ["insight", "fleet"]
    command: ["--address", "sidecar:50051", "--robots", "10", "--rate", "10", "--duration", "600",
              "--data", "/data/rollouts"]
    volumes:
      - ${INSIGHT_FLEET_DATA:-./fleet-data}:/data/rollouts:ro
    depends_on:
      - sidecar
    restart: "no"
