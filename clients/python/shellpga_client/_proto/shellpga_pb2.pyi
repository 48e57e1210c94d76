from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Mesh(_message.Message):
    __slots__ = ("vertices", "faces")
    VERTICES_FIELD_NUMBER: _ClassVar[int]
    FACES_FIELD_NUMBER: _ClassVar[int]
    vertices: _containers.RepeatedScalarFieldContainer[float]
    faces: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, vertices: _Optional[_Iterable[float]] = ..., faces: _Optional[_Iterable[int]] = ...) -> None: ...

class MarkerLayout(_message.Message):
    __slots__ = ("vertex_ids", "face_ids", "barycentric", "names")
    VERTEX_IDS_FIELD_NUMBER: _ClassVar[int]
    FACE_IDS_FIELD_NUMBER: _ClassVar[int]
    BARYCENTRIC_FIELD_NUMBER: _ClassVar[int]
    NAMES_FIELD_NUMBER: _ClassVar[int]
    vertex_ids: _containers.RepeatedScalarFieldContainer[int]
    face_ids: _containers.RepeatedScalarFieldContainer[int]
    barycentric: _containers.RepeatedScalarFieldContainer[float]
    names: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, vertex_ids: _Optional[_Iterable[int]] = ..., face_ids: _Optional[_Iterable[int]] = ..., barycentric: _Optional[_Iterable[float]] = ..., names: _Optional[_Iterable[str]] = ...) -> None: ...

class OpenFit(_message.Message):
    __slots__ = ("model_id", "layout", "gamma", "level", "max_rounds", "tracking_radius")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    LAYOUT_FIELD_NUMBER: _ClassVar[int]
    GAMMA_FIELD_NUMBER: _ClassVar[int]
    LEVEL_FIELD_NUMBER: _ClassVar[int]
    MAX_ROUNDS_FIELD_NUMBER: _ClassVar[int]
    TRACKING_RADIUS_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    layout: MarkerLayout
    gamma: float
    level: str
    max_rounds: int
    tracking_radius: float
    def __init__(self, model_id: _Optional[str] = ..., layout: _Optional[_Union[MarkerLayout, _Mapping]] = ..., gamma: _Optional[float] = ..., level: _Optional[str] = ..., max_rounds: _Optional[int] = ..., tracking_radius: _Optional[float] = ...) -> None: ...

class ResumeFit(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("markers", "return_vertices", "allow_missing")
    MARKERS_FIELD_NUMBER: _ClassVar[int]
    RETURN_VERTICES_FIELD_NUMBER: _ClassVar[int]
    ALLOW_MISSING_FIELD_NUMBER: _ClassVar[int]
    markers: _containers.RepeatedScalarFieldContainer[float]
    return_vertices: bool
    allow_missing: bool
    def __init__(self, markers: _Optional[_Iterable[float]] = ..., return_vertices: _Optional[bool] = ..., allow_missing: _Optional[bool] = ...) -> None: ...

class FitRequest(_message.Message):
    __slots__ = ("open", "resume", "frame")
    OPEN_FIELD_NUMBER: _ClassVar[int]
    RESUME_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    open: OpenFit
    resume: ResumeFit
    frame: Frame
    def __init__(self, open: _Optional[_Union[OpenFit, _Mapping]] = ..., resume: _Optional[_Union[ResumeFit, _Mapping]] = ..., frame: _Optional[_Union[Frame, _Mapping]] = ...) -> None: ...

class FrameFit(_message.Message):
    __slots__ = ("frame", "alpha", "rho", "marker_rms", "fit_residual", "rounds", "seconds", "rigid", "vertices", "fit_rms", "tracked", "fallback", "degenerate", "flags", "message", "provisional")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    ALPHA_FIELD_NUMBER: _ClassVar[int]
    RHO_FIELD_NUMBER: _ClassVar[int]
    MARKER_RMS_FIELD_NUMBER: _ClassVar[int]
    FIT_RESIDUAL_FIELD_NUMBER: _ClassVar[int]
    ROUNDS_FIELD_NUMBER: _ClassVar[int]
    SECONDS_FIELD_NUMBER: _ClassVar[int]
    RIGID_FIELD_NUMBER: _ClassVar[int]
    VERTICES_FIELD_NUMBER: _ClassVar[int]
    FIT_RMS_FIELD_NUMBER: _ClassVar[int]
    TRACKED_FIELD_NUMBER: _ClassVar[int]
    FALLBACK_FIELD_NUMBER: _ClassVar[int]
    DEGENERATE_FIELD_NUMBER: _ClassVar[int]
    FLAGS_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    PROVISIONAL_FIELD_NUMBER: _ClassVar[int]
    frame: int
    alpha: _containers.RepeatedScalarFieldContainer[float]
    rho: float
    marker_rms: float
    fit_residual: float
    rounds: int
    seconds: float
    rigid: _containers.RepeatedScalarFieldContainer[float]
    vertices: _containers.RepeatedScalarFieldContainer[float]
    fit_rms: float
    tracked: bool
    fallback: bool
    degenerate: bool
    flags: _containers.RepeatedScalarFieldContainer[str]
    message: str
    provisional: bool
    def __init__(self, frame: _Optional[int] = ..., alpha: _Optional[_Iterable[float]] = ..., rho: _Optional[float] = ..., marker_rms: _Optional[float] = ..., fit_residual: _Optional[float] = ..., rounds: _Optional[int] = ..., seconds: _Optional[float] = ..., rigid: _Optional[_Iterable[float]] = ..., vertices: _Optional[_Iterable[float]] = ..., fit_rms: _Optional[float] = ..., tracked: _Optional[bool] = ..., fallback: _Optional[bool] = ..., degenerate: _Optional[bool] = ..., flags: _Optional[_Iterable[str]] = ..., message: _Optional[str] = ..., provisional: _Optional[bool] = ...) -> None: ...

class FitReply(_message.Message):
    __slots__ = ("session_id", "frame")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    frame: FrameFit
    def __init__(self, session_id: _Optional[str] = ..., frame: _Optional[_Union[FrameFit, _Mapping]] = ...) -> None: ...

class ProjectRequest(_message.Message):
    __slots__ = ("model_id", "vertices", "return_mesh", "metric")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    VERTICES_FIELD_NUMBER: _ClassVar[int]
    RETURN_MESH_FIELD_NUMBER: _ClassVar[int]
    METRIC_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    vertices: _containers.RepeatedScalarFieldContainer[float]
    return_mesh: bool
    metric: str
    def __init__(self, model_id: _Optional[str] = ..., vertices: _Optional[_Iterable[float]] = ..., return_mesh: _Optional[bool] = ..., metric: _Optional[str] = ...) -> None: ...

class ProjectReply(_message.Message):
    __slots__ = ("alpha", "rho", "residual", "mean_residual", "fell_back_to_mean", "message", "iterations", "seconds", "rigid", "vertices", "metric", "vertex_distance", "mean_vertex_distance")
    ALPHA_FIELD_NUMBER: _ClassVar[int]
    RHO_FIELD_NUMBER: _ClassVar[int]
    RESIDUAL_FIELD_NUMBER: _ClassVar[int]
    MEAN_RESIDUAL_FIELD_NUMBER: _ClassVar[int]
    FELL_BACK_TO_MEAN_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    SECONDS_FIELD_NUMBER: _ClassVar[int]
    RIGID_FIELD_NUMBER: _ClassVar[int]
    VERTICES_FIELD_NUMBER: _ClassVar[int]
    METRIC_FIELD_NUMBER: _ClassVar[int]
    VERTEX_DISTANCE_FIELD_NUMBER: _ClassVar[int]
    MEAN_VERTEX_DISTANCE_FIELD_NUMBER: _ClassVar[int]
    alpha: _containers.RepeatedScalarFieldContainer[float]
    rho: float
    residual: float
    mean_residual: float
    fell_back_to_mean: bool
    message: str
    iterations: int
    seconds: float
    rigid: _containers.RepeatedScalarFieldContainer[float]
    vertices: _containers.RepeatedScalarFieldContainer[float]
    metric: str
    vertex_distance: float
    mean_vertex_distance: float
    def __init__(self, alpha: _Optional[_Iterable[float]] = ..., rho: _Optional[float] = ..., residual: _Optional[float] = ..., mean_residual: _Optional[float] = ..., fell_back_to_mean: _Optional[bool] = ..., message: _Optional[str] = ..., iterations: _Optional[int] = ..., seconds: _Optional[float] = ..., rigid: _Optional[_Iterable[float]] = ..., vertices: _Optional[_Iterable[float]] = ..., metric: _Optional[str] = ..., vertex_distance: _Optional[float] = ..., mean_vertex_distance: _Optional[float] = ...) -> None: ...

class ReconstructRequest(_message.Message):
    __slots__ = ("model_id", "alpha", "rho", "level")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    ALPHA_FIELD_NUMBER: _ClassVar[int]
    RHO_FIELD_NUMBER: _ClassVar[int]
    LEVEL_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    alpha: _containers.RepeatedScalarFieldContainer[float]
    rho: float
    level: str
    def __init__(self, model_id: _Optional[str] = ..., alpha: _Optional[_Iterable[float]] = ..., rho: _Optional[float] = ..., level: _Optional[str] = ...) -> None: ...

class GetModelRequest(_message.Message):
    __slots__ = ("model_id",)
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    def __init__(self, model_id: _Optional[str] = ...) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("id", "name", "n", "vertices", "coarse_vertices", "faces", "K", "J", "eigenvalues", "source", "created")
    ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    N_FIELD_NUMBER: _ClassVar[int]
    VERTICES_FIELD_NUMBER: _ClassVar[int]
    COARSE_VERTICES_FIELD_NUMBER: _ClassVar[int]
    FACES_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    J_FIELD_NUMBER: _ClassVar[int]
    EIGENVALUES_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    CREATED_FIELD_NUMBER: _ClassVar[int]
    id: str
    name: str
    n: int
    vertices: int
    coarse_vertices: int
    faces: int
    K: int
    J: int
    eigenvalues: _containers.RepeatedScalarFieldContainer[float]
    source: str
    created: str
    def __init__(self, id: _Optional[str] = ..., name: _Optional[str] = ..., n: _Optional[int] = ..., vertices: _Optional[int] = ..., coarse_vertices: _Optional[int] = ..., faces: _Optional[int] = ..., K: _Optional[int] = ..., J: _Optional[int] = ..., eigenvalues: _Optional[_Iterable[float]] = ..., source: _Optional[str] = ..., created: _Optional[str] = ...) -> None: ...

class GetFitSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class FitSessionInfo(_message.Message):
    __slots__ = ("id", "model_id", "markers", "gamma", "level", "frames", "has_tracking_radius", "tracking_radius", "provisional_frames", "refitting", "final")
    ID_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    MARKERS_FIELD_NUMBER: _ClassVar[int]
    GAMMA_FIELD_NUMBER: _ClassVar[int]
    LEVEL_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    HAS_TRACKING_RADIUS_FIELD_NUMBER: _ClassVar[int]
    TRACKING_RADIUS_FIELD_NUMBER: _ClassVar[int]
    PROVISIONAL_FRAMES_FIELD_NUMBER: _ClassVar[int]
    REFITTING_FIELD_NUMBER: _ClassVar[int]
    FINAL_FIELD_NUMBER: _ClassVar[int]
    id: str
    model_id: str
    markers: int
    gamma: float
    level: str
    frames: int
    has_tracking_radius: bool
    tracking_radius: float
    provisional_frames: int
    refitting: int
    final: bool
    def __init__(self, id: _Optional[str] = ..., model_id: _Optional[str] = ..., markers: _Optional[int] = ..., gamma: _Optional[float] = ..., level: _Optional[str] = ..., frames: _Optional[int] = ..., has_tracking_radius: _Optional[bool] = ..., tracking_radius: _Optional[float] = ..., provisional_frames: _Optional[int] = ..., refitting: _Optional[int] = ..., final: _Optional[bool] = ...) -> None: ...

class PlayFramesRequest(_message.Message):
    __slots__ = ("session_id", "start", "stop", "level", "tolerance")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    START_FIELD_NUMBER: _ClassVar[int]
    STOP_FIELD_NUMBER: _ClassVar[int]
    LEVEL_FIELD_NUMBER: _ClassVar[int]
    TOLERANCE_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    start: int
    stop: int
    level: str
    tolerance: float
    def __init__(self, session_id: _Optional[str] = ..., start: _Optional[int] = ..., stop: _Optional[int] = ..., level: _Optional[str] = ..., tolerance: _Optional[float] = ...) -> None: ...

class PlaybackHeader(_message.Message):
    __slots__ = ("session_id", "start", "stop", "frames", "vertices", "level", "tolerance", "faces")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    START_FIELD_NUMBER: _ClassVar[int]
    STOP_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    VERTICES_FIELD_NUMBER: _ClassVar[int]
    LEVEL_FIELD_NUMBER: _ClassVar[int]
    TOLERANCE_FIELD_NUMBER: _ClassVar[int]
    FACES_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    start: int
    stop: int
    frames: int
    vertices: int
    level: str
    tolerance: float
    faces: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, session_id: _Optional[str] = ..., start: _Optional[int] = ..., stop: _Optional[int] = ..., frames: _Optional[int] = ..., vertices: _Optional[int] = ..., level: _Optional[str] = ..., tolerance: _Optional[float] = ..., faces: _Optional[_Iterable[int]] = ...) -> None: ...

class PlayedFrame(_message.Message):
    __slots__ = ("frame", "exact", "error", "vertices")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    EXACT_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    VERTICES_FIELD_NUMBER: _ClassVar[int]
    frame: int
    exact: bool
    error: float
    vertices: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, frame: _Optional[int] = ..., exact: _Optional[bool] = ..., error: _Optional[float] = ..., vertices: _Optional[_Iterable[float]] = ...) -> None: ...

class PlayFramesReply(_message.Message):
    __slots__ = ("header", "frame")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    header: PlaybackHeader
    frame: PlayedFrame
    def __init__(self, header: _Optional[_Union[PlaybackHeader, _Mapping]] = ..., frame: _Optional[_Union[PlayedFrame, _Mapping]] = ...) -> None: ...

class ListModelsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListModelsReply(_message.Message):
    __slots__ = ("models",)
    MODELS_FIELD_NUMBER: _ClassVar[int]
    models: _containers.RepeatedCompositeFieldContainer[ModelInfo]
    def __init__(self, models: _Optional[_Iterable[_Union[ModelInfo, _Mapping]]] = ...) -> None: ...
