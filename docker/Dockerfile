# den3d: one image for API replicas and learning workers (docker/compose.yaml runs both).
#
#   docker build -f docker/Dockerfile -t den3d .        # from the repository root
#
# CPU-only: the backbone runs on CPU and the wheels stay small. tests/docker/ checks what can
# be checked without a Docker engine (see docs/operations.md, "Docker").
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app

# torch first and pinned, as the Makefile does: an unpinned torch drags in CUDA wheels. Pass
# --build-arg TORCH_INDEX_URL=<a CPU-only wheel index> to be sure of a CPU build.
ARG TORCH_INDEX_URL=""
RUN pip install ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} torch==2.13.0

# The light client (den3d-client) before the project, which depends on it and is not on PyPI.
COPY clients/python/ clients/python/
RUN pip install ./clients/python

# Dependencies before the code, so a code change does not reinstall them.
# The runtime only: tooling/ (den3d bench|loadtest|evaluate) and its extras stay out.
COPY pyproject.toml README.md ./
COPY models/ models/
COPY storage/ storage/
COPY service/ service/
# otel: tracing stays off unless DEN3D_OTEL_ENABLED=true, but the image can turn it on.
RUN pip install '.[otel]'

# Never run as root; var/ is the SQLite location of a single-container (lab) run.
RUN useradd --system --uid 10001 --user-group --home-dir /app --shell /usr/sbin/nologin den3d \
    && mkdir -p /app/var && chown den3d:den3d /app/var
USER 10001:10001

# Listening off loopback requires DEN3D_API_KEYS (the service refuses to start without keys).
ENV DEN3D_HOST=0.0.0.0 \
    DEN3D_PORT=8000 \
    DEN3D_DATABASE_URL=sqlite:////app/var/den3d.db
EXPOSE 8000

# Ready = database reachable, backbone built, an active head loaded (503 until the first model
# is learned, i.e. until two categories are taught). Workers override this (no HTTP).
HEALTHCHECK --interval=10s --timeout=3s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request as u; sys.exit(u.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status != 200)"]

# Exec form: `den3d serve` is PID 1 and gets SIGTERM itself (graceful shutdown).
CMD ["den3d", "serve", "--host", "0.0.0.0", "--port", "8000"]
