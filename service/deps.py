"""The app's shared services and the FastAPI dependencies that hand them to routes.

One `Services` object per app (`app.state.services`), built by `create_app`: settings, database,
file store, model registry, job manager, metrics, the API key ring, the link to a Dask cluster (for
builds) and the fit sessions. Routes take what they need
as dependencies, e.g.

    @router.post("/{model_id}/project", dependencies=[Depends(require(Scope.fit))])
    def project(model_id: str, registry: ModelRegistry = Depends(get_registry),
                db: Session = Depends(get_db), metrics: Metrics = Depends(get_metrics)): ...

The getters take an `HTTPConnection`, so they work in WebSocket routes too.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

from fastapi import Depends
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection

from .builds import ClusterLink
from .db import Database
from .fitting_sessions import FitSessions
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
    cluster: ClusterLink  # where build jobs run their tasks (closed at shutdown)
    fit_sessions: FitSessions = field(init=False)
    ready: bool = False
    grpc_port: int | None = None  # the port gRPC listens on (None: off or not started)
    quarantined: list = field(default_factory=list)  # catalog.quarantined_models, set at start

    def __post_init__(self):
        self.fit_sessions = FitSessions(self)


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
