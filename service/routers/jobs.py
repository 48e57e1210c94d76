"""Jobs: state, progress, cancellation, and a Server-Sent Events stream of progress."""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, Depends, Query
from fastapi.responses import JSONResponse, StreamingResponse
from shellpga.api.schemas import TERMINAL_STATES, JobInfo, JobList, JobState, Scope
from starlette.concurrency import run_in_threadpool

from ..deps import Services, get_services
from ..errors import problem_responses
from ..ids import JobId, check_id
from ..security import require

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

#: Seconds between keep-alive comments on a quiet event stream.
KEEPALIVE_SECONDS = 15.0


@router.get(
    "",
    response_model=JobList,
    dependencies=[Depends(require(Scope.read))],
    responses=problem_responses(401, 403, 422),
    summary="List jobs, newest first",
)
def list_jobs(
    state: JobState | None = None,
    kind: Annotated[str | None, Query(max_length=32)] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    services: Services = Depends(get_services),
) -> JobList:
    infos = services.jobs.list(state=state.value if state else None, kind=kind, limit=limit)
    return JobList(jobs=[JobInfo(**i) for i in infos])


@router.get(
    "/{job_id}",
    response_model=JobInfo,
    dependencies=[Depends(require(Scope.read))],
    responses=problem_responses(401, 403, 404, 422),
    summary="A job's state, stage and progress",
)
def get_job(job_id: JobId, services: Services = Depends(get_services)) -> JobInfo:
    check_id(job_id, "job")
    return JobInfo(**services.jobs.get(job_id))


@router.delete(
    "/{job_id}",
    response_model=JobInfo,
    dependencies=[Depends(require(Scope.admin))],
    responses={
        202: {
            "model": JobInfo,
            "description": "Cancel requested: the job stops at its next progress report",
        },
        **problem_responses(401, 403, 404, 409, 422),
    },
    summary="Cancel a job",
    description="A queued job is cancelled at once (200); a running one is asked to stop (202, "
    "`cancel_requested` true) and becomes `cancelled` at its next progress report. 409 for a "
    "job that has already ended.",
)
def cancel_job(job_id: JobId, services: Services = Depends(get_services)):
    check_id(job_id, "job")
    info, done = services.jobs.cancel(job_id)
    body = JobInfo(**info)
    return JSONResponse(body.model_dump(mode="json"), status_code=200 if done else 202)


def _event(kind: str, seq: int, info: dict) -> str:
    return f"id: {seq}\nevent: {kind}\ndata: {JobInfo(**info).model_dump_json()}\n\n"


@router.get(
    "/{job_id}/events",
    dependencies=[Depends(require(Scope.read))],
    response_class=StreamingResponse,
    responses={
        200: {
            "content": {"text/event-stream": {}},
            "description": "Server-Sent Events: `progress` events (data: the job as JSON) on "
            "every change, then one `end` event with the final job; the stream then closes.",
        },
        **problem_responses(401, 403, 404, 422),
    },
    summary="Stream a job's progress (Server-Sent Events)",
)
async def job_events(job_id: JobId, services: Services = Depends(get_services)):
    check_id(job_id, "job")
    jobs = services.jobs
    await run_in_threadpool(jobs.get, job_id)  # 404 before the stream starts
    loop = asyncio.get_running_loop()
    changes: asyncio.Queue[dict] = asyncio.Queue()

    def on_change(info: dict) -> None:  # from a worker thread
        loop.call_soon_threadsafe(changes.put_nowait, info)

    unsubscribe = jobs.subscribe(job_id, on_change)

    async def stream():
        try:
            seq = 0
            info = await run_in_threadpool(jobs.get, job_id)  # after subscribing: nothing missed
            while info["state"] not in TERMINAL_STATES:
                seq += 1
                yield _event("progress", seq, info)
                try:
                    info = await asyncio.wait_for(changes.get(), KEEPALIVE_SECONDS)
                except TimeoutError:
                    yield ": keep-alive\n\n"
                    info = await run_in_threadpool(jobs.get, job_id)
                    continue
                while not changes.empty():  # a burst of reports: send the latest
                    info = changes.get_nowait()
            seq += 1
            yield _event("end", seq, info)
        finally:
            unsubscribe()

    return StreamingResponse(
        stream(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
