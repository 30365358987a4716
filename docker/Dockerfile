# den3d: one image for API replicas and learning workers (docker/compose.yaml runs both).
#
#   docker/build.sh        # assembles the context (docker/.context) and builds den3d:latest
#
# The context docker/build.sh assembles: the runtime's sources (pyproject.toml, README.md,
# models/, storage/, service/, clients/python/), build/wheels/ (the CPU torch wheel) and
# build/ca.crt (the CA bundle the host's pip trusts). BASE_IMAGE: python:3.11-slim, or a
# Debian bookworm made with debootstrap (python3, python3-venv) where no registry answers.
# CPU-only: the backbone runs on CPU and the image stays small. See docs/deployment.md.
ARG BASE_IMAGE=python:3.11-slim

# ---------------------------------------------------------------- deps: a virtualenv
FROM ${BASE_IMAGE} AS deps

ENV PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_CERT=/tmp/build/ca.crt \
    PATH=/opt/den3d/bin:$PATH
RUN python3 -m venv /opt/den3d
WORKDIR /src

# torch first and pinned, as the Makefile does: the CPU wheel in the context (the index has no
# +cpu builds, so nothing else can match; an unpinned torch from the index is the CUDA build).
# Its dependencies come from the index.
ARG TORCH_VERSION=2.13.0
COPY build/ /tmp/build/
RUN pip install --find-links /tmp/build/wheels "torch==${TORCH_VERSION}+cpu"

# The light client (den3d-client) before the project, which depends on it and is not on PyPI.
COPY clients/python/ clients/python/
RUN pip install ./clients/python

# The dependencies (read from pyproject.toml) in a stage of their own, so a code change
# reinstalls and re-copies none of them. The runtime only: tooling/ (den3d bench|loadtest|
# evaluate) and its extras stay out. otel: tracing stays off unless DEN3D_OTEL_ENABLED=true,
# but the image can turn it on. Then pip, setuptools and wheel leave the virtualenv.
COPY pyproject.toml ./
RUN python3 -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
print('\n'.join(d for d in p['dependencies'] + p['optional-dependencies']['otel'] \
if not d.startswith(('den3d-client', 'torch'))))" > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt "torch==${TORCH_VERSION}+cpu" \
    && pip uninstall -y -q pip setuptools wheel

# ---------------------------------------------------------------- app: den3d itself
FROM ${BASE_IMAGE} AS app

ENV PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_CERT=/tmp/build/ca.crt
# A throw-away pip installs den3d for the deps' interpreter (--python) into /opt/den3d-app
# (its build backend, setuptools, comes from the index).
RUN python3 -m venv /opt/pip-tool
COPY build/ca.crt /tmp/build/ca.crt
COPY --from=deps /opt/den3d /opt/den3d
WORKDIR /src
COPY pyproject.toml README.md ./
COPY models/ models/
COPY storage/ storage/
COPY service/ service/
RUN /opt/pip-tool/bin/pip --python /opt/den3d/bin/python install --no-deps --no-compile \
    --target /opt/den3d-app .

# ---------------------------------------------------------------- runtime
FROM ${BASE_IMAGE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PYTHONPATH=/opt/den3d-app \
    PATH=/opt/den3d-app/bin:/opt/den3d/bin:$PATH
# The dependencies' layer is reused as long as they do not change; den3d's is small.
COPY --from=deps /opt/den3d /opt/den3d
COPY --from=app /opt/den3d-app /opt/den3d-app

# Never run as root; var/ is the SQLite location of a single-container (lab) run.
RUN useradd --system --uid 10001 --user-group --home-dir /app --shell /usr/sbin/nologin den3d \
    && mkdir -p /app/var && chown -R den3d:den3d /app
WORKDIR /app
USER 10001:10001

# Listening off loopback requires DEN3D_API_KEYS (the service refuses to start without keys).
ENV DEN3D_HOST=0.0.0.0 \
    DEN3D_PORT=8000 \
    DEN3D_DATABASE_URL=sqlite:////app/var/den3d.db
EXPOSE 8000

# Ready = database reachable, backbone built, an active head loaded (503 until the first model
# is learned, i.e. until two categories are taught). Workers override this (no HTTP).
HEALTHCHECK --interval=10s --timeout=3s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import os, sys, urllib.request as u; sys.exit(u.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('DEN3D_PORT', '8000'), timeout=2).status != 200)"]

# Exec form: `den3d serve` is PID 1 and gets SIGTERM itself (graceful shutdown).
CMD ["den3d", "serve", "--host", "0.0.0.0", "--port", "8000"]
