# syntax=docker/dockerfile:1
# The shellpga service image: REST on 8000, gRPC on 50051, data on /data, JAX kernels compiled
# once into /cache/jax. Build from the repository root:
#   docker build -f docker/Dockerfile -t shellpga .
# The same image runs the Dask scheduler and workers of docker/compose.yaml (profile dask).

ARG PYTHON_VERSION=3.11
ARG NODE_VERSION=20

# --- viewer: the web page of /viewer, built from viewer/ (npm ci: the pinned lockfile) ---------
FROM node:${NODE_VERSION}-slim AS viewer
WORKDIR /src/viewer
COPY viewer/package.json viewer/package-lock.json ./
RUN npm ci --no-audit --no-fund
COPY viewer/build.mjs ./
COPY viewer/src ./src
RUN npm run build && test -f /src/service/viewer_static/index.html

# --- build: the project and its dependencies into a virtual environment ---------------------
FROM python:${PYTHON_VERSION}-slim AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/shellpga
WORKDIR /src
COPY pyproject.toml README.md ./
COPY core ./core
COPY api ./api
COPY service ./service
COPY cli ./cli
# src/shellpga: the package folder pyproject.toml names, links to the four folders above
COPY src ./src
# the built viewer: package data of shellpga.service (pyproject.toml), so it lands in the venv
COPY --from=viewer /src/service/viewer_static ./service/viewer_static
# the postgres extra: the psycopg driver for SHELLPGA_DATABASE_URL=postgresql+psycopg://...
RUN /opt/shellpga/bin/pip install ".[postgres,dask]" \
    && /opt/shellpga/bin/python -c "import shellpga.service.app, shellpga.core, distributed; from shellpga.service.routers.viewer import viewer_built; assert viewer_built()"

# --- runtime: the environment only, as an unprivileged user ----------------------------------
FROM python:${PYTHON_VERSION}-slim AS runtime
ARG UID=10001
RUN groupadd --system --gid ${UID} shellpga \
    && useradd --system --uid ${UID} --gid shellpga --home-dir /home/shellpga --create-home \
        --shell /usr/sbin/nologin shellpga \
    && mkdir -p /data /cache/jax \
    && chown -R shellpga:shellpga /data /cache
COPY --from=build /opt/shellpga /opt/shellpga
ENV PATH=/opt/shellpga/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    JAX_PLATFORMS=cpu \
    SHELLPGA_DATA_DIR=/data \
    SHELLPGA_JAX_CACHE=/cache/jax \
    SHELLPGA_HOST=0.0.0.0 \
    SHELLPGA_PORT=8000 \
    SHELLPGA_GRPC_PORT=50051
USER shellpga
WORKDIR /home/shellpga
# models, datasets and the SQLite database; the compiled kernel executables
VOLUME ["/data", "/cache/jax"]
EXPOSE 8000 50051
# liveness: GET /healthz on the REST port (SHELLPGA_PORT)
HEALTHCHECK --interval=30s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('SHELLPGA_PORT', '8000') + '/healthz', timeout=4)"]
# binding 0.0.0.0 needs SHELLPGA_API_KEYS (the server refuses a public address without keys)
CMD ["shellpga", "serve"]
