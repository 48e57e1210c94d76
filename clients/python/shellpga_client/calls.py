"""The REST calls, free of I/O: each function returns a `Call` (method, path, body, and how to read
the answer), which `Client` sends with httpx.Client and `AsyncClient` with httpx.AsyncClient, so
the two clients cannot drift apart. Routes and bodies: README.md of the repository, api/schemas.py.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import quote

import httpx
import numpy as np

from .errors import InvalidInput, Overloaded, from_problem
from .meshes import Mesh, PathLike, arrays_npz, file_part, vertices_json
from .playback import PlayedFrames
from .results import (
    Dataset,
    EditResult,
    FitSession,
    FrameFit,
    Job,
    Model,
    Projection,
)
from .results import (
    Sequence as FitSequence,
)


@dataclass
class Call:
    """One HTTP request and the reading of its successful response."""

    method: str
    path: str
    parse: Callable[[httpx.Response], Any]
    params: dict[str, Any] | None = None
    json: Any = None
    files: list | None = None
    data: dict[str, Any] | None = None
    headers: dict[str, str] = field(default_factory=dict)

    def request_kwargs(self) -> dict[str, Any]:
        kw: dict[str, Any] = {"params": self.params, "headers": self.headers}
        if self.json is not None:
            kw["json"] = self.json
        if self.files is not None:
            kw["files"] = self.files
        if self.data is not None:
            kw["data"] = self.data
        return kw


def check(response: httpx.Response) -> httpx.Response:
    """`response` if it succeeded, else the typed exception of its problem body."""
    if response.is_success:
        return response
    try:
        body = response.json()
    except ValueError:
        body = None
    raise from_problem(
        response.status_code, body, response.text, response.headers.get("Retry-After")
    )


#: The longest wait before a call refused as overloaded is sent again, whatever Retry-After says.
MAX_RETRY_DELAY = 30.0


def retry_delay(exc: Overloaded) -> float:
    """Seconds to wait before sending a call refused as overloaded again: its Retry-After,
    1 s without one, at most `MAX_RETRY_DELAY`."""
    return min(exc.retry_after if exc.retry_after is not None else 1.0, MAX_RETRY_DELAY)


def ref(x: Any) -> str:
    """An id (or a model name) from a string or any result object with an `id`, path-quoted."""
    value = getattr(x, "id", x)
    if not isinstance(value, str) or not value:
        raise TypeError(f"expected an id string or an object with .id, got {type(x).__name__}")
    return quote(value, safe="")


def _json(r: httpx.Response) -> Any:
    return r.json()


def _none(r: httpx.Response) -> None:
    return None


def _bytes(r: httpx.Response) -> bytes:
    return r.content


def _mesh(r: httpx.Response) -> Mesh:
    return Mesh.from_json(r.json())


# --- health ----------------------------------------------------------------------------------


def health() -> Call:
    return Call("GET", "/healthz", _json)


def ready() -> Call:
    return Call("GET", "/readyz", _json)


# --- datasets --------------------------------------------------------------------------------


def upload_dataset(
    files: Sequence[PathLike] | None = None,
    vertices=None,
    faces=None,
    name: str | None = None,
) -> Call:
    """Mesh files (any format the server reads: ply, obj, off, stl, .gz, or one .npz), or arrays
    vertices (n, M, 3) with faces (F, 3)."""
    if (files is None) == (vertices is None):
        raise ValueError("give either files or vertices (with faces)")
    if files is not None:
        if isinstance(files, str | bytes) or not len(files):
            raise ValueError("files must be a non-empty list of paths")
        parts = [file_part(p, "files") for p in files]
    else:
        if faces is None:
            raise ValueError("vertices need their faces")
        parts = [("files", ("dataset.npz", arrays_npz(vertices, faces), "application/zip"))]
    data = {"name": name} if name is not None else None
    return Call(
        "POST", "/v1/datasets", lambda r: Dataset.from_json(r.json()), files=parts, data=data
    )


def list_datasets() -> Call:
    return Call(
        "GET", "/v1/datasets", lambda r: [Dataset.from_json(d) for d in r.json()["datasets"]]
    )


def get_dataset(dataset) -> Call:
    return Call("GET", f"/v1/datasets/{ref(dataset)}", lambda r: Dataset.from_json(r.json()))


def dataset_mesh(dataset, i: int) -> Call:
    return Call("GET", f"/v1/datasets/{ref(dataset)}/meshes/{int(i)}", _mesh, {"format": "json"})


def delete_dataset(dataset) -> Call:
    return Call("DELETE", f"/v1/datasets/{ref(dataset)}", _none)


# --- jobs ------------------------------------------------------------------------------------


def get_job(job) -> Call:
    return Call("GET", f"/v1/jobs/{ref(job)}", lambda r: Job.from_json(r.json()))


def list_jobs() -> Call:
    return Call("GET", "/v1/jobs", lambda r: [Job.from_json(j) for j in r.json()["jobs"]])


def cancel_job(job) -> Call:
    return Call("DELETE", f"/v1/jobs/{ref(job)}", lambda r: Job.from_json(r.json()))


# --- models ----------------------------------------------------------------------------------


def build_model(dataset, **params: Any) -> Call:
    """POST /v1/models: parameters of `BuildRequest` (K, J, variance, coarse_vertices, mu, lam,
    eta, fine_relaxation, modes_by, max_iter, tol, name); answers the accepted job's id."""
    body = {"dataset_id": getattr(dataset, "id", dataset), **params}
    return Call("POST", "/v1/models", lambda r: r.json()["job_id"], json=body)


def list_models() -> Call:
    return Call("GET", "/v1/models", lambda r: [Model.from_json(m) for m in r.json()["models"]])


def get_model(model) -> Call:
    return Call("GET", f"/v1/models/{ref(model)}", lambda r: Model.from_json(r.json()))


def delete_model(model, force: bool = False) -> Call:
    params = {"force": "true"} if force else None
    return Call("DELETE", f"/v1/models/{ref(model)}", _none, params)


def model_file(model) -> Call:
    return Call("GET", f"/v1/models/{ref(model)}/file", _bytes)


def upload_model(data: bytes, filename: str = "model.spga") -> Call:
    parts = [("file", (filename, data, "application/octet-stream"))]
    return Call("POST", "/v1/models/upload", lambda r: Model.from_json(r.json()), files=parts)


def mean(model) -> Call:
    return Call("GET", f"/v1/models/{ref(model)}/mean", _mesh, {"format": "json"})


def variation(model, j: int, t: float = 1.0) -> Call:
    params = {"format": "json", "t": float(t)}
    return Call("GET", f"/v1/models/{ref(model)}/variations/{int(j)}", _mesh, params)


def mesh_file(path: str, fmt: str, params: dict | None = None, json_body=None) -> Call:
    """A mesh route's answer as the bytes of a file in `fmt` (ply, obj, off, stl, glb)."""
    method = "GET" if json_body is None else "POST"
    return Call(method, path, _bytes, {**(params or {}), "format": fmt}, json=json_body)


# --- projection, reconstruction, editing ----------------------------------------------------


def project(
    model,
    vertices=None,
    file: PathLike | None = None,
    return_mesh: bool = False,
    metric: str = "energy",
) -> Call:
    """Vertices (M, 3) as JSON, or a mesh file as multipart; metric 'energy' (W) or 'vertex'."""
    path = f"/v1/models/{ref(model)}/project"
    parse = lambda r: Projection.from_json(r.json())  # noqa: E731
    if (vertices is None) == (file is None):
        raise ValueError("give either vertices or file")
    if file is not None:
        params = {"return_mesh": "true" if return_mesh else "false", "metric": metric}
        return Call("POST", path, parse, params, files=[file_part(file, "file")])
    return Call(
        "POST",
        path,
        parse,
        {"metric": metric},
        json={"vertices": vertices_json(vertices), "return_mesh": bool(return_mesh)},
    )


def reconstruct_body(alpha, rho: float, level: str) -> dict:
    return {
        "alpha": np.asarray(alpha, dtype=np.float64).ravel().tolist(),
        "rho": float(rho),
        "level": level,
    }


def reconstruct(model, alpha, rho: float = 1.0, level: str = "full") -> Call:
    body = reconstruct_body(alpha, rho, level)
    return Call(
        "POST", f"/v1/models/{ref(model)}/reconstruct", _mesh, {"format": "json"}, json=body
    )


def edit(model, handle_ids, handle_positions, level: str = "full") -> Call:
    body = {
        "handle_ids": [int(i) for i in np.asarray(handle_ids).ravel()],
        "handle_positions": vertices_json(handle_positions),
        "level": level,
    }
    return Call(
        "POST", f"/v1/models/{ref(model)}/edit", lambda r: EditResult.from_json(r.json()), json=body
    )


# --- fit sessions ---------------------------------------------------------------------------


def layout_spec(vertex_ids=None, face_ids=None, barycentric=None, names=None) -> dict:
    """A marker layout: vertex ids, or face ids with barycentric weights (L, 3); names optional."""
    spec: dict[str, Any] = {}
    if vertex_ids is not None:
        spec["vertex_ids"] = [int(i) for i in np.asarray(vertex_ids).ravel()]
    if face_ids is not None:
        spec["face_ids"] = [int(i) for i in np.asarray(face_ids).ravel()]
    if barycentric is not None:
        spec["barycentric"] = np.asarray(barycentric, dtype=np.float64).tolist()
    if names is not None:
        spec["names"] = [str(n) for n in names]
    if "vertex_ids" not in spec and "face_ids" not in spec:
        raise ValueError("a marker layout needs vertex_ids, or face_ids with barycentric")
    return spec


def create_fit(
    model,
    layout: dict,
    gamma: float = 1.0,
    level: str = "coarse",
    max_rounds: int = 12,
    tracking_radius: float | None = None,
) -> Call:
    body = {
        "model_id": getattr(model, "id", model),
        "layout": layout,
        "gamma": float(gamma),
        "level": level,
        "max_rounds": int(max_rounds),
    }
    if tracking_radius is not None:
        body["tracking_radius"] = float(tracking_radius)
    return Call("POST", "/v1/fits", lambda r: FitSession.from_json(r.json()), json=body)


def get_fit(session) -> Call:
    return Call("GET", f"/v1/fits/{ref(session)}", lambda r: FitSession.from_json(r.json()))


def list_fits(model=None) -> Call:
    params = {"model_id": getattr(model, "id", model)} if model is not None else None
    return Call(
        "GET", "/v1/fits", lambda r: [FitSession.from_json(s) for s in r.json()["sessions"]], params
    )


def delete_fit(session) -> Call:
    return Call("DELETE", f"/v1/fits/{ref(session)}", _none)


def fit_frames(session, frames) -> Call:
    """A batch (F, L, 3), fitted in order."""
    x = np.asarray(frames, dtype=np.float64)
    if x.ndim != 3 or x.shape[-1] != 3:
        raise InvalidInput(f"frames must be (F, L, 3), got shape {x.shape}", code="client_check")
    parse = lambda r: [FrameFit.from_json(f) for f in r.json()["frames"]]  # noqa: E731
    return Call("POST", f"/v1/fits/{ref(session)}/frames", parse, json={"frames": x.tolist()})


def fit_recording(session, path: PathLike, units: str = "m") -> Call:
    """A recorded marker file (.c3d, .csv, .npy) fitted as a job; answers the job id."""
    return Call(
        "POST",
        f"/v1/fits/{ref(session)}/recording",
        lambda r: r.json()["job_id"],
        files=[file_part(path, "file")],
        data={"units": units},
    )


def sequence(session, fmt: str = "json") -> Call:
    sid = getattr(session, "id", session)
    if fmt == "npz":
        parse = lambda r: FitSequence.from_npz(r.content, sid)  # noqa: E731
    elif fmt == "json":
        parse = lambda r: FitSequence.from_json(r.json())  # noqa: E731
    else:
        raise ValueError(f"format must be json or npz, got {fmt!r}")
    return Call("GET", f"/v1/fits/{ref(session)}/sequence", parse, {"format": fmt})


def _marker_frames(r: httpx.Response) -> np.ndarray:
    """(F, L, 3) float64, NaN for a missing marker or a frame stored without its markers."""
    frames = r.json()["markers"]
    L = max((len(f) for f in frames if f is not None), default=0)
    out = np.full((len(frames), L, 3), np.nan)
    for k, frame in enumerate(frames):
        for i, row in enumerate(frame or ()):
            if row is not None:
                out[k, i] = row
    return out


def marker_frames(session, start: int = 0, stop: int | None = None) -> Call:
    params = {"start": int(start)}
    if stop is not None:
        params["stop"] = int(stop)
    return Call("GET", f"/v1/fits/{ref(session)}/markers", _marker_frames, params)


def sequence_file(session) -> Call:
    return Call("GET", f"/v1/fits/{ref(session)}/sequence", _bytes, {"format": "npz"})


def played_frames(
    session,
    start: int = 0,
    stop: int | None = None,
    level: str = "full",
    tolerance: float | None = None,
    dtype: str = "float32",
) -> Call:
    params = {"start": int(start), "level": level, "dtype": dtype}
    if stop is not None:
        params["stop"] = int(stop)
    if tolerance is not None:
        params["tolerance"] = float(tolerance)
    parse = lambda r: PlayedFrames.from_bytes(r.content)  # noqa: E731
    return Call("GET", f"/v1/fits/{ref(session)}/frames", parse, params)


def frame_mesh(session, k: int, level: str = "full") -> Call:
    params = {"format": "json", "level": level}
    return Call("GET", f"/v1/fits/{ref(session)}/frames/{int(k)}/mesh", _mesh, params)
