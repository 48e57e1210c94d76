"""Liveness, readiness and Prometheus metrics (open: probes and scrapers carry no API key).

`/readyz` answers 503 (code not_ready) until start-up is done (store, database, models loaded,
jobs recovered) and while the database is unreachable; then 200, with `status` "ready" when
nothing is pending, or "degraded" with the reasons in `degraded` (the demo model still being
built, or its build failed; model files quarantined at start, listed in `quarantined`): every route answers, so a load balancer may send traffic on the 200,
and a person or script that needs the demo model waits for "ready" (or asks `?strict=true`, which
answers 503 while degraded).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query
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


#: What each `Readiness.degraded` code means, in words (the 503 detail of `?strict=true`).
DEGRADED_DETAIL = {
    "demo_building": "the demo model is being built",
    "demo_failed": "the demo model's build failed",
    "models_quarantined": "model files in the store could not be loaded and were moved aside",
}


def degraded_reasons(demo: dict, quarantined: list) -> list[str]:
    """The `Readiness.degraded` codes of a `demo_status` and the quarantined model files."""
    reasons = {"building": ["demo_building"], "failed": ["demo_failed"]}.get(demo["state"], [])
    return reasons + (["models_quarantined"] if quarantined else [])


@router.get(
    "/readyz",
    response_model=Readiness,
    responses=problem_responses(503),
    summary="Readiness: 503 while starting; 200 with status ready, or degraded (reasons listed)",
    description="503 (code not_ready) until start-up is done and while the database is "
    "unreachable. 200 once every route answers: `status` is `ready` when nothing is pending, "
    "`degraded` while something configured is missing (`degraded`: `demo_building`, "
    "`demo_failed`, `models_quarantined`). With `strict=true`, degraded answers 503 too (wait for the demo model).",
)
def readyz(
    strict: Annotated[
        bool, Query(description="503 unless status is ready (degraded counts as not ready)")
    ] = False,
    services: Services = Depends(get_services),
):
    if not services.ready:
        return JSONResponse(
            {"detail": "starting: loading models and recovering jobs", "code": "not_ready"}, 503
        )
    if not services.db.ping():
        return JSONResponse({"detail": "the database is unreachable", "code": "not_ready"}, 503)
    jobs: dict[str, int] = {}
    for (_, state), n in services.jobs.counts().items():
        jobs[state] = jobs.get(state, 0) + n
    demo = demo_status(services)
    degraded = degraded_reasons(demo, services.quarantined)
    if strict and degraded:
        reasons = "; ".join(DEGRADED_DETAIL[d] for d in degraded)
        return JSONResponse({"detail": f"degraded: {reasons}", "code": "not_ready"}, 503)
    return Readiness(
        status="degraded" if degraded else "ready",
        degraded=degraded,
        version=VERSION,
        models=len(services.registry),
        jobs=jobs,
        demo=demo,
        auth=services.keys.enabled,
        quarantined=services.quarantined,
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
