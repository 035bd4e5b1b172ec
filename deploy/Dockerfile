# INSIGHT sidecar image: CPU torch, non-root, health checked through grpc.health.v1.
# Build from the repository root:  docker build -f deploy/Dockerfile -t insight-sidecar .
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# ---- build: wheels for the project and its server extra --------------------------------------
FROM ${PYTHON_IMAGE} AS build
# The CPU build of torch (the default wheel on Linux carries CUDA and is several GB).
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
WORKDIR /src
COPY pyproject.toml README.md ./
COPY insight_core ./insight_core
COPY server ./server
COPY client ./client
COPY sim ./sim
COPY insight_cli ./insight_cli
COPY proto ./proto
RUN pip wheel --no-cache-dir --wheel-dir /wheels --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}" \
 && pip wheel --no-cache-dir --wheel-dir /wheels ".[server]"

# ---- runtime ---------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE} AS runtime
RUN useradd --system --uid 10001 --home-dir /nonexistent --shell /usr/sbin/nologin insight
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir --no-index --find-links /wheels "insight-sidecar[server]" && rm -rf /wheels
USER 10001
# gRPC, Zenoh, metrics. Inside a container the sidecar must bind beyond loopback to be reached,
# so it needs TLS and a token (INSIGHT_TLS_CERT/_KEY, INSIGHT_AUTH_TOKEN_FILE, a tls/ Zenoh
# endpoint) or it refuses to start; INSIGHT_ALLOW_INSECURE names listeners exempted (SECURITY.md).
EXPOSE 50051 7447 9464
ENV INSIGHT_GRPC_ADDRESS=0.0.0.0:50051 \
    INSIGHT_ZENOH_ENDPOINT=tcp/0.0.0.0:7447 \
    INSIGHT_METRICS_ADDRESS=0.0.0.0:9464 \
    PYTHONUNBUFFERED=1
# grpc.health.v1 must answer SERVING; over TLS when INSIGHT_PROBE_CA (and, under mutual TLS,
# INSIGHT_PROBE_CERT/_KEY) are set (server/probe.py).
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 CMD \
  python -m insight_server.probe
STOPSIGNAL SIGTERM
ENTRYPOINT ["insight", "serve"]
