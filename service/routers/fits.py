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
  on its markers), `DELETE /v1/fits/{id}`.

Every frame is stored as it is computed (`fitting_sessions.py`); fitting runs in worker threads,
one frame of a session at a time, in order. The WebSocket keeps reading (and answering keepalive
pings) while frames are fitted, whatever the client's window (`fit_streams.py`).
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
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
from fastapi.responses import JSONResponse
from shellpga.api.schemas import (
    FitSessionCreate,
    FitSessionInfo,
    FitSessionList,
    FramesRequest,
    FramesResult,
    JobAccepted,
    MeshFormat,
    Scope,
    SequenceOut,
)
from shellpga.core import load_marker_frames, save_sequence, write_atomically
from shellpga.core.errors import MarkerError, MarkerFileError, ShellPGAError
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from ..db import FitSessionRow
from ..deps import Services, get_services
from ..errors import InvalidInput, NotFound, ServiceError, problem_responses
from ..fit_streams import error_reply, serve_stream
from ..fitting_sessions import rows_array, session_info, sessions_of
from ..ids import DIGEST_REGEX, NAME_REGEX, SessionId, check_id, pattern
from ..jobs import JobContext
from ..meshes import MESH_CONTENT, mesh_response, negotiate, safe_name
from ..operations import frame_vertices, level_faces, open_session
from ..security import require, require_websocket
from ..store import new_id, spool_upload

log = logging.getLogger("shellpga.service.fits")

router = APIRouter(prefix="/v1/fits", tags=["fits"])

JOB_KIND = "fit_file"
SEQUENCE_MEDIA_TYPE = "application/vnd.shellpga.sequence+npz"
RECORDING_SUFFIXES = (".c3d", ".csv", ".npy")


def _recordings_dir(services: Services) -> Path:
    d = Path(services.settings.data_dir) / "recordings"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _fit_file_runner(services: Services):
    def run(ctx: JobContext) -> dict:
        p = ctx.params
        sid, rid, suffix = p["session_id"], p["recording"], p["suffix"]
        check_id(sid, "fit session")
        check_id(rid, "recording")
        if suffix not in RECORDING_SUFFIXES:
            raise MarkerFileError(f"unknown recording suffix {suffix!r}")
        path = _recordings_dir(services) / f"{rid}{suffix}"
        try:
            sessions = sessions_of(services)
            frames = _load_recording(services, sid, path, p.get("units", "m"))
            total = len(frames)
            ctx.progress("fitting", 0.0)
            first = []

            def on_frame(i, result):
                if not first:
                    first.append(result["frame"])
                ctx.progress("fitting", (i + 1) / total)

            sessions.fit(
                sid, list(frames), "job", allow_missing=True, check_first=False, on_frame=on_frame
            )
            start = first[0] if first else None
            return {
                "session_id": sid,
                "frames": total,
                "first_frame": start,
                "last_frame": None if start is None else start + total - 1,
            }
        finally:
            path.unlink(missing_ok=True)

    return run


def setup(services: Services) -> None:
    sessions_of(services)
    # not resumable: frames fitted before a restart are stored; fitting the file again from its
    # start would append them twice
    services.jobs.register(JOB_KIND, _fit_file_runner(services), resumable=False)


def _info(row: FitSessionRow) -> FitSessionInfo:
    return FitSessionInfo(**session_info(row))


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
    info = _info(row)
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
    return FitSessionList(sessions=[_info(r) for r in rows])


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
    return _info(sessions_of(services).row(session_id))


@router.delete(
    "/{session_id}",
    status_code=204,
    response_class=Response,
    dependencies=[Depends(require(Scope.fit))],
    responses=problem_responses(401, 403, 404, 422),
    summary="Delete a fit session and its frames",
)
def delete_session(session_id: SessionId, services: Services = Depends(get_services)) -> Response:
    sessions_of(services).delete(session_id)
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
    sessions = sessions_of(services)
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
    sessions = sessions_of(services)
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


def _load_recording(services: Services, session_id: str, path: Path, units: str) -> np.ndarray:
    """The frames of a recording (F, L, 3), matched to the session's layout: by name when the
    layout has names (and the file labels), else the file's markers in order (L of them)."""
    row = sessions_of(services).row(session_id)
    names = (row.layout or {}).get("names")
    L = session_info(row)["markers"]
    try:
        rec = load_marker_frames(path, names=names, units=units)
    except MarkerFileError as exc:
        raise MarkerFileError(str(exc).replace(str(path), path.name)) from None
    frames = np.asarray(rec.positions)
    if frames.shape[1] != L:
        raise MarkerFileError(
            f"the recording has {frames.shape[1]} markers per frame; the session's layout has {L}"
            + ("" if names else " (give the layout 'names' to pick markers by label)")
        )
    return frames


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
    sessions = sessions_of(services)
    sessions.row(session_id)
    name = safe_name(file.filename, "recording")
    suffix = Path(name).suffix.lower()
    if suffix not in RECORDING_SUFFIXES:
        raise MarkerFileError(
            f"{name}: unknown recording format; send a {', '.join(RECORDING_SUFFIXES)} file"
        )
    rid = new_id()
    tmp = Path(tempfile.mkdtemp(dir=services.store.tmp_dir))
    try:
        probe = tmp / f"{Path(name).stem[:60] or 'recording'}{suffix}"
        spool_upload(file.file, probe)
        frames = _load_recording(services, session_id, probe, units)
        limit = services.settings.max_batch_frames
        if frames.shape[0] > limit:
            raise InvalidInput(f"{name}: {frames.shape[0]} frames; the limit is {limit}")
        target = _recordings_dir(services) / f"{rid}{suffix}"
        write_atomically(target, lambda f: f.write(probe.read_bytes()))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    params = {
        "session_id": session_id,
        "recording": rid,
        "suffix": suffix,
        "file": name,
        "units": units,
        "frames": int(frames.shape[0]),
    }
    info = services.jobs.submit(JOB_KIND, params)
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
    row, seq = sessions_of(services).sequence(session_id)
    if format == "npz":
        with tempfile.TemporaryDirectory(dir=services.store.tmp_dir) as d:
            path = Path(d) / "sequence.npz"
            save_sequence(seq, path)
            data = path.read_bytes()
        return Response(
            data,
            media_type=SEQUENCE_MEDIA_TYPE,
            headers={"Content-Disposition": f'attachment; filename="fit-{session_id}.npz"'},
        )
    frames = [
        {key: v for key, v in seq.frame(k).to_json().items() if key != "seconds"}
        for k in range(seq.frames)
    ]
    info = session_info(row)
    return SequenceOut(
        session_id=row.id,
        model_id=row.model_id,
        J=seq.J or _model_J(services, row.model_id),
        gamma=row.gamma,
        level=row.level,
        layout=info["layout"],
        frames=frames,
    )


def _model_J(services: Services, model_id: str) -> int:
    try:
        return int(services.registry.entry(model_id).space.J)
    except NotFound:
        return 0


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
    sessions = sessions_of(services)
    row = sessions.row(session_id)
    if k < 0:
        raise NotFound(f"fit session {session_id} has no frame {k}")
    frame = sessions.frame(session_id, k)
    try:
        entry = services.registry.entry(row.model_id)
    except NotFound:
        raise NotFound(f"the session's model {row.model_id} is not loaded (deleted?)") from None
    placed = frame_vertices(entry, frame.alpha, frame.rho, frame.rigid, level)
    return mesh_response(placed, level_faces(entry, level), fmt, f"fit-{session_id[:8]}-frame{k}")
