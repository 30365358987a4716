# A den3d fleet: PostgreSQL, two API replicas and one learning worker, on the host network.
#
#   docker/build.sh               # den3d:latest and den3d-postgres:15 (nothing is pulled)
#   DEN3D_API_KEYS='read:<key>,teach:<key>,admin:<key>' docker-compose -f docker/compose.yaml up -d
#   docker-compose -f docker/compose.yaml down -v    # -v: the database's volume too
#
# Every service uses `network_mode: host` and listens on 127.0.0.1 only, each on its own port:
# PostgreSQL on ${POSTGRES_PORT:-55432} (not 5432, so a PostgreSQL of the host's own is left
# alone), replica 1 on ${API_1_PORT:-8001}, replica 2 on ${API_2_PORT:-8002} (put a load
# balancer in front). No bridge network, no published ports: `dockerd --bridge=none` runs it.
# Both replicas follow the active model version within DEN3D_VERSION_POLL_S; workers claim jobs
# exactly once and learn one version at a time. Debian's docker-compose (v1) runs it; so does
# the `docker compose` plugin.
# The commands and settings below are the ones tests/faults/ starts as real processes against a
# local PostgreSQL; tests/docker/test_compose.py keeps them in step, tests/docker/test_fleet.py
# brings the fleet up and teaches and recognizes through it.

x-den3d-env: &den3d-env
  DEN3D_DATABASE_URL: postgresql+psycopg://den3d:${POSTGRES_PASSWORD:-den3d}@127.0.0.1:${POSTGRES_PORT:-55432}/den3d
  DEN3D_API_KEYS: ${DEN3D_API_KEYS:?set DEN3D_API_KEYS to read:K1,teach:K2,admin:K3}
  DEN3D_LOG_LEVEL: info

# Built by docker/build.sh (which assembles the context): compose pulls and builds nothing.
x-den3d: &den3d
  image: ${DEN3D_IMAGE:-den3d:latest}
  network_mode: host
  depends_on:
    postgres:
      condition: service_healthy
  restart: unless-stopped

x-den3d-api: &den3d-api
  <<: *den3d
  # uvicorn finishes in-flight requests within 10 s of SIGTERM.
  stop_grace_period: 20s
  # den3d serve raises its open-files soft limit to this hard limit at start, so
  # DEN3D_MAX_CONNECTIONS (1024 by default), not the descriptor table, bounds connections.
  ulimits:
    nofile:
      soft: 4096
      hard: 4096

services:
  postgres:
    image: ${DEN3D_POSTGRES_IMAGE:-den3d-postgres:15}
    network_mode: host
    environment:
      POSTGRES_USER: den3d
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-den3d}
      POSTGRES_DB: den3d
      PGPORT: ${POSTGRES_PORT:-55432}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-q", "-h", "127.0.0.1", "-U", "den3d", "-d", "den3d"]
      interval: 2s
      timeout: 3s
      retries: 30
    stop_grace_period: 30s
    restart: unless-stopped

  api-1:
    <<: *den3d-api
    # DEN3D_PORT is also the port the image's HEALTHCHECK probes (/readyz).
    command: ["den3d", "serve", "--host", "127.0.0.1", "--port", "${API_1_PORT:-8001}"]
    environment:
      <<: *den3d-env
      DEN3D_START_WORKER: "false"
      DEN3D_PORT: ${API_1_PORT:-8001}

  api-2:
    <<: *den3d-api
    command: ["den3d", "serve", "--host", "127.0.0.1", "--port", "${API_2_PORT:-8002}"]
    environment:
      <<: *den3d-env
      DEN3D_START_WORKER: "false"
      DEN3D_PORT: ${API_2_PORT:-8002}

  worker:
    <<: *den3d
    command: ["den3d", "worker"]
    environment:
      <<: *den3d-env
    healthcheck:
      disable: true  # no HTTP; a dead worker's job is re-claimed after DEN3D_JOB_LEASE_S
    # On SIGTERM the worker finishes the job it holds before exiting: give it time to.
    stop_grace_period: 120s

volumes:
  pgdata:
