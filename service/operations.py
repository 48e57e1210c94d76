"""Model operations shared by the REST routes and the gRPC servicer, so both answer alike.

Each takes the app's `Services` and already-decoded input (arrays, validated `api.schemas`
requests) and returns `api.schemas` objects or arrays; decoding the wire format (JSON, multipart,
protobuf) stays with the transport. Errors are the service's and core's exception classes
(`service/errors.py`), which each transport maps to its status codes.

- `dataset_row`: a dataset by id or unique name;
- `model_entry` / `model_row`: a model by id or unique name (a NotFound that says so while the
  demo model is being built); `model_rows`: every model's row, oldest first;
- `check_connectivity`, `project_vertices`: projection of an (M, 3) array;
- `reconstruct_shape`, `frame_vertices`: (alpha, rho) -> vertices (and the level's faces,
  `level_faces`); `variation_shape`: a point on a principal geodesic;
- `edit_shape`: handle-based editing;
- `open_session`: a new fit session from a `FitSessionCreate` (the limits checked);
  `sequence_file`, `sequence_out`, `frame_mesh`: a session's sequence and its frames as meshes;
  `marker_frames`: the marker frames it received;
- `playback`: a range of a session's frames played (checked, then decoded as iterated; gRPC's
  PlayFrames), `play_frames`: the same as the records of REST's binary stream.
Blocking (solves): call them from worker threads. Projections, reconstructions, variations and
edits pass the admission of solves (`admission.py`: 503 overloaded past its queue bound).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from shellpga.api.schemas import (
    EditProjection,
    EditResult,
    FitSessionCreate,
    MarkerFrames,
    MarkerRange,
    PlaybackQuery,
    PlaybackRange,
    ProjectionResult,
    SequenceOut,
)
from shellpga.core import (
    PlayedFrame,
    ProjectionOptions,
    apply_rigid,
    edit,
    principal_geodesic_point,
    project,
    reconstruct,
    save_sequence,
)
from shellpga.core.errors import MarkerError, TopologyMismatchError
from sqlalchemy import select

from . import builds
from .db import DatasetRow, FitSessionRow, ModelRow
from .deps import Services
from .errors import Conflict, InvalidInput, NotFound
from .fitting_sessions import session_info
from .ids import check_name, is_id
from .playback import DTYPES, FRAMES_FORMAT, FRAMES_VERSION, record_bytes, record_size
from .registry import Entry


def model_entry(services: Services, model_id: str) -> Entry:
    """The registry entry of an id or unique name; a NotFound that says so while the demo model
    is still being built."""
    try:
        return services.registry.entry(model_id)
    except NotFound:
        if model_id == builds.DEMO_NAME:
            demo = builds.demo_status(services)
            if demo["state"] == "building":
                raise NotFound(
                    f"the demo model {model_id!r} is still being built: follow "
                    f"/v1/jobs/{demo['job_id']}"
                ) from None
        raise


def model_row(services: Services, model_id: str) -> ModelRow:
    """The models-table row of a loaded model (id or unique name)."""
    digest = model_entry(services, model_id).id
    with services.db.session() as s:
        row = s.get(ModelRow, digest)
    if row is None:
        raise NotFound(f"no model with id {digest}")
    return row


def dataset_row(services: Services, ref: str) -> DatasetRow:
    """The row of a dataset id, or of the name of exactly one dataset (NotFound, Conflict when
    several datasets have that name, InvalidId for anything else)."""
    check_name(ref, "dataset")
    with services.db.session() as s:
        if is_id(ref):
            row = s.get(DatasetRow, ref)
            if row is None:
                raise NotFound(f"no dataset with id {ref}")
            return row
        rows = s.scalars(select(DatasetRow).where(DatasetRow.name == ref)).all()
    if not rows:
        raise NotFound(f"no dataset with id or name {ref!r}")
    if len(rows) > 1:
        raise Conflict(
            f"{len(rows)} datasets are named {ref!r}; use the id (GET /v1/datasets lists them)"
        )
    return rows[0]


def model_rows(services: Services) -> list[ModelRow]:
    """The rows of the models table, oldest first (GET /v1/models, ListModels)."""
    with services.db.session() as s:
        return list(s.scalars(select(ModelRow).order_by(ModelRow.created)))


def check_connectivity(entry: Entry, vertices: np.ndarray, faces, name: str) -> None:
    """`vertices` (and `faces`, when given) are at the model's input resolution and connectivity;
    else a TopologyMismatchError naming `name`."""
    m = entry.model
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise TopologyMismatchError(f"{name} must be an (M, 3) array of vertices")
    if vertices.shape[0] != m.vertices:
        raise TopologyMismatchError(
            f"{name} has {vertices.shape[0]} vertices; the model's input meshes have "
            f"{m.vertices} (project a mesh at the model's input resolution)"
        )
    if faces is not None:
        f = np.asarray(faces, dtype=np.int64)
        if f.shape != m.faces.shape or not np.array_equal(f, m.faces):
            raise TopologyMismatchError(
                f"{name} has another connectivity than the model's meshes ({f.shape[0]} faces "
                f"against {m.faces.shape[0]}, or the same count in another order): the faces "
                "must be those of the model's training meshes"
            )


def project_vertices(
    services: Services,
    entry: Entry,
    vertices: np.ndarray,
    return_mesh: bool,
    metric: str = "energy",
) -> ProjectionResult:
    """The projection of `vertices` (M, 3), already checked by `check_connectivity`, in the
    `metric` of `ProjectionOptions`."""
    with services.solves.admit("the projection"):
        start = time.perf_counter()
        proj = project(entry.space, vertices, ProjectionOptions(metric=metric))
    services.metrics.model_op_seconds.labels("project").observe(time.perf_counter() - start)
    stats = proj.stats
    return ProjectionResult(
        alpha=np.asarray(proj.alpha).tolist(),
        rho=float(proj.rho),
        residual=float(proj.residual),
        mean_residual=float(proj.mean_residual),
        fell_back_to_mean=stats.fell_back_to_mean,
        message=stats.message,
        iterations=stats.iterations,
        seconds=stats.seconds,
        rigid=np.asarray(proj.rigid).tolist(),
        vertices=np.asarray(proj.aligned_mesh).tolist() if return_mesh else None,
        metric=metric,
        vertex_distance=stats.vertex_distance_coarse,
        mean_vertex_distance=stats.mean_vertex_distance_coarse,
    )


def reconstruct_shape(
    services: Services, entry: Entry, alpha, rho: float, level: str
) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of the shape (alpha, rho) at `level`, in the model's frame."""
    with services.solves.admit("the reconstruction"):
        start = time.perf_counter()
        shape = reconstruct(entry.space, np.asarray(alpha, dtype=np.float64), rho, level)
    services.metrics.model_op_seconds.labels("reconstruct").observe(time.perf_counter() - start)
    return np.asarray(shape), level_faces(entry, level)


def variation_shape(services: Services, entry: Entry, j: int, t: float) -> np.ndarray:
    """The shape at t on the j-th principal geodesic (input resolution, the model's frame)."""
    with services.solves.admit("the principal variation"):
        start = time.perf_counter()
        shape = principal_geodesic_point(entry.model, j, t)
    services.metrics.model_op_seconds.labels("variation").observe(time.perf_counter() - start)
    return shape


def edit_shape(
    services: Services, entry: Entry, handle_ids, positions: np.ndarray, level: str
) -> EditResult:
    """The shape nearest the model that meets the handles (eq. 21), with its projection."""
    with services.solves.admit("the edit"):
        start = time.perf_counter()
        result = edit(entry.space, handle_ids, positions, level=level)
    services.metrics.model_op_seconds.labels("edit").observe(time.perf_counter() - start)
    proj = result.projection
    coarse = level == "coarse" and entry.space.is_multiresolution
    faces = entry.model.coarse_faces if coarse else entry.model.faces
    return EditResult(
        vertices=np.asarray(result.shape).tolist(),
        faces=np.asarray(faces).tolist(),
        level=level,
        alpha=np.asarray(proj.alpha).tolist(),
        rho=float(proj.rho),
        projection=EditProjection(
            alpha=np.asarray(proj.alpha).tolist(),
            rho=float(proj.rho),
            residual=float(proj.residual),
            rigid=np.asarray(proj.rigid).tolist(),
            vertices=np.asarray(proj.aligned_mesh).tolist(),
        ),
        rounds=int(result.rounds),
        converged=bool(result.converged),
        seconds=float(result.seconds),
    )


def level_faces(entry: Entry, level: str) -> np.ndarray:
    """The faces of a reconstruction at `level`: the coarse mesh's for "coarse", else the
    model's input connectivity ("full", "fine")."""
    m = entry.model
    return np.asarray(m.coarse_faces if level == "coarse" else m.faces)


def frame_vertices(entry: Entry, alpha, rho: float, rigid, level: str = "full") -> np.ndarray:
    """A fitted frame's mesh: (alpha, rho) reconstructed at `level`, moved by its rigid motion
    onto the markers."""
    shape = reconstruct(entry.space, np.asarray(alpha, dtype=np.float64), float(rho), level)
    return np.asarray(apply_rigid(np.asarray(rigid, dtype=np.float64), shape))


def open_session(services: Services, body: FitSessionCreate) -> FitSessionRow:
    """A new fit session: the model resolved, the layout checked (size limit, against the
    model's input mesh), the Fitter built."""
    if len(body.model_id) > 128:
        raise InvalidInput("model_id is too long")
    layout = body.layout.model_dump(exclude_none=True)
    ids = layout.get("vertex_ids") or layout.get("face_ids") or []
    limit = services.settings.max_markers
    if len(ids) > limit:
        raise MarkerError(f"the layout has {len(ids)} markers; a session takes at most {limit}")
    return services.fit_sessions.create(
        body.model_id, layout, body.gamma, body.level, body.max_rounds, body.tracking_radius
    )


def sequence_file(services: Services, session_id: str) -> bytes:
    """The session's compressed sequence as core's `.npz` sequence file."""
    _, seq = services.fit_sessions.sequence(session_id)
    with tempfile.TemporaryDirectory(dir=services.store.tmp_dir) as d:
        path = Path(d) / "sequence.npz"
        save_sequence(seq, path)
        return path.read_bytes()


def marker_frames(services: Services, session_id: str, query: MarkerRange) -> MarkerFrames:
    """The session's recorded marker frames in `query`'s range (checked as a playback's)."""
    row = services.fit_sessions.row(session_id)
    start, stop = _playback_range(services, row.frames, query)
    markers = services.fit_sessions.marker_frames(session_id, start, stop)
    return MarkerFrames(session_id=session_id, start=start, stop=stop, markers=markers)


def sequence_out(services: Services, session_id: str) -> SequenceOut:
    """The session's compressed sequence, frame by frame (without timings)."""
    rows = services.fit_sessions.frames(session_id)
    row, seq = services.fit_sessions.sequence(session_id, rows)
    frames = [
        {key: v for key, v in seq.frame(k).to_json().items() if key != "seconds"}
        | {"refined": bool(rows[k].refined)}
        for k in range(seq.frames)
    ]
    return SequenceOut(
        session_id=row.id,
        model_id=row.model_id,
        J=seq.J or _loaded_model_J(services, row.model_id),
        gamma=row.gamma,
        level=row.level,
        layout=session_info(row)["layout"],
        final=not any(f["provisional"] for f in frames),
        frames=frames,
    )


def _loaded_model_J(services: Services, model_id: str) -> int:
    try:
        return int(services.registry.entry(model_id).space.J)
    except NotFound:
        return 0


def _session_model(services: Services, row) -> Entry:
    """The registry entry of a fit session's model (NotFound naming it when it is gone)."""
    try:
        return services.registry.entry(row.model_id)
    except NotFound:
        raise NotFound(f"the session's model {row.model_id} is not loaded (deleted?)") from None


def frame_mesh(
    services: Services, session_id: str, k: int, level: str
) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of frame k of a session, reconstructed at `level` and placed on its
    markers."""
    sessions = services.fit_sessions
    row = sessions.row(session_id)
    if k < 0:
        raise NotFound(f"fit session {session_id} has no frame {k}")
    frame = sessions.frame(session_id, k)
    entry = _session_model(services, row)
    placed = frame_vertices(entry, frame.alpha, frame.rho, frame.rigid, level)
    return placed, level_faces(entry, level)


@dataclass(frozen=True)
class Playback:
    """A checked playback of a session (`playback`): the fields of its header (`session_id`,
    `start`, `stop`, `frames`, `vertices` V, `level`, `tolerance`), the level's faces (F, 3), and
    core `PlayedFrame`s, decoded in order as they are iterated (under the plan's lock: one
    playback of a plan at a time)."""

    header: dict
    faces: np.ndarray
    frames: Iterator[PlayedFrame]


def playback(services: Services, session_id: str, query: PlaybackRange) -> Playback:
    """The frames `query.start`..`stop - 1` of a session at `query.level`: keyframes exact, the
    frames between interpolated to `query.tolerance` of the diagonal (core's `PlaybackPlan`, kept
    for replays). The range and its size are checked here, before anything is decoded or sent;
    REST and gRPC share it."""
    row, seq = services.fit_sessions.sequence(session_id)
    start, stop = _playback_range(services, seq.frames, query)
    entry = _session_model(services, row)
    plan, lock = services.playback_plans.get(session_id, entry.space, seq, query.tolerance)
    frames = plan.play(start, stop, query.level)
    m = entry.model
    header = {
        "session_id": session_id,
        "start": start,
        "stop": stop,
        "frames": stop - start,
        "vertices": int(m.coarse_vertices if query.level == "coarse" else m.vertices),
        "level": query.level,
        "tolerance": float(query.tolerance),
    }
    return Playback(header, level_faces(entry, query.level), _holding(lock, frames))


def _playback_range(services: Services, frames: int, query: PlaybackRange) -> tuple[int, int]:
    """(start, stop) of `query` on a session of `frames` frames (stop defaults to `frames`);
    InvalidInput when out of range or longer than `max_playback_frames`."""
    start = query.start
    stop = frames if query.stop is None else query.stop
    if not 0 <= start < stop <= frames:
        raise InvalidInput(
            f"frames {start}..{stop - 1} are out of range: the session has {frames} frames "
            "(need 0 <= start < stop <= frames)"
        )
    limit = services.settings.max_playback_frames
    if stop - start > limit:
        raise InvalidInput(
            f"{stop - start} frames asked for; one playback request takes at most {limit} "
            "(max_playback_frames): ask for the range in parts"
        )
    return start, stop


def _holding(lock, frames: Iterator[PlayedFrame]) -> Iterator[PlayedFrame]:
    """`frames`, with `lock` held from the first to the last (or until the iterator is closed)."""
    with lock:
        yield from frames


def play_frames(services: Services, session_id: str, query: PlaybackQuery):
    """(header, iterator of record bytes) of `playback` in the wire format of `playback.py`
    (REST's GET /v1/fits/{id}/frames): the header gains the format, the dtype and the record
    size."""
    played = playback(services, session_id, query)
    wire = DTYPES[query.dtype]
    header = {
        "format": FRAMES_FORMAT,
        "version": FRAMES_VERSION,
        **played.header,
        "dtype": wire,
        "record_bytes": record_size(played.header["vertices"], wire),
    }
    return header, (record_bytes(frame, wire) for frame in played.frames)
