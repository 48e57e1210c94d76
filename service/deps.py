"""The app's shared services and the FastAPI dependency that hands them to routes.

One `Services` object per app (`app.state.services`), built by `create_app`: settings, database,
file store, model registry, job manager, metrics, the admission of solves, the API key ring, the link to a Dask cluster (for
builds) and the fit sessions. Routes take it as a dependency,

    @router.post("/{model_id}/project", dependencies=[Depends(require(Scope.fit))])
    def project(model_id: str, services: Services = Depends(get_services)): ...

`get_services` takes an `HTTPConnection`, so it works in WebSocket routes too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from starlette.requests import HTTPConnection

from .admission import SolveAdmission
from .builds import ClusterLink
from .db import Database
from .fit_streams import OpenStreams
from .fitting_sessions import FitSessions
from .jobs import JobManager
from .metrics import Metrics
from .playback import PlaybackPlans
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
    solves: SolveAdmission = field(init=False)  # the bounded queue of projections and edits
    streams: OpenStreams = field(default_factory=OpenStreams)  # drained at shutdown
    playback_plans: PlaybackPlans = field(default_factory=PlaybackPlans)  # replays of sessions
    ready: bool = False
    grpc_port: int | None = None  # the port gRPC listens on (None: off or not started)
    quarantined: list = field(default_factory=list)  # catalog.quarantined_models, set at start

    def __post_init__(self):
        self.fit_sessions = FitSessions(self)
        self.solves = SolveAdmission(
            self.settings.max_running_solves,
            self.settings.waiting_solves,
            hold_seconds=self.settings.test_solve_delay_seconds,  # test only
        )


def get_services(conn: HTTPConnection) -> Services:
    return conn.app.state.services
