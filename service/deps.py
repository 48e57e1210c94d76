"""The app's shared services and the FastAPI dependencies that hand them to routes.

One `Services` object per app (`app.state.services`), built by `create_app`: settings, database,
file store, model registry, job manager, metrics and the API key ring. Routes take what they need
as dependencies, e.g.

    @router.post("/{model_id}/project", dependencies=[Depends(require(Scope.fit))])
    def project(model_id: str, registry: ModelRegistry = Depends(get_registry),
                db: Session = Depends(get_db), metrics: Metrics = Depends(get_metrics)): ...

The getters take an `HTTPConnection`, so they work in WebSocket routes too.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from fastapi import Depends
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection

from .db import Database
from .jobs import JobManager
from .metrics import Metrics
from .registry import ModelRegistry
from .security import KeyRing
from .settings import Settings
from .store import Store


@dataclass
class Services:
    settings: Settings
    db: Database
    store: Store
    registry: ModelRegistry
    jobs: JobManager
    metrics: Metrics
    keys: KeyRing
    ready: bool = False
    grpc_port: int | None = None  # the port gRPC listens on (None: off or not started)
    cluster: Any = None  # builds.ClusterLink of the build jobs (closed at shutdown)
    quarantined: list = field(default_factory=list)  # catalog.quarantined_models, set at start


def get_services(conn: HTTPConnection) -> Services:
    return conn.app.state.services


def get_settings(services: Services = Depends(get_services)) -> Settings:
    return services.settings


def get_registry(services: Services = Depends(get_services)) -> ModelRegistry:
    return services.registry


def get_store(services: Services = Depends(get_services)) -> Store:
    return services.store


def get_jobs(services: Services = Depends(get_services)) -> JobManager:
    return services.jobs


def get_metrics(services: Services = Depends(get_services)) -> Metrics:
    return services.metrics


def get_db(services: Services = Depends(get_services)) -> Iterator[Session]:
    """A database session for the request (commit what you change; closed afterwards)."""
    with services.db.session() as session:
        yield session
