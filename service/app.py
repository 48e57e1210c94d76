"""The FastAPI application: `create_app(settings)`.

Start-up (the lifespan, run before the first request is served; the demo build is only queued,
so the server answers at once):
  1. the data directory (locked for this process: one server per directory) and store
     (leftover temporary files removed), the database tables;
  2. the model registry filled from the store and the models table (`catalog.load_models`);
  3. the job kinds' runners (`builds.register`, `recordings.register`), then job recovery
     (`JobManager.recover`) and the job workers;
  4. the demo build queued if due (`builds.ensure_demo`).
Shutdown stops the workers (running jobs are re-queued for the next start).
gRPC (`service/grpc_api/`, on `grpc_port` unless `grpc_enabled` is off) is bound before step 1
(health NOT_SERVING), SERVING after step 4, and stopped before the workers.

Routers: `service/routers/<name>.py`, each exposing `router`; health, datasets, jobs, models and
viewer (the static web page at /viewer/) always, projection and fits when their modules exist. Run it with `shellpga serve`, or
`uvicorn --factory shellpga.service.app:create_app` (settings from SHELLPGA_* then).
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from shellpga.core import enable_compilation_cache
from starlette.concurrency import run_in_threadpool

from . import builds, errors, log_redaction, openapi_links, recordings, security
from .builds import ClusterLink, ensure_demo
from .catalog import load_models
from .db import Database
from .deps import Services
from .jobs import JobManager
from .limits import BodyLimitMiddleware
from .metrics import Metrics, RequestMetricsMiddleware
from .registry import ModelRegistry
from .security import KeyRing, check_bind
from .settings import Settings
from .store import Store

log = logging.getLogger("shellpga.service")

#: Routers always present, in the order of the OpenAPI document.
ROUTERS = ("health", "datasets", "jobs", "models", "viewer")
#: Routers included when their module exists (they build on the models).
OPTIONAL_ROUTERS = ("projection", "fits")

DESCRIPTION = """\
Statistical shape models of triangle meshes: Principal Geodesic Analysis in the space of discrete
shells. Upload training meshes as a dataset, build a model as a background job, fetch its mean and
principal geodesics as meshes, download or upload the model file.

Errors are JSON `{"detail", "code"}` with a message naming the problem. With API keys configured,
send `Authorization: Bearer <key>`; scopes: read, fit, admin (admin includes fit includes read).
"""


def _router_modules() -> list:
    modules = []
    for name in ROUTERS + OPTIONAL_ROUTERS:
        qualified = f"{__package__}.routers.{name}"
        if name in OPTIONAL_ROUTERS and importlib.util.find_spec(qualified) is None:
            continue
        modules.append(importlib.import_module(qualified))
    return modules


def _configure_logging(level: str) -> None:
    logger = logging.getLogger("shellpga")
    if not logger.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(levelname)s:     %(name)s: %(message)s"))
        logger.addHandler(handler)
        logger.propagate = False
    logger.setLevel(level.upper())


def _startup(services: Services) -> None:
    settings = services.settings
    Path(settings.data_dir).mkdir(parents=True, exist_ok=True)
    services.store.lock()
    services.store.init()
    services.db.create_all()
    load_models(services)
    services.fit_sessions.drop_lost_refits()
    builds.register(services)
    recordings.register(services)
    services.jobs.recover()
    services.jobs.start()
    ensure_demo(services)
    services.ready = True
    log.info(
        "shellpga service ready: data in %s, %d model(s), auth %s",
        settings.data_dir,
        len(services.registry),
        "on" if services.keys.enabled else "off (loopback clients only)",
    )


def _start_grpc(services: Services):
    """The gRPC server (service/grpc_api), bound and serving NOT_SERVING until start-up is
    done; None when turned off (`grpc_enabled`). A port in use fails the start."""
    if not services.settings.grpc_enabled:
        return None
    from .grpc_api import GrpcServer

    server = GrpcServer(services)
    services.grpc_port = server.start()
    return server


def _shutdown(services: Services) -> None:
    services.ready = False
    services.jobs.shutdown(services.settings.shutdown_grace_seconds)
    services.fit_sessions.close()  # exact fits of provisional frames not started are dropped
    services.cluster.close()  # the Dask client (and a local:N cluster's processes)
    services.db.dispose()
    services.store.unlock()


def _document_as_served(app: FastAPI, settings: Settings) -> None:
    """The app's OpenAPI document as this server answers: its 422s described as the `Problem`
    bodies sent, the links from the responses that supply ids to the routes that take them
    (`openapi_links.py`), and without API keys (loopback only) no bearer requirement."""
    generate = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            document = openapi_links.add_links(errors.problem_validation_responses(generate()))
            if not settings.auth_enabled:
                security.drop_security_requirements(document)
            app.openapi_schema = document
        return app.openapi_schema

    app.openapi = openapi


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app for `settings` (default: from the environment). Raises InsecureConfiguration for
    a non-loopback host without API keys."""
    settings = settings if settings is not None else Settings()
    check_bind(settings)
    enable_compilation_cache(settings.jax_cache)
    _configure_logging(settings.log_level)
    metrics = Metrics()
    db = Database(settings.db_url, busy_seconds=settings.db_busy_seconds)
    services = Services(
        settings=settings,
        db=db,
        store=Store(Path(settings.data_dir)),
        registry=ModelRegistry(),
        jobs=JobManager(
            db,
            metrics,
            workers=settings.max_build_jobs,
            resume=settings.resume_jobs,
            max_attempts=settings.max_job_attempts,
        ),
        metrics=metrics,
        keys=KeyRing(settings.api_keys),
        cluster=ClusterLink(settings.dask_address),
    )
    modules = _router_modules()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        grpc_server = await run_in_threadpool(_start_grpc, services)
        try:
            await run_in_threadpool(_startup, services)
        except BaseException:
            if grpc_server is not None:
                await run_in_threadpool(grpc_server.stop, 0)
            raise
        if grpc_server is not None:
            grpc_server.set_serving()
        try:
            yield
        finally:
            services.streams.draining = True  # gRPC's FitStream fits no new frame from here
            if grpc_server is not None:
                grace = settings.shutdown_grace_seconds
                await run_in_threadpool(grpc_server.stop, grace)
            await run_in_threadpool(_shutdown, services)

    from .routers.health import VERSION

    app = FastAPI(
        title="shellpga",
        version=VERSION,
        description=DESCRIPTION,
        lifespan=lifespan,
    )
    app.state.services = services
    errors.install(app)
    log_redaction.install()
    for module in modules:
        app.include_router(module.router)
    _document_as_served(app, settings)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_upload_bytes)
    app.add_middleware(RequestMetricsMiddleware, metrics=metrics)
    return app
