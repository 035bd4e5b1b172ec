# Local fleet: sidecar, Prometheus (with the rules), Grafana (provisioned) and the fleet simulator.
#   docker compose -f deploy/compose.yaml up --build
# Grafana: http://localhost:3000 (anonymous viewer), Prometheus: http://localhost:9090.
name: insight

services:
  sidecar:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: insight-sidecar:latest
    ports:
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:9464:9464"
    stop_grace_period: 15s

  prometheus:
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --web.enable-lifecycle
    volumes:
      - ./prometheus/compose-prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/rules:/etc/prometheus/rules:ro
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - sidecar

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
    # Replays a rollout dataset as 10 robots at 10 Hz against the sidecar for 10 minutes.
    entrypoint: ["insight", "fleet"]
    command: ["--address", "sidecar:50051", "--robots", "10", "--rate", "10", "--duration", "600",
              "--data", "/data/rollouts"]
    volumes:
      - ${INSIGHT_FLEET_DATA:-./fleet-data}:/data/rollouts:ro
    depends_on:
      - sidecar
    restart: "no"
