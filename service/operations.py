"""Model operations shared by the REST routes and the gRPC servicer, so both answer alike.

Each takes the app's `Services` and already-decoded input (arrays, validated `api.schemas`
requests) and returns `api.schemas` objects or arrays; decoding the wire format (JSON, multipart,
protobuf) stays with the transport. Errors are the service's and core's exception classes
(`service/errors.py`), which each transport maps to its status codes.

- `model_entry` / `model_row`: a model by id or unique name (a NotFound that says so while the
  demo model is being built); `model_rows`: every model's row, oldest first;
- `check_connectivity`, `project_vertices`: projection of an (M, 3) array;
- `reconstruct_shape`, `frame_vertices`: (alpha, rho) -> vertices (and the level's faces,
  `level_faces`);
- `open_session`: a new fit session from a `FitSessionCreate` (the limits checked).
Blocking (solves): call them from worker threads.
"""

from __future__ import annotations

import time

import numpy as np
from shellpga.api.schemas import FitSessionCreate, ProjectionResult
from shellpga.core import ProjectionOptions, apply_rigid, project, reconstruct
from shellpga.core.errors import MarkerError, TopologyMismatchError
from sqlalchemy import select

from . import builds
from .db import FitSessionRow, ModelRow
from .deps import Services
from .errors import InvalidInput, NotFound
from .fitting_sessions import sessions_of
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
    start = time.perf_counter()
    proj = project(entry.space, vertices, ProjectionOptions(metric=metric))
    services.metrics.model_op_seconds.labels("project").observe(time.perf_counter() - start)
    stats = proj.stats
    return ProjectionResult(
        alpha=np.asarray(proj.alpha).tolist(),
        rho=float(proj.rho),
        residual=float(proj.residual),
        mean_residual=float(proj.mean_residual),
        fell_back_to_mean=bool(stats.get("fell_back_to_mean", False)),
        message=str(stats.get("message", "")),
        iterations=int(stats.get("iterations", 0)),
        seconds=float(stats.get("seconds", time.perf_counter() - start)),
        rigid=np.asarray(proj.rigid).tolist(),
        vertices=np.asarray(proj.aligned_mesh).tolist() if return_mesh else None,
        metric=metric,
        vertex_distance=stats.get("vertex_distance_coarse"),
        mean_vertex_distance=stats.get("mean_vertex_distance_coarse"),
    )


def reconstruct_shape(
    services: Services, entry: Entry, alpha, rho: float, level: str
) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of the shape (alpha, rho) at `level`, in the model's frame."""
    start = time.perf_counter()
    shape = reconstruct(entry.space, np.asarray(alpha, dtype=np.float64), rho, level)
    services.metrics.model_op_seconds.labels("reconstruct").observe(time.perf_counter() - start)
    return np.asarray(shape), level_faces(entry, level)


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
    return sessions_of(services).create(
        body.model_id, layout, body.gamma, body.level, body.max_rounds, body.tracking_radius
    )
