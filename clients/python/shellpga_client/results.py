"""Typed results: the server's JSON bodies (api/schemas.py) as dataclasses holding numpy arrays.

Each class has `from_json(body)`, which keeps the full body in `raw` for fields a later server may
add. Timestamps stay ISO 8601 strings; arrays are float64 (ids int64).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .meshes import Mesh

#: The states a job does not leave.
TERMINAL_JOB_STATES = frozenset({"succeeded", "failed", "cancelled"})


#: The codes of a frame's `flags` that make it a fallback, and those that make it degenerate
#: (the server's `shellpga.core.use.sequence.FALLBACK_FLAGS` and `DEGENERATE_FLAGS`).
FALLBACK_FLAGS = frozenset(
    {"mean", "not_converged", "retried", "reference_restart", "refit_failed"}
)
DEGENERATE_FLAGS = frozenset({"high_residual", "at_mean"})
#: ... and the code of a first answer that the server replaces by an exact fit (`PROVISIONAL_FLAGS`).
PROVISIONAL_FLAGS = frozenset({"provisional"})


def _f64(x, shape: tuple[int, ...] | None = None) -> np.ndarray:
    a = np.asarray(x if x is not None else [], dtype=np.float64)
    return a.reshape(shape) if shape is not None else a


def _opt_float(x) -> float | None:
    return None if x is None else float(x)


@dataclass(frozen=True)
class Dataset:
    """An uploaded dataset: n meshes of `vertices` vertices sharing one connectivity."""

    id: str
    name: str
    n: int
    vertices: int
    faces: int
    files: list[str]
    source: str
    bytes: int
    created: str
    raw: dict = field(repr=False, compare=False, default_factory=dict)

    @classmethod
    def from_json(cls, b: dict) -> Dataset:
        return cls(
            b["id"],
            b["name"],
            int(b["n"]),
            int(b["vertices"]),
            int(b["faces"]),
            list(b.get("files", [])),
            b.get("source", "upload"),
            int(b.get("bytes", 0)),
            str(b.get("created", "")),
            b,
        )


@dataclass(frozen=True)
class Job:
    """A background job (a build, a recording fit): state, stage, progress in [0, 1]."""

    id: str
    kind: str
    state: str
    stage: str
    progress: float
    model_id: str | None
    error: str | None
    result: dict | None
    attempts: int
    raw: dict = field(repr=False, compare=False, default_factory=dict)

    @property
    def done(self) -> bool:
        """Whether the job is in a final state (succeeded, failed or cancelled)."""
        return self.state in TERMINAL_JOB_STATES

    @classmethod
    def from_json(cls, b: dict) -> Job:
        return cls(
            b["id"],
            b.get("kind", ""),
            b["state"],
            b.get("stage", ""),
            float(b.get("progress", 0.0)),
            b.get("model_id"),
            b.get("error"),
            b.get("result"),
            int(b.get("attempts", 0)),
            b,
        )


@dataclass(frozen=True)
class Model:
    """A model: its id (the content digest), sizes and, from `get_model`, its spectrum and
    parameters (None in listings)."""

    id: str
    name: str
    n: int
    vertices: int
    coarse_vertices: int
    K: int
    J: int
    source: str
    created: str
    faces: int | None = None
    eigenvalues: np.ndarray | None = field(default=None, compare=False)
    compactness: list[float | None] | None = None
    parameters: dict | None = None
    stats: dict | None = field(default=None, repr=False)
    raw: dict = field(repr=False, compare=False, default_factory=dict)

    @classmethod
    def from_json(cls, b: dict) -> Model:
        eig = b.get("eigenvalues")
        return cls(
            b["id"],
            b["name"],
            int(b["n"]),
            int(b["vertices"]),
            int(b["coarse_vertices"]),
            int(b["K"]),
            int(b["J"]),
            b.get("source", ""),
            str(b.get("created", "")),
            b.get("faces"),
            None if eig is None else _f64(eig),
            b.get("compactness"),
            b.get("parameters"),
            b.get("stats"),
            b,
        )


@dataclass(frozen=True)
class Projection:
    """P[s] named by (alpha, rho); `rigid` (4, 4) places the model-frame reconstruction onto the
    input; `vertices` (M, 3) the projected mesh so placed, when asked for."""

    alpha: np.ndarray
    rho: float
    residual: float
    mean_residual: float | None
    fell_back_to_mean: bool
    message: str
    iterations: int
    seconds: float
    rigid: np.ndarray
    vertices: np.ndarray | None = None
    raw: dict = field(repr=False, compare=False, default_factory=dict)
    #: what the projection minimised ('energy' or 'vertex'); with 'vertex', the mass-weighted RMS
    #: vertex distances of P[s] and of the mean to the shape (coarse level)
    metric: str = "energy"
    vertex_distance: float | None = None
    mean_vertex_distance: float | None = None

    @classmethod
    def from_json(cls, b: dict) -> Projection:
        v = b.get("vertices")
        return cls(
            _f64(b["alpha"]),
            float(b["rho"]),
            float(b["residual"]),
            _opt_float(b.get("mean_residual")),
            bool(b.get("fell_back_to_mean", False)),
            str(b.get("message", "")),
            int(b.get("iterations", 0)),
            float(b.get("seconds", 0.0)),
            _f64(b["rigid"], (4, 4)),
            None if v is None else _f64(v).reshape(-1, 3),
            b,
            str(b.get("metric", "energy")),
            _opt_float(b.get("vertex_distance")),
            _opt_float(b.get("mean_vertex_distance")),
        )


@dataclass(frozen=True)
class EditResult:
    """An edited mesh (handles met exactly) and its projection onto the model."""

    mesh: Mesh
    level: str
    alpha: np.ndarray
    rho: float
    projection: Projection
    rounds: int
    converged: bool
    seconds: float
    raw: dict = field(repr=False, compare=False, default_factory=dict)

    @classmethod
    def from_json(cls, b: dict) -> EditResult:
        return cls(
            Mesh.from_json(b),
            b["level"],
            _f64(b["alpha"]),
            float(b["rho"]),
            # EditProjection: alpha, rho, residual, rigid, vertices (the rest left at defaults)
            Projection.from_json(b["projection"]),
            int(b.get("rounds", 0)),
            bool(b.get("converged", False)),
            float(b.get("seconds", 0)),
            b,
        )


@dataclass(frozen=True)
class FitSession:
    """A fit session: a model, a marker layout of `markers` markers, gamma; `frames` so far, of
    which `provisional_frames` are first answers the server is still to replace by their exact
    fits (`final` once there are none)."""

    id: str
    model_id: str
    layout: dict
    markers: int
    gamma: float
    level: str
    max_rounds: int
    state: str
    frames: int
    stream: str
    raw: dict = field(repr=False, compare=False, default_factory=dict)
    tracking_radius: float | None = None
    provisional_frames: int = 0
    final: bool = True

    @classmethod
    def from_json(cls, b: dict) -> FitSession:
        return cls(
            b["id"],
            b["model_id"],
            dict(b.get("layout", {})),
            int(b["markers"]),
            float(b["gamma"]),
            b.get("level", "coarse"),
            int(b.get("max_rounds", 12)),
            b.get("state", "open"),
            int(b.get("frames", 0)),
            b.get("stream", f"/v1/fits/{b['id']}/stream"),
            b,
            _opt_float(b.get("tracking_radius")),
            int(b.get("provisional_frames", 0)),
            bool(b.get("final", True)),
        )


@dataclass(frozen=True)
class FrameFit:
    """One fitted frame: its index in the session, (alpha, rho), the marker RMS, `rigid` (4, 4)
    placing the reconstruction onto the markers; `vertices` (M, 3) when asked for (gRPC).

    `fallback`: the answer is not the solve's own (its projection fell back to the mean, the
    alternation stopped before converging, or the frame needed a retry); `degenerate`: the fit
    looks wrong (a marker RMS far above the session's typical one, or the mean although the
    markers are not at it); `provisional`: a first answer on the linearisation beyond the
    tracking radius, which the server replaces by the frame's exact fit (read the frame or the
    sequence again once the session is `final`). `flags` names each reason by its code,
    `message` says it in words; check them before trusting a frame."""

    frame: int
    alpha: np.ndarray
    rho: float
    marker_rms: float
    fit_residual: float | None
    rounds: int | None
    seconds: float
    rigid: np.ndarray
    fit_rms: float | None = None
    vertices: np.ndarray | None = None
    tracked: bool = False
    fallback: bool = False
    degenerate: bool = False
    flags: tuple[str, ...] = ()
    message: str = ""
    provisional: bool = False

    @classmethod
    def from_json(cls, b: dict) -> FrameFit:
        rounds = b.get("rounds")
        return cls(
            int(b["frame"]),
            _f64(b["alpha"]),
            float(b["rho"]),
            float(b["marker_rms"]),
            _opt_float(b.get("fit_residual")),
            None if rounds is None else int(rounds),
            float(b.get("seconds", 0.0)),
            _f64(b["rigid"], (4, 4)),
            _opt_float(b.get("fit_rms")),
            tracked=bool(b.get("tracked", False)),
            fallback=bool(b.get("fallback", False)),
            degenerate=bool(b.get("degenerate", False)),
            flags=tuple(b.get("flags") or ()),
            message=str(b.get("message") or ""),
            provisional=bool(b.get("provisional", False)),
        )


@dataclass(frozen=True)
class Sequence:
    """A session's compressed sequence: per frame alpha (F, 2J), rho (F,), marker_rms (F,),
    fit_residual (F,), rigid (F, 4, 4); `flags` (a tuple of codes per frame) and `messages`
    say which frames fell back or are degenerate (`fallback`, `degenerate`: (F,) booleans), as
    `FrameFit` does."""

    session_id: str | None
    model_id: str
    gamma: float
    layout: dict
    alpha: np.ndarray
    rho: np.ndarray
    marker_rms: np.ndarray
    fit_residual: np.ndarray
    rigid: np.ndarray
    meta: dict = field(repr=False, compare=False, default_factory=dict)
    flags: tuple[tuple[str, ...], ...] = ()
    messages: tuple[str, ...] = ()

    @property
    def frames(self) -> int:
        return int(self.rho.shape[0])

    def _flags(self, k: int) -> tuple[str, ...]:
        return self.flags[k] if k < len(self.flags) else ()

    @property
    def fallback(self) -> np.ndarray:
        """(F,) whether each frame's answer fell back (see `FrameFit.fallback`)."""
        return np.array([bool(set(self._flags(k)) & FALLBACK_FLAGS) for k in range(self.frames)])

    @property
    def degenerate(self) -> np.ndarray:
        """(F,) whether each frame's fit looks degenerate (see `FrameFit.degenerate`)."""
        return np.array([bool(set(self._flags(k)) & DEGENERATE_FLAGS) for k in range(self.frames)])

    @property
    def provisional(self) -> np.ndarray:
        """(F,) whether each frame is a first answer still to be replaced (`FrameFit.provisional`)."""
        flags = PROVISIONAL_FLAGS
        return np.array([bool(set(self._flags(k)) & flags) for k in range(self.frames)])

    @property
    def refined(self) -> np.ndarray:
        """(F,) whether each frame's provisional first answer has been replaced by its exact
        fit (read from the JSON sequence; the .npz file does not record it: all False)."""
        frames = self.meta.get("frames") if isinstance(self.meta, dict) else None
        if not isinstance(frames, list) or len(frames) != self.frames:
            return np.zeros(self.frames, dtype=bool)
        return np.array([bool(f.get("refined", False)) for f in frames], dtype=bool)

    @classmethod
    def from_json(cls, b: dict) -> Sequence:
        fr = b.get("frames", [])
        width = len(fr[0]["alpha"]) if fr else 2 * int(b.get("J", 0))
        return cls(
            b.get("session_id"),
            b["model_id"],
            float(b["gamma"]),
            dict(b.get("layout", {})),
            _f64([f["alpha"] for f in fr]).reshape(len(fr), width),
            _f64([f["rho"] for f in fr]),
            _f64([f["marker_rms"] for f in fr]),
            _f64([np.nan if f.get("fit_residual") is None else f["fit_residual"] for f in fr]),
            _f64([f["rigid"] for f in fr]).reshape(len(fr), 4, 4),
            b,
            tuple(tuple(f.get("flags") or ()) for f in fr),
            tuple(str(f.get("message") or "") for f in fr),
        )

    @classmethod
    def from_npz(cls, data, session_id: str | None = None) -> Sequence:
        """From a sequence file (`shellpga fit` / `?format=npz`): a path, bytes or file object."""
        import io
        import json

        source = io.BytesIO(data) if isinstance(data, bytes | bytearray) else data
        with np.load(source, allow_pickle=False) as z:
            meta = json.loads(bytes(z["metadata"]).decode("utf-8"))
            arrays = {k: np.asarray(z[k], dtype=np.float64) for k in z.files if k != "metadata"}
        return cls(
            session_id,
            meta["model_id"],
            float(meta["gamma"]),
            dict(meta.get("layout", {})),
            arrays["alpha"],
            arrays["rho"],
            arrays["marker_rms"],
            arrays["fit_residual"],
            arrays["rigid"],
            meta,
            tuple(tuple(f) for f in meta.get("frame_flags") or ()),
            tuple(str(m) for m in meta.get("frame_messages") or ()),
        )


def as_json_list(x: Any) -> list:
    """An array-like as nested lists of floats (for JSON bodies)."""
    return np.asarray(x, dtype=np.float64).tolist()
