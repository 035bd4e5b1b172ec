# INSIGHT sidecar image: CPU torch, non-root, read-only friendly, the shipped model compiled ahead
# of time, health checked through grpc.health.v1. How to build it, with a registry or without
# one (a Debian base made by debootstrap, wheels built beforehand): deploy/IMAGE.md.
#   podman build --format docker -f deploy/Dockerfile -t insight-sidecar .    (or docker build)
#
# PYTHON_IMAGE is the final stage's base: Debian bookworm with Python 3.11 (python:3.11-slim, or a
# debootstrap base with python3 and python3-venv). BUILD_IMAGE is the build stages' base, the same
# by default; it must have the same Python at the same path (the virtual environment is copied
# across), and g++ is installed there from Debian when it has none.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm
ARG BUILD_IMAGE=${PYTHON_IMAGE}

# ---- requirements: the project's, from pyproject.toml alone ----------------------------------
FROM ${BUILD_IMAGE} AS requirements
COPY pyproject.toml deploy/requirements.py /tmp/
RUN python3 /tmp/requirements.py /tmp/pyproject.toml > /requirements.txt

# ---- deps: a virtual environment with torch and every requirement, not the project ------------
FROM ${BUILD_IMAGE} AS deps
# The CPU build of torch (the default wheel on Linux carries CUDA and is several GB).
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# Where no package index is reachable: wheels built beforehand in deploy/wheelhouse/ (torch and
# every requirement, setuptools and wheel included) and --build-arg PIP_NO_INDEX=1. pip reads
# both from the environment; PIP_NO_INDEX stays unset unless it is passed.
ARG PIP_NO_INDEX
ARG PIP_FIND_LINKS=/wheelhouse
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PIP_PROGRESS_BAR=off
# AOTInductor compiles the model's kernels with a C++ compiler, in the compile stage only.
RUN command -v g++ >/dev/null || { apt-get update \
  && apt-get install -y --no-install-recommends g++ && rm -rf /var/lib/apt/lists/*; }
COPY deploy/wheelhouse/ /wheelhouse/
RUN python3 -m venv /opt/insight/venv
ENV PATH=/opt/insight/venv/bin:$PATH
RUN pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"
# Copied by content: a change to the code, or to pyproject.toml that leaves the requirements as
# they were, keeps this layer (and the final stage's copy of the environment) cached.
COPY --from=requirements /requirements.txt /tmp/
RUN pip install -r /tmp/requirements.txt && pip check

# ---- compile: the shipped model compiled by AOTInductor, from insight_core alone --------------
FROM deps AS compile
# Only insight_core (the model, its runtime and the shipped checkpoint; it imports nothing else of
# the project), so that a change elsewhere in the code does not compile again.
COPY insight_core /src/insight_core
# Compiled into the image's runtime cache (insight_core/runtime.py), so the read-only container
# loads it at start and needs no compiler. A package is keyed by, among others, the CPU's flags:
# a node whose CPU differs from the build machine's finds none and serves the eager model (a
# WARNING at start; deploy/IMAGE.md).
ENV INSIGHT_RUNTIME_CACHE=/opt/insight/runtime
RUN PYTHONPATH=/src python -c "from insight_core.default_model import default_model_path; \
from insight_core.scoring import Scorer; \
s = Scorer.from_checkpoint(default_model_path(), runtime='compiled'); \
assert s.runtime.name == 'compiled', s.runtime.note; \
print('compiled', s.version, 'in', round(s.runtime.startup_s, 1), 's')"

# ---- build: the project, beside the environment -----------------------------------------------
FROM deps AS build
ARG PIP_NO_INDEX
ARG PIP_FIND_LINKS=/wheelhouse
COPY . /src
# In /opt/insight/app (on PYTHONPATH in the final stage), its console script in app/bin.
RUN pip install --no-deps --target /opt/insight/app /src

# ---- venv: the environment without what only a compiler uses ----------------------------------
FROM deps AS venv
# torch's C++ headers and test binaries (about 145 MB).
RUN python -c "import pathlib, shutil, torch; root = pathlib.Path(torch.__file__).parent; \
[shutil.rmtree(root / d) for d in ('include', 'test') if (root / d).is_dir()]"

# ---- runtime: no compiler, no pip cache, no build tree ----------------------------------------
FROM ${PYTHON_IMAGE} AS runtime
RUN useradd --system --uid 10001 --home-dir /nonexistent --shell /usr/sbin/nologin insight \
 && install -d -o 10001 -g 10001 -m 0700 /var/lib/insight-desk
COPY --from=venv /opt/insight/venv /opt/insight/venv
COPY --from=build /opt/insight/app /opt/insight/app
COPY --from=compile /opt/insight/runtime /opt/insight/runtime
USER 10001
# gRPC, Zenoh, metrics. Inside a container the sidecar must bind beyond loopback to be reached,
# so it needs TLS and a token (INSIGHT_TLS_CERT/_KEY, INSIGHT_AUTH_TOKEN_FILE, a tls/ Zenoh
# endpoint) or it refuses to start; INSIGHT_ALLOW_INSECURE names listeners exempted (SECURITY.md).
# The state key comes from a mounted file (--state-key-file; SCALING.md): the root file system
# may be read-only and HOME does not exist.
# The same image runs the help desk (`insight desk serve`, port 8470; its SQLite file under the
# volume /var/lib/insight-desk, owned by the service user).
EXPOSE 50051 7447 9464 8470
ENV PATH=/opt/insight/app/bin:/opt/insight/venv/bin:$PATH \
    PYTHONPATH=/opt/insight/app \
    INSIGHT_RUNTIME_CACHE=/opt/insight/runtime \
    INSIGHT_GRPC_ADDRESS=0.0.0.0:50051 \
    INSIGHT_ZENOH_ENDPOINT=tcp/0.0.0.0:7447 \
    INSIGHT_METRICS_ADDRESS=0.0.0.0:9464 \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1
# grpc.health.v1 must answer SERVING; over TLS when INSIGHT_PROBE_CA (and, under mutual TLS,
# INSIGHT_PROBE_CERT/_KEY) are set (server/probe.py).
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 CMD \
  python -m insight_server.probe
STOPSIGNAL SIGTERM
ENTRYPOINT ["insight", "serve"]
