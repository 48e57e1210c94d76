"""Fit sessions: a model, a marker layout and gamma; frames of markers in, compressed frames out.

- `POST /v1/fits` creates a session (the layout checked against the model's input mesh);
- `WS /v1/fits/{id}/stream`: each client message is one frame, JSON `{"markers": [[x, y, z],
  ...]}` or binary little-endian float64 L x 3 (float32 when the message has L*3*4 bytes); each
  frame gets one reply, `{"frame", "alpha", "rho", "marker_rms", ...}`, or `{"error", "code"}`
  for a frame that cannot be fitted (the stream stays open);
- `POST /v1/fits/{id}/frames`: a batch, fitted in order (checked as a whole before any is fitted);
- `POST /v1/fits/{id}/recording`: a recorded file (.c3d, .csv, .npy) fitted as a background job
  (kind "fit_file"; progress on the job; gaps in the recording are left out of their frame);
- `GET /v1/fits/{id}`, `GET /v1/fits/{id}/sequence` (JSON, or `?format=npz`: core's
  `save_sequence` file), `GET /v1/fits/{id}/frames/{k}/mesh` (the frame reconstructed and placed
  on its markers), `GET /v1/fits/{id}/frames?start=&stop=&level=&tolerance=&dtype=` (a range of
  frames as one binary stream, keyframes exact and the frames between interpolated, each saying
  so and its estimated error: `service/playback.py`), `DELETE /v1/fits/{id}`.

Every frame is stored as it is computed (`fitting_sessions.py`); fitting runs in worker threads,
one frame of a session at a time, in order. The WebSocket keeps reading (and answering keepalive
pings) while frames are fitted, whatever the client's window (`fit_streams.py`).
"""

from __future__ import annotations

import logging
from typing import Annotated, Literal

from fastapi import (
    APIRouter,
    Depends,
    File,
    Form,
    Header,
    Query,
    Response,
    UploadFile,
    WebSocket,
)
from fastapi.responses import JSONResponse, StreamingResponse
from shellpga.api.schemas import (
    FitSessionCreate,
    FitSessionInfo,
    FitSessionList,
    FramesRequest,
    FramesResult,
    JobAccepted,
    MarkerFrames,
    MarkerRange,
    MeshFormat,
    PlaybackQuery,
    Scope,
    SequenceOut,
)
from shellpga.core.errors import MarkerError, ShellPGAError
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from .. import recordings
from ..db import FitSessionRow
from ..deps import Services, get_services
from ..errors import InvalidInput, ServiceError, problem_responses
from ..fit_streams import error_reply, serve_stream
from ..ids import DIGEST_REGEX, NAME_REGEX, SessionId, pattern
from ..meshes import MESH_CONTENT, mesh_response, negotiate, rows_array, safe_name
from ..operations import (
    frame_mesh,
    marker_frames,
    open_session,
    play_frames,
    sequence_file,
    sequence_out,
)
from ..playback import FRAMES_MEDIA_TYPE, header_bytes
from ..security import require, require_websocket

log = logging.getLogger("shellpga.service.fits")

router = APIRouter(prefix="/v1/fits", tags=["fits"])

SEQUENCE_MEDIA_TYPE = "application/vnd.shellpga.sequence+npz"


def _info(services: Services, row: FitSessionRow) -> FitSessionInfo:
    return FitSessionInfo(**services.fit_sessions.info(row))


# --- sessions ------------------------------------------------------------------------------------


@router.post(
    "",
    status_code=201,
    response_model=FitSessionInfo,
    dependencies=[Depends(require(Scope.fit))],
    responses=problem_responses(401, 403, 404, 409, 413, 422),
    summary="Create a fit session (model, marker layout, gamma)",
    description="The layout (`vertex_ids`, or `face_ids` with `barycentric`) is checked against "
    "the model's input mesh: ids in range, no two markers at one point, at least 3 markers not "
    "on one line. Stream frames to `stream` (WebSocket) or post them to `/frames`.",
)
def create_session(body: FitSessionCreate, services: Services = Depends(get_services)):
    row = open_session(services, body)
    info = _info(services, row)
    return JSONResponse(
        info.model_dump(mode="json"), status_code=201, headers={"Location": f"/v1/fits/{row.id}"}
    )


@router.get(
    "",
    response_model=FitSessionList,
    dependencies=[Depends(require(Scope.read))],
    responses=problem_responses(401, 403, 404, 409, 422),
    summary="List fit sessions",
    description="Oldest first; `model_id` (a model's id or unique name) keeps that model's.",
)
def list_sessions(
    model_id: Annotated[
        str | None,
        Query(
            max_length=128,
            description="a model id or unique name",
            json_schema_extra={"pattern": pattern(f"{DIGEST_REGEX}|{NAME_REGEX}")},
        ),
    ] = None,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
    services: Services = Depends(get_services),
) -> FitSessionList:
    query = select(FitSessionRow).order_by(FitSessionRow.created).limit(limit)
    if model_id is not None:
        query = query.where(FitSessionRow.model_id == services.registry.resolve(model_id))
    with services.db.session() as s:
        rows = s.scalars(query).all()
    return FitSessionList(sessions=[_info(services, r) for r in rows])


@router.get(
    "/{session_id}",
    response_model=FitSessionInfo,
    dependencies=[Depends(require(Scope.read))],
    responses=problem_responses(401, 403, 404, 422),
    summary="A fit session: model, layout, gamma, frame count",
)
def get_session(
    session_id: SessionId, services: Services = Depends(get_services)
) -> FitSessionInfo:
    return _info(services, services.fit_sessions.row(session_id))


@router.delete(
    "/{session_id}",
    status_code=204,
    response_class=Response,
    dependencies=[Depends(require(Scope.fit))],
    responses=problem_responses(401, 403, 404, 422),
    summary="Delete a fit session and its frames",
)
def delete_session(session_id: SessionId, services: Services = Depends(get_services)) -> Response:
    services.fit_sessions.delete(session_id)
    return Response(status_code=204)


# --- frames --------------------------------------------------------------------------------------


@router.post(
    "/{session_id}/frames",
    response_model=FramesResult,
    dependencies=[Depends(require(Scope.fit))],
    responses=problem_responses(401, 403, 404, 413, 422),
    summary="Fit a batch of frames, in order",
    description="`frames` (F, L, 3). Every frame is checked (marker count, NaN, inf) before "
    "any is fitted; then each is fitted, warm-started from the one before, and stored.",
)
async def post_frames(
    session_id: SessionId, body: FramesRequest, services: Services = Depends(get_services)
) -> FramesResult:
    sessions = services.fit_sessions
    limit = services.settings.max_batch_frames
    if len(body.frames) > limit:
        raise InvalidInput(f"{len(body.frames)} frames in one batch; the limit is {limit}")
    if not body.frames:
        raise InvalidInput("frames is empty: send at least one (L, 3) frame")
    L = await run_in_threadpool(sessions.markers, session_id)
    for i, f in enumerate(body.frames):
        if len(f) != L:
            raise MarkerError(f"frame {i}: a frame must hold {L} markers, got {len(f)}")
    frames = rows_array(body.frames, "frames", depth=3)
    results = await run_in_threadpool(sessions.fit, session_id, list(frames), "rest")
    return FramesResult(session_id=session_id, frames=results)


@router.websocket("/{session_id}/stream")
async def stream(
    websocket: WebSocket,
    session_id: str,
    _principal=Depends(require_websocket(Scope.fit)),
):
    """Each message one frame; each reply one fitted frame (see the module docstring)."""
    services: Services = websocket.app.state.services
    sessions = services.fit_sessions
    await websocket.accept()
    try:
        L = await run_in_threadpool(sessions.markers, session_id)
    except (ServiceError, ShellPGAError) as exc:
        reply = error_reply(exc)
        await websocket.send_json(reply)
        await websocket.close(code=4404 if reply["code"] == "not_found" else 4422)
        return
    metrics = services.metrics
    metrics.fit_sessions_open.inc()
    try:
        await serve_stream(websocket, services, session_id, L)
    finally:
        metrics.fit_sessions_open.dec()


# --- recordings ----------------------------------------------------------------------------------


@router.post(
    "/{session_id}/recording",
    status_code=202,
    response_model=JobAccepted,
    dependencies=[Depends(require(Scope.fit))],
    responses=problem_responses(401, 403, 404, 413, 422, 507),
    summary="Fit a recorded marker file (.c3d, .csv, .npy) as a background job",
    description="The file is read and checked at once (422 naming the problem); its frames are "
    "then fitted by a job (kind fit_file), appended to the session; follow the job's progress. "
    "Missing samples (gaps) are left out of their frame. `units`: those of the model (m, cm, "
    "mm); a C3D file declares its own.",
)
def post_recording(
    session_id: SessionId,
    file: Annotated[UploadFile, File(description="a .c3d, .csv or .npy recording")],
    units: Annotated[Literal["m", "cm", "mm"], Form()] = "m",
    services: Services = Depends(get_services),
) -> JSONResponse:
    name = safe_name(file.filename, "recording")
    info = recordings.accept_recording(services, session_id, file.file, name, units)
    href = f"/v1/jobs/{info['id']}"
    body = JobAccepted(job_id=info["id"], state=info["state"], href=href, events=f"{href}/events")
    return JSONResponse(body.model_dump(mode="json"), status_code=202, headers={"Location": href})


# --- the sequence and its frames -----------------------------------------------------------------


@router.get(
    "/{session_id}/sequence",
    response_model=SequenceOut,
    dependencies=[Depends(require(Scope.read))],
    responses={
        200: {"content": {SEQUENCE_MEDIA_TYPE: {}}, "description": "JSON, or the .npz file"},
        **problem_responses(401, 403, 404, 422, 507),
    },
    summary="The session's compressed sequence (JSON, or ?format=npz)",
)
def get_sequence(
    session_id: SessionId,
    format: Annotated[Literal["json", "npz"], Query()] = "json",
    services: Services = Depends(get_services),
):
    if format == "npz":
        return Response(
            sequence_file(services, session_id),
            media_type=SEQUENCE_MEDIA_TYPE,
            headers={"Content-Disposition": f'attachment; filename="fit-{session_id}.npz"'},
        )
    return sequence_out(services, session_id)


@router.get(
    "/{session_id}/markers",
    response_model=MarkerFrames,
    dependencies=[Depends(require(Scope.read))],
    responses=problem_responses(401, 403, 404, 422),
    summary="The marker frames the session received (start..stop - 1)",
    description="As sent (WebSocket, batches, gRPC, recordings): L rows [x, y, z] per frame, null "
    "for a missing marker, in the markers' frame, where the played frames are placed. At most "
    "max_playback_frames frames per request.",
)
def get_markers(
    session_id: SessionId,
    query: Annotated[MarkerRange, Query()],
    services: Services = Depends(get_services),
) -> MarkerFrames:
    return marker_frames(services, session_id, query)


@router.get(
    "/{session_id}/frames/{k}/mesh",
    response_class=Response,
    dependencies=[Depends(require(Scope.read))],
    responses={200: MESH_CONTENT, **problem_responses(401, 403, 404, 406, 422)},
    summary="Frame k as a mesh, placed on its markers",
    description="The reconstruction of the frame's (alpha, rho) moved by its rigid motion; "
    "`level` full (default: the input mesh), coarse or fine.",
)
def get_frame_mesh(
    session_id: SessionId,
    k: int,
    level: Annotated[Literal["coarse", "full", "fine"], Query()] = "full",
    format: Annotated[MeshFormat | None, Query(description="default: by Accept, else ply")] = None,
    accept: Annotated[str | None, Header()] = None,
    services: Services = Depends(get_services),
) -> Response:
    fmt = negotiate(format, accept)
    placed, faces = frame_mesh(services, session_id, k, level)
    return mesh_response(placed, faces, fmt, f"fit-{session_id[:8]}-frame{k}")


@router.get(
    "/{session_id}/frames",
    response_class=StreamingResponse,
    dependencies=[Depends(require(Scope.read))],
    responses={
        200: {"content": {FRAMES_MEDIA_TYPE: {}}, "description": "the frames' binary stream"},
        **problem_responses(401, 403, 404, 422),
    },
    summary="Frames start..stop - 1 as one binary stream of vertices (playback)",
    description="A uint32 header length, a JSON header, then one fixed-size record per frame "
    "(int32 frame, uint8 exact, 3 pad bytes, float64 estimated error as a fraction of the "
    "bounding-box diagonal, V x 3 vertices), sent as the frames are decoded. Keyframes are solved "
    "exactly; the frames between are Hermite-interpolated to `tolerance` (0: every frame exact). "
    "Faces: the model's mesh at the same level.",
)
def get_frames(
    session_id: SessionId,
    query: Annotated[PlaybackQuery, Query()],
    services: Services = Depends(get_services),
) -> StreamingResponse:
    header, records = play_frames(services, session_id, query)
    head = header_bytes(header)

    def body():
        yield head
        yield from records

    return StreamingResponse(
        body(),
        media_type=FRAMES_MEDIA_TYPE,
        headers={
            "X-Shellpga-Frames": str(header["frames"]),
            "X-Shellpga-Vertices": str(header["vertices"]),
            "X-Shellpga-Dtype": header["dtype"],
        },
    )
