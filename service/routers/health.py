"""Liveness, readiness and Prometheus metrics (open: probes and scrapers carry no API key)."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse, Response
from shellpga.api.schemas import Health, Readiness

from ..builds import demo_status
from ..deps import Services, get_services
from ..errors import problem_responses

router = APIRouter(tags=["health"])


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("shellpga")
    except PackageNotFoundError:  # pragma: no cover (running from a bare checkout)
        return "0+unknown"


VERSION = _version()


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
def healthz() -> Health:
    return Health(version=VERSION)


@router.get(
    "/readyz",
    response_model=Readiness,
    responses=problem_responses(503),
    summary="Readiness: start-up done, database reachable",
)
def readyz(services: Services = Depends(get_services)):
    if not services.ready:
        return JSONResponse(
            {"detail": "starting: loading models and recovering jobs", "code": "not_ready"}, 503
        )
    if not services.db.ping():
        return JSONResponse({"detail": "the database is unreachable", "code": "not_ready"}, 503)
    jobs: dict[str, int] = {}
    for (_, state), n in services.jobs.counts().items():
        jobs[state] = jobs.get(state, 0) + n
    return Readiness(
        version=VERSION,
        models=len(services.registry),
        jobs=jobs,
        demo=demo_status(services),
        auth=services.keys.enabled,
    )


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text format"}},
    summary="Prometheus metrics",
)
def metrics(services: Services = Depends(get_services)) -> Response:
    body, content_type = services.metrics.render()
    return Response(body, media_type=content_type)
