"""Wire contracts of the REST API, version 1: every request and response body as a pydantic v2 model.

The service (`shellpga.service`) validates requests against these models and serialises its
responses through them, so the OpenAPI document at /openapi.json is complete. Clients depend on the
wire format described here, never on an import of this module.

Identifiers: datasets, jobs and fit sessions have 32 lowercase hex digits (random); a model's id is
its content digest, 64 lowercase hex digits (the SHA-256 `shellpga.core.save_model` returns), so
the same model has the same id on every server. Where a model id is expected, a model *name* is
accepted too when exactly one model has it.
"""

from __future__ import annotations

from datetime import datetime
from enum import StrEnum
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field
from shellpga.core import DEFAULT_PLAYBACK_TOLERANCE

#: Random ids (datasets, jobs, fit sessions): 32 lowercase hex digits.
ID_PATTERN = r"^[0-9a-f]{32}$"
#: Model ids: the content digest, 64 lowercase hex digits.
MODEL_ID_PATTERN = r"^[0-9a-f]{64}$"
#: Names (datasets, models): letters, digits, '.', '_', '-'; usable as a model reference in paths.
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
#: A model reference (its digest, or a model name) and a dataset reference (its id, or a dataset
#: name), as the service checks them (`service/ids.py`): documented, and checked there with a
#: message that names the rule.
MODEL_REF_PATTERN = r"^(?:[0-9a-f]{64}|[A-Za-z0-9][A-Za-z0-9._-]{0,63})$"
DATASET_REF_PATTERN = r"^(?:[0-9a-f]{32}|[A-Za-z0-9][A-Za-z0-9._-]{0,63})$"


class Scope(StrEnum):
    """What an API key may do. admin includes fit, fit includes read."""

    read = "read"  # list and fetch datasets, models, jobs, meshes
    fit = "fit"  # projection, reconstruction, editing, fit sessions
    admin = "admin"  # upload datasets and models, build, cancel, delete


class JobState(StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"


#: The states a job does not leave.
TERMINAL_STATES = frozenset({JobState.succeeded, JobState.failed, JobState.cancelled})


class MeshFormat(StrEnum):
    """Mesh encodings of responses: ply (binary, float64 coordinates, bit-exact), obj and off (17
    significant digits), stl (float32 triangle soup), glb (binary glTF), json (arrays)."""

    ply = "ply"
    obj = "obj"
    off = "off"
    stl = "stl"
    glb = "glb"
    json = "json"


class _Out(BaseModel):
    model_config = ConfigDict(extra="forbid")


# --- errors --------------------------------------------------------------------------------------


class FieldProblem(_Out):
    loc: str = Field(description="where in the request, e.g. 'body.K' or 'query.t'")
    message: str


class Problem(_Out):
    """Every 4xx/5xx body. `detail` names the problem in words; `code` is stable for programs."""

    detail: str
    code: str = Field(
        description="e.g. not_found, invalid_id, validation_error, mesh_error, parameter_error, "
        "solver_error, model_file_error, payload_too_large, unauthorized, forbidden, conflict"
    )
    errors: list[FieldProblem] | None = Field(
        default=None, description="per-field problems of a request that failed validation"
    )


# --- health --------------------------------------------------------------------------------------


class Health(_Out):
    status: Literal["ok"] = "ok"
    version: str


class DemoStatus(_Out):
    state: Literal["off", "building", "ready", "failed", "absent"]
    model_id: str | None = None
    job_id: str | None = None


class QuarantinedModel(_Out):
    """A model file the server found damaged in its store and moved aside."""

    id: str = Field(description="the file's model id (its name)")
    file: str = Field(description="where the file is now, on the server")
    reason: str = Field(description="why it could not be loaded")


class Readiness(_Out):
    """The body of `GET /readyz` when it answers 200: every route answers. `status` says
    whether everything configured is there too."""

    status: Literal["ready", "degraded"] = Field(
        description="ready: nothing pending; degraded: every route answers, but something "
        "configured is missing (listed in `degraded`), e.g. the demo model while it is built"
    )
    degraded: list[Literal["demo_building", "demo_failed", "models_quarantined"]] = Field(
        default_factory=list,
        description="why status is degraded: demo_building (the demo model is queued or being "
        "built; /v1/models/demo-tubes answers 404 until it is ready), demo_failed (its build "
        "failed or was cancelled: GET /v1/jobs/{demo.job_id} says why), models_quarantined "
        "(model files in the store could not be loaded at start: listed in `quarantined`)",
    )
    version: str
    models: int = Field(description="models loaded in memory")
    quarantined: list[QuarantinedModel] = Field(
        default_factory=list,
        description="model files moved aside (models/damaged/ in the data folder) because they "
        "could not be loaded; reported until an operator removes them",
    )
    jobs: dict[str, int] = Field(description="jobs by state")
    demo: DemoStatus
    auth: bool = Field(description="whether API keys are required")


# --- datasets ------------------------------------------------------------------------------------


class DatasetInfo(_Out):
    id: str = Field(pattern=ID_PATTERN)
    name: str
    n: int = Field(description="number of meshes")
    vertices: int = Field(description="vertices per mesh (M)")
    faces: int = Field(description="faces of the common connectivity")
    files: list[str] = Field(description="the uploaded file names, in order")
    source: Literal["upload", "demo"]
    bytes: int = Field(description="stored size")
    created: datetime


class DatasetList(_Out):
    datasets: list[DatasetInfo]


# --- jobs ----------------------------------------------------------------------------------------


class JobInfo(_Out):
    id: str = Field(pattern=ID_PATTERN)
    kind: str = Field(description="'build' (a model build); other kinds come with other routers")
    state: JobState
    stage: str = Field(description="what the job is doing now (a build: decimation, mean, ...)")
    progress: float = Field(ge=0.0, le=1.0)
    model_id: str | None = Field(default=None, description="the model a build produced")
    error: str | None = Field(default=None, description="why the job failed or was cancelled")
    dataset_id: str | None = None
    params: dict[str, Any] = Field(description="the job's parameters as accepted")
    result: dict[str, Any] | None = None
    cancel_requested: bool = False
    attempts: int = Field(description="times the job was started (a restart may resume it)")
    source: Literal["api", "demo"] = "api"
    created: datetime
    started: datetime | None = None
    finished: datetime | None = None
    updated: datetime


class JobList(_Out):
    jobs: list[JobInfo]


class JobAccepted(_Out):
    job_id: str = Field(pattern=ID_PATTERN)
    state: JobState
    href: str = Field(description="the job resource, e.g. /v1/jobs/{job_id}")
    events: str = Field(description="its progress stream (Server-Sent Events)")


# --- models --------------------------------------------------------------------------------------


class BuildRequest(BaseModel):
    """Parameters of a model build (`shellpga.core.BuildOptions`); unknown fields are refused."""

    model_config = ConfigDict(extra="forbid")

    dataset_id: str = Field(
        description="the dataset to build from (at least 2 meshes): its id, or the name of "
        "exactly one dataset",
        json_schema_extra={"pattern": DATASET_REF_PATTERN},
    )
    K: int = Field(default=4, ge=1, le=64, description="geodesic steps per arm of the mean")
    J: int | None = Field(
        default=None, ge=1, description="principal variations, 1..n-1 (default min(10, n-1))"
    )
    variance: float | None = Field(
        default=None, gt=0, le=1, description="or: the smallest J capturing this fraction"
    )
    coarse_vertices: int | None = Field(
        default=1000, description="decimation target (>= 4); null: solve at the input resolution"
    )
    mu: float = Field(default=1.0, gt=0, allow_inf_nan=False, description="membrane shear weight")
    lam: float = Field(default=1.0, gt=0, allow_inf_nan=False, description="membrane area weight")
    eta: float = Field(default=1e-3, ge=0, allow_inf_nan=False, description="bending weight")
    length_scale: float | None = Field(
        default=None,
        gt=0,
        allow_inf_nan=False,
        description="the energy's unit of length in mesh units; null (the default): sqrt of the "
        "meshes' mean area, so that the model does not depend on the meshes' units; 1: the "
        "meshes' own units (GOAST's convention)",
    )
    fine_relaxation: bool = Field(default=False, description="relax at the input resolution")
    modes_by: Literal["energy", "vertex"] = Field(
        default="energy",
        description="inner product that orders the modes: 'energy' (eq. 11, the paper's) or "
        "'vertex' (lumped-mass L2, linear PCA's)",
    )
    max_iter: int = Field(default=200, ge=1, le=100_000, description="Newton iteration cap")
    tol: float = Field(default=1e-8, gt=0, allow_inf_nan=False, description="Newton tolerance")
    name: str | None = Field(
        default=None, pattern=NAME_PATTERN, description="model name (default: the dataset's)"
    )


class EnergyParams(_Out):
    mu: float
    lam: float
    eta: float
    length_scale: float = Field(description="the energy's unit of length, in mesh units")


class ModelParameters(_Out):
    """The parameters the model was built with (as recorded in the model file)."""

    K: int
    J: int
    coarse_vertices_target: int | None
    fine_relaxation: bool | None
    modes_by: str = Field(default="energy", description="the inner product that ordered the modes")
    tolerance: float | None
    mu: float
    lam: float
    eta: float
    length_scale: float = Field(description="the energy's unit of length, in mesh units")


class ModelSummary(_Out):
    id: str = Field(pattern=MODEL_ID_PATTERN, description="the content digest")
    name: str
    n: int = Field(description="training shapes")
    vertices: int = Field(description="vertices at the input resolution (M)")
    coarse_vertices: int = Field(description="vertices of the coarse mesh it is solved on")
    K: int
    J: int
    source: Literal["build", "upload", "demo", "recovered"]
    dataset_id: str | None = None
    job_id: str | None = None
    bytes: int = Field(description="size of the .spga file")
    created: datetime


class ModelInfo(ModelSummary):
    faces: int
    coarse_faces: int
    eigenvalues: list[float] = Field(description="all n eigenvalues of the Gram matrix, descending")
    compactness: list[float | None] = Field(
        description="variance fraction of the first j modes, j = 1..n (null without variance)"
    )
    energy_params: EnergyParams
    parameters: ModelParameters
    stats: dict[str, Any] = Field(
        description="build statistics (seconds per stage, residuals, ...)"
    )
    format_version: int


class ModelList(_Out):
    models: list[ModelSummary]


class MeshJSON(_Out):
    """A mesh as arrays: vertices (M, 3) and faces (F, 3), vertex order that of the model."""

    vertices: list[list[float]]
    faces: list[list[int]]


# --- projection, reconstruction, editing ---------------------------------------------------------

#: A 4x4 rigid motion (rotation and translation, last row 0 0 0 1), row-major.
Rigid = list[list[float]]


class ProjectRequest(BaseModel):
    """A shape to project, as arrays: vertices (M, 3) in the vertex order of the model's input
    meshes (its connectivity is the model's)."""

    model_config = ConfigDict(extra="forbid")

    vertices: list[list[float]] = Field(description="(M, 3), M the model's input vertex count")
    return_mesh: bool = Field(default=False, description="also send P[s] placed on the input")


class ProjectionResult(_Out):
    """P[s] named by (alpha, rho); `rigid` places the model-frame reconstruction onto the input."""

    alpha: list[float] = Field(description="(2J,) model coordinates")
    rho: float = Field(description="the scale of the projection, in (0, 1]")
    residual: float = Field(description="W[s, P[s]] at the input resolution")
    mean_residual: float = Field(description="W[s, mean]: what the mean alone would leave")
    fell_back_to_mean: bool = Field(description="the projection returned the mean (see message)")
    message: str = ""
    iterations: int = Field(description="Gauss-Newton iterations of the local projection")
    seconds: float = Field(description="time spent projecting")
    rigid: Rigid = Field(description="4x4, model frame -> the input's frame")
    vertices: list[list[float]] | None = Field(
        default=None, description="with return_mesh: P[s] (M, 3) placed onto the input"
    )
    metric: Literal["energy", "vertex"] = Field(
        default="energy", description="what the local projection minimised"
    )
    vertex_distance: float | None = Field(
        default=None,
        description="metric vertex: mass-weighted RMS vertex distance of P[s] to the shape "
        "(coarse level, after rigid alignment)",
    )
    mean_vertex_distance: float | None = Field(
        default=None, description="metric vertex: the same for the mean"
    )


class ReconstructRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    alpha: list[float] = Field(description="(2J,) model coordinates (>= 0, summing to <= 1)")
    rho: float = Field(gt=0, le=1, allow_inf_nan=False, description="the scale, in (0, 1]")
    level: Literal["coarse", "full", "fine"] = Field(
        default="full",
        description="full: the coarse solution prolonged to the input mesh; coarse: the coarse "
        "mesh; fine: solved again on the input mesh (slower)",
    )


class EditRequest(BaseModel):
    """Handles: input-mesh vertex ids and their new positions (model frame or any frame: the
    result is placed onto the handles)."""

    model_config = ConfigDict(extra="forbid")

    handle_ids: list[int] = Field(description="(H,) vertex ids of the input mesh, H >= 3")
    handle_positions: list[list[float]] = Field(description="(H, 3) where the handles go")
    level: Literal["full", "coarse"] = Field(
        default="full", description="full: solved on the input mesh; coarse: on the coarse mesh"
    )


class EditProjection(_Out):
    alpha: list[float]
    rho: float
    residual: float = Field(description="W[s, P[s]]")
    rigid: Rigid = Field(description="4x4, model frame -> the edited mesh's frame")
    vertices: list[list[float]] = Field(description="P[s] placed onto the edited mesh")


class EditResult(_Out):
    vertices: list[list[float]] = Field(description="the edited mesh s (handles met exactly)")
    faces: list[list[int]] = Field(description="its faces (the input or coarse connectivity)")
    level: Literal["full", "coarse"]
    alpha: list[float] = Field(description="(2J,) of its projection")
    rho: float
    projection: EditProjection
    rounds: int
    converged: bool
    seconds: float


# --- fit sessions --------------------------------------------------------------------------------


class MarkerLayoutSpec(BaseModel):
    """Where the L markers sit on the model's input mesh: `vertex_ids`, or `face_ids` with
    `barycentric` weights; `names` (optional) match the labels of recorded files."""

    model_config = ConfigDict(extra="forbid")

    vertex_ids: list[int] | None = None
    face_ids: list[int] | None = None
    barycentric: list[list[float]] | None = None
    names: list[str] | None = None


class FitSessionCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    model_id: str = Field(
        description="the model's id or unique name",
        json_schema_extra={"pattern": MODEL_REF_PATTERN},
    )
    layout: MarkerLayoutSpec
    gamma: float = Field(
        default=1.0, gt=0, allow_inf_nan=False, description="weight of W[s, P[s]] (eq. 22)"
    )
    level: Literal["coarse", "full"] = Field(
        default="coarse", description="the mesh the fit is solved on"
    )
    max_rounds: int = Field(default=12, ge=1, le=100, description="alternation rounds per frame")
    tracking_radius: float | None = Field(
        default=None,
        gt=0,
        le=1,
        allow_inf_nan=False,
        description="solve a warm frame on the last exactly fitted frame's linearisation while "
        "that moves the model shape by at most this times the mean's bounding-box diagonal (RMS "
        "over vertices), a few ms instead of seconds per frame; unset: every frame fitted "
        "exactly. Coarse level only",
    )


class FitSessionInfo(_Out):
    id: str = Field(pattern=ID_PATTERN)
    model_id: str = Field(pattern=MODEL_ID_PATTERN)
    layout: dict[str, Any] = Field(description="the marker layout as accepted")
    markers: int = Field(description="L, markers per frame")
    gamma: float
    level: Literal["coarse", "full"]
    max_rounds: int
    tracking_radius: float | None = None
    state: str = Field(description="open")
    frames: int = Field(description="frames fitted so far")
    provisional_frames: int = Field(
        default=0, description="stored frames still flagged provisional (see FrameResult)"
    )
    refitting: int = Field(
        default=0,
        description="provisional frames this server is fitting exactly now (queued or running)",
    )
    final: bool = Field(
        default=True, description="no frame is provisional: every stored frame is its final fit"
    )
    stream: str = Field(description="the WebSocket path of the session's stream")
    created: datetime
    updated: datetime


class FitSessionList(_Out):
    sessions: list[FitSessionInfo]


#: What `provisional` says, on a streamed frame and on a stored one.
PROVISIONAL_DESCRIPTION = (
    "a first answer on the linearisation beyond the tracking radius (flag provisional): the "
    "server fits the frame exactly beside the stream and replaces the stored frame with that fit "
    "(GET the frame or the sequence again; the session's `final` says when no frame is left to "
    "replace). If that fit fails the frame keeps this answer, flagged refit_failed"
)


class FrameResult(_Out):
    """One fitted frame: P[s*] as (alpha, rho), `rigid` placing it onto the markers."""

    frame: int = Field(description="the frame's index in the session (0, 1, ...)")
    alpha: list[float]
    rho: float
    marker_rms: float = Field(description="RMS distance of the reconstruction's marker points")
    fit_rms: float | None = None
    fit_residual: float | None = Field(default=None, description="W[s, P[s]] of the fit")
    rounds: int | None = None
    tracked: bool = Field(
        default=False, description="solved on the linearisation (tracking_radius), rounds 0"
    )
    seconds: float
    rigid: Rigid
    fallback: bool = Field(
        default=False,
        description="the answer is not the solve's own: the projection fell back to the mean "
        "(flag mean), the alternation did not converge (not_converged), the frame needed a retry "
        "(retried, reference_restart); see flags and message",
    )
    degenerate: bool = Field(
        default=False,
        description="the fit looks wrong: marker_rms far above the session's typical one "
        "(high_residual), or the mean although the markers are not at it (at_mean)",
    )
    provisional: bool = Field(default=False, description=PROVISIONAL_DESCRIPTION)
    flags: list[str] = Field(
        default_factory=list, description="the codes of fallback, degenerate and provisional"
    )
    message: str = Field(default="", description="the flags in words; empty for a clean frame")


class FramesRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    frames: list[list[list[float]]] = Field(
        description="(F, L, 3) marker frames, in order (at least one)",
        json_schema_extra={"minItems": 1},  # checked by the service, with a message saying so
    )


class FramesResult(_Out):
    session_id: str = Field(pattern=ID_PATTERN)
    frames: list[FrameResult]


class SequenceFrame(_Out):
    frame: int
    alpha: list[float]
    rho: float
    marker_rms: float
    fit_residual: float | None = None
    rigid: Rigid
    fallback: bool = Field(
        default=False,
        description="the answer is not the solve's own: the projection fell back to the mean "
        "(flag mean), the alternation did not converge (not_converged), the frame needed a retry "
        "(retried, reference_restart); see flags and message",
    )
    degenerate: bool = Field(
        default=False,
        description="the fit looks wrong: marker_rms far above the session's typical one "
        "(high_residual), or the mean although the markers are not at it (at_mean)",
    )
    tracked: bool = Field(
        default=False,
        description="solved on the linearisation at an exact frame (tracking_radius); false: "
        "fitted exactly",
    )
    provisional: bool = Field(default=False, description=PROVISIONAL_DESCRIPTION)
    refined: bool = Field(
        default=False,
        description="the frame's first answer was provisional (tracked beyond tracking_radius) "
        "and its exact fit, solved behind the stream, has replaced it",
    )
    flags: list[str] = Field(
        default_factory=list, description="the codes of fallback, degenerate and provisional"
    )
    message: str = Field(default="", description="the flags in words; empty for a clean frame")


class SequenceOut(_Out):
    """A session's compressed sequence (`?format=npz`: the `shellpga.core.save_sequence` file)."""

    session_id: str = Field(pattern=ID_PATTERN)
    model_id: str = Field(pattern=MODEL_ID_PATTERN)
    J: int
    gamma: float
    level: Literal["coarse", "full"]
    layout: dict[str, Any]
    final: bool = Field(
        default=True,
        description="no frame is provisional: every frame is its final fit (see FrameResult)",
    )
    frames: list[SequenceFrame]


class PlaybackRange(BaseModel):
    """What a playback plays: frames start..stop - 1 at `level`, interpolated to `tolerance` (the
    query of GET /v1/fits/{id}/frames without its dtype; gRPC's PlayFramesRequest is validated by
    it too, so both transports refuse the same values)."""

    start: int = Field(default=0, ge=0, description="the first frame")
    stop: int | None = Field(default=None, ge=1, description="default: the last frame + 1")
    level: Literal["coarse", "full"] = Field(
        default="full", description="the mesh played: full (the input mesh) or coarse"
    )
    tolerance: float = Field(
        default=DEFAULT_PLAYBACK_TOLERANCE,
        ge=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="the largest estimated vertex distance of an interpolated frame, as a "
        "fraction of the bounding-box diagonal of the model's mean; 0: every frame exact",
    )


class MarkerRange(BaseModel):
    """The query of GET /v1/fits/{id}/markers: frames start..stop - 1."""

    start: int = Field(default=0, ge=0, description="the first frame")
    stop: int | None = Field(default=None, ge=1, description="default: the last frame + 1")


class MarkerFrames(_Out):
    """A session's recorded marker frames, as the server received them."""

    session_id: str = Field(pattern=ID_PATTERN)
    start: int
    stop: int
    markers: list[list[list[float] | None] | None] = Field(
        description="per frame (start..stop - 1): L rows [x, y, z], null for a missing marker; "
        "a frame stored before markers were kept is null"
    )


class PlaybackQuery(PlaybackRange):
    """The query of GET /v1/fits/{id}/frames: the range and the records' vertex dtype."""

    dtype: Literal["float32", "float64"] = Field(
        default="float32", description="of the records' vertices"
    )
