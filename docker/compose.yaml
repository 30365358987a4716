# A den3d fleet: PostgreSQL, two API replicas and one learning worker.
#
#   DEN3D_API_KEYS='read:<key>,teach:<key>,admin:<key>' docker compose -f docker/compose.yaml up
#
# Replica 1 answers on 127.0.0.1:8001, replica 2 on 127.0.0.1:8002 (put a load balancer in
# front). Both follow the active model version within DEN3D_VERSION_POLL_S; workers claim jobs
# exactly once and learn one version at a time, so more workers can be added with --scale.
# The commands and settings below are the ones tests/faults/ starts as real processes against a
# local PostgreSQL; tests/docker/test_compose.py keeps them in step.
name: den3d

x-den3d-env: &den3d-env
  DEN3D_DATABASE_URL: postgresql+psycopg://den3d:${POSTGRES_PASSWORD:-den3d}@postgres:5432/den3d
  DEN3D_API_KEYS: ${DEN3D_API_KEYS:?set DEN3D_API_KEYS to read:K1,teach:K2,admin:K3}
  DEN3D_LOG_LEVEL: info

# Every den3d service builds the same image (the layer cache makes the 2nd and 3rd free).
x-den3d-build: &den3d-build
  context: ..
  dockerfile: docker/Dockerfile

x-den3d-api: &den3d-api
  image: den3d:latest
  build: *den3d-build
  command: ["den3d", "serve", "--host", "0.0.0.0", "--port", "8000"]
  environment:
    <<: *den3d-env
    DEN3D_START_WORKER: "false"
  depends_on:
    postgres:
      condition: service_healthy
  # uvicorn finishes in-flight requests within 10 s of SIGTERM.
  stop_grace_period: 20s
  # den3d serve raises its open-files soft limit to this hard limit at start, so
  # DEN3D_MAX_CONNECTIONS (1024 by default), not the descriptor table, bounds connections.
  ulimits:
    nofile:
      soft: 4096
      hard: 4096
  restart: unless-stopped

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: den3d
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-den3d}
      POSTGRES_DB: den3d
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "den3d", "-d", "den3d"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api-1:
    <<: *den3d-api
    ports:
      - "127.0.0.1:8001:8000"

  api-2:
    <<: *den3d-api
    ports:
      - "127.0.0.1:8002:8000"

  worker:
    image: den3d:latest
    build: *den3d-build
    command: ["den3d", "worker"]
    environment:
      <<: *den3d-env
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      disable: true  # no HTTP; a dead worker's job is re-claimed after DEN3D_JOB_LEASE_S
    # On SIGTERM the worker finishes the job it holds before exiting: give it time to.
    stop_grace_period: 120s
    restart: unless-stopped

volumes:
  pgdata:
