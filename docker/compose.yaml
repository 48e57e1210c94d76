# shellpga with Docker Compose (from the repository root, or with -f docker/compose.yaml):
#
#   SHELLPGA_API_KEYS='my-admin-key:admin' docker compose -f docker/compose.yaml up --build
#       the service alone: SQLite and model files on the volume shellpga-data
#   ... --profile postgres up   with SHELLPGA_DATABASE_URL=postgresql+psycopg://shellpga:shellpga@postgres:5432/shellpga
#       the catalog in Postgres (service postgres)
#   ... --profile dask up       with SHELLPGA_DASK_ADDRESS=tcp://dask-scheduler:8786
#       builds run their tasks on a Dask scheduler and workers (the same image)
#
# Both addresses are left empty unless set (the service then uses SQLite / runs in-process), so
# `docker compose up` works without a profile; docker/README.md has the details.

name: shellpga

x-image: &image
  image: ${IMAGE:-shellpga:latest}
  build:
    context: ..
    dockerfile: docker/Dockerfile

services:
  shellpga:
    <<: *image
    restart: unless-stopped
    ports:
      - "${HTTP_PUBLISH:-8000}:8000"
      - "${GRPC_PUBLISH:-50051}:50051"
    environment:
      SHELLPGA_HOST: 0.0.0.0
      SHELLPGA_PORT: "8000"
      SHELLPGA_GRPC_PORT: "50051"
      SHELLPGA_DATA_DIR: /data
      SHELLPGA_JAX_CACHE: /cache/jax
      # the server refuses a non-loopback address without keys: '<key>:admin,<key2>:read'
      SHELLPGA_API_KEYS: ${SHELLPGA_API_KEYS:?set SHELLPGA_API_KEYS, e.g. 'my-admin-key:admin'}
      SHELLPGA_DEMO: ${SHELLPGA_DEMO:-true}
      SHELLPGA_MAX_BUILD_JOBS: ${SHELLPGA_MAX_BUILD_JOBS:-1}
      SHELLPGA_LOG_LEVEL: ${SHELLPGA_LOG_LEVEL:-info}
      # profile postgres: postgresql+psycopg://shellpga:${POSTGRES_PASSWORD:-shellpga}@postgres:5432/shellpga
      SHELLPGA_DATABASE_URL: ${SHELLPGA_DATABASE_URL:-}
      # profile dask: tcp://dask-scheduler:8786
      SHELLPGA_DASK_ADDRESS: ${SHELLPGA_DASK_ADDRESS:-}
    volumes:
      - shellpga-data:/data
      - jax-cache:/cache/jax
    depends_on:
      postgres:
        condition: service_healthy
        required: false
      dask-scheduler:
        condition: service_started
        required: false

  postgres:
    profiles: [postgres]
    image: postgres:16-alpine
    restart: unless-stopped
    environment:
      POSTGRES_USER: shellpga
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-shellpga}
      POSTGRES_DB: shellpga
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U shellpga -d shellpga"]
      interval: 5s
      timeout: 5s
      retries: 20

  dask-scheduler:
    profiles: [dask]
    <<: *image
    restart: unless-stopped
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--dashboard-address", ":8787"]
    environment:
      JAX_PLATFORMS: cpu
    ports:
      - "${DASK_DASHBOARD_PUBLISH:-8787}:8787"
    healthcheck:
      disable: true

  dask-worker:
    profiles: [dask]
    <<: *image
    restart: unless-stopped
    command: ["dask", "worker", "tcp://dask-scheduler:8786", "--nworkers", "1", "--nthreads", "1", "--memory-limit", "0"]
    environment:
      JAX_PLATFORMS: cpu
      SHELLPGA_JAX_CACHE: /cache/jax
    volumes:
      - jax-cache:/cache/jax
    depends_on:
      - dask-scheduler
    deploy:
      replicas: ${DASK_WORKERS:-2}
    healthcheck:
      disable: true

volumes:
  shellpga-data:
  jax-cache:
  postgres-data:
