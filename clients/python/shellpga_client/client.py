"""`Client`: the synchronous client of a shellpga server (REST on httpx, fit streams over
WebSocket or gRPC). Every refusal or failure of the server is raised as a `ShellPGAError`
subclass carrying the server's message (see `errors.py`)."""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np

from . import calls
from .calls import Call
from .errors import JobFailed, NotFound, Overloaded, ShellPGAError, Timeout, Unavailable
from .frames import FrameStream
from .meshes import Mesh, PathLike, to_trimesh_if
from .progress import EventParser, Progress, ProgressArg, job_of_event
from .results import (
    Dataset,
    EditResult,
    FitSession,
    FrameFit,
    Job,
    Model,
    Projection,
    Sequence,
)
from .ws_stream import stream_frames, ws_url

DEFAULT_URL = "http://127.0.0.1:8000"
#: How long a job's event stream may stay silent (the server sends keep-alives every 15 s).
EVENTS_READ_TIMEOUT = 60.0


#: The environment variable that names the default gRPC target ("host:port") of every client.
GRPC_TARGET_ENV = "SHELLPGA_GRPC_TARGET"


def default_grpc_target(base_url: str) -> str:
    """$SHELLPGA_GRPC_TARGET when set, else the server's host with the default gRPC port (50051)."""
    from .grpc_client import DEFAULT_GRPC_PORT

    if os.environ.get(GRPC_TARGET_ENV):
        return os.environ[GRPC_TARGET_ENV]

    host = urlsplit(base_url).hostname or "127.0.0.1"
    host = f"[{host}]" if ":" in host else host
    return f"{host}:{DEFAULT_GRPC_PORT}"


def auth_headers(api_key: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {api_key}"} if api_key else {}


def job_outcome(job: Job) -> Job:
    """`job` if it succeeded; `JobFailed` with its reason if it failed or was cancelled."""
    if job.state != "succeeded":
        raise JobFailed(f"job {job.id} {job.state}: {job.error or 'no reason given'}", job=job)
    return job


def transport_error(exc: httpx.HTTPError) -> ShellPGAError:
    if isinstance(exc, httpx.TimeoutException):
        return Timeout(f"the server did not answer in time ({type(exc).__name__})", code="timeout")
    return Unavailable(f"cannot reach the server: {exc}", code="unavailable")


class Client:
    """A shellpga server at `base_url`; `api_key` is sent as `Authorization: Bearer <key>`
    (REST, WebSocket) and as gRPC metadata; `grpc_target` ("host:port") defaults to
    $SHELLPGA_GRPC_TARGET, else the server's host on port 50051. A REST call the server refuses
    as overloaded (every solve slot taken; the call was not started) is sent again after its
    Retry-After, at most `overload_retries` times, then raises `Overloaded`. Use as a context
    manager, or `close()`."""

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        api_key: str | None = None,
        grpc_target: str | None = None,
        timeout: float = 120.0,
        transport: httpx.BaseTransport | None = None,
        overload_retries: int = 2,
    ):
        self.base_url = base_url.rstrip("/")
        self.overload_retries = overload_retries
        self.api_key = api_key
        self.grpc_target = grpc_target or default_grpc_target(self.base_url)
        self.timeout = timeout
        self._http = httpx.Client(
            base_url=self.base_url,
            headers=auth_headers(api_key),
            timeout=timeout,
            transport=transport,
        )
        self._grpc = None

    # --- plumbing --------------------------------------------------------------------------

    def _send(self, call: Call) -> Any:
        for attempt in itertools.count():
            try:
                r = self._http.request(call.method, call.path, **call.request_kwargs())
            except httpx.HTTPError as exc:
                raise transport_error(exc) from None
            try:
                return call.parse(calls.check(r))
            except Overloaded as exc:
                if attempt >= self.overload_retries:
                    raise
                time.sleep(calls.retry_delay(exc))

    @property
    def grpc(self):
        """The `GrpcClient` on `grpc_target` (opened at first use, with the same key)."""
        if self._grpc is None:
            from .grpc_client import GrpcClient

            self._grpc = GrpcClient(self.grpc_target, self.api_key, self.timeout)
        return self._grpc

    def close(self) -> None:
        self._http.close()
        if self._grpc is not None:
            self._grpc.close()
            self._grpc = None

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- health ----------------------------------------------------------------------------

    def health(self) -> dict:
        return self._send(calls.health())

    def ready(self) -> dict:
        """/readyz: status ("ready", or "degraded" with the reasons in "degraded", e.g. while the
        demo model is built), models loaded, jobs by state, the demo's state, whether keys are
        required. A server still starting answers 503 (`ServerError`)."""
        return self._send(calls.ready())

    # --- datasets --------------------------------------------------------------------------

    def upload_dataset(
        self,
        files: Iterable[PathLike] | None = None,
        *,
        vertices=None,
        faces=None,
        name: str | None = None,
    ) -> Dataset:
        """Mesh files sharing one connectivity (ply, obj, off, stl, .gz; or one .npz), or
        arrays: vertices (n, M, 3) and faces (F, 3)."""
        files = None if files is None else list(files)
        return self._send(calls.upload_dataset(files, vertices, faces, name))

    def list_datasets(self) -> list[Dataset]:
        return self._send(calls.list_datasets())

    def get_dataset(self, dataset) -> Dataset:
        return self._send(calls.get_dataset(dataset))

    def dataset_mesh(self, dataset, i: int, as_trimesh: bool = False):
        return to_trimesh_if(self._send(calls.dataset_mesh(dataset, i)), as_trimesh)

    def download_dataset_mesh(
        self, dataset, i: int, path: PathLike, format: str | None = None
    ) -> Path:
        """A dataset's i-th mesh as a mesh file (format from the suffix unless given: ply, obj,
        off, stl, glb); e.g. the demo's tubes: `download_dataset_mesh("demo-tubes", 3, "t.ply")`."""
        p = Path(path)
        fmt = format or p.suffix.lstrip(".").lower() or "ply"
        url = f"/v1/datasets/{calls.ref(dataset)}/meshes/{int(i)}"
        p.write_bytes(self._send(calls.mesh_file(url, fmt)))
        return p

    def delete_dataset(self, dataset) -> None:
        self._send(calls.delete_dataset(dataset))

    # --- jobs ------------------------------------------------------------------------------

    def get_job(self, job) -> Job:
        return self._send(calls.get_job(job))

    def list_jobs(self) -> list[Job]:
        return self._send(calls.list_jobs())

    def cancel_job(self, job) -> Job:
        return self._send(calls.cancel_job(job))

    def wait_job(
        self,
        job,
        timeout: float | None = None,
        progress: ProgressArg = True,
        poll_interval: float = 0.5,
        events: bool = True,
    ) -> Job:
        """Wait until the job ends, following its Server-Sent Events (or polling GET /v1/jobs/
        {id} when `events` is false or the stream breaks); every state seen goes to `progress`.
        Returns the succeeded job; raises `JobFailed` (failed, cancelled) or `Timeout`."""
        job_id = getattr(job, "id", job)
        deadline = None if timeout is None else time.monotonic() + timeout
        reporter = Progress(progress, "job")
        try:
            final = self._follow_events(job_id, reporter, deadline) if events else None
            while final is None:
                info = self.get_job(job_id)
                reporter.update(info)
                if info.done:
                    final = info
                    break
                if deadline is not None and time.monotonic() > deadline:
                    raise Timeout(f"job {job_id} still {info.state} after {timeout} s")
                time.sleep(poll_interval)
        finally:
            reporter.close()
        return job_outcome(final)

    def _follow_events(self, job_id: str, reporter: Progress, deadline) -> Job | None:
        """The final job from the event stream, or None when the stream broke off."""
        parser = EventParser()
        read = EVENTS_READ_TIMEOUT
        path = f"/v1/jobs/{calls.ref(job_id)}/events"
        try:
            with self._http.stream(
                "GET", path, timeout=httpx.Timeout(self.timeout, read=read)
            ) as r:
                if not r.is_success:
                    r.read()
                    calls.check(r)
                for line in r.iter_lines():
                    got = job_of_event(parser.feed(line))
                    if got is not None:
                        reporter.update(got[0])
                        if got[1]:
                            return got[0]
                    if deadline is not None and time.monotonic() > deadline:
                        raise Timeout(f"job {job_id} not finished after the timeout")
        except httpx.HTTPError:
            return None  # fall back to polling
        return None

    # --- models ----------------------------------------------------------------------------

    def build_model(
        self,
        dataset,
        *,
        K: int = 4,
        J: int | None = None,
        coarse_vertices: int | None = 1000,
        name: str | None = None,
        wait: bool = True,
        progress: ProgressArg = True,
        timeout: float | None = None,
        **params: Any,
    ) -> Model | Job:
        """Build a model from a dataset as a job (`params`: variance, mu, lam, eta,
        fine_relaxation, modes_by, max_iter, tol). With `wait` (default) follow its progress and return
        the `Model`; else return the queued `Job` at once."""
        body = {"K": K, "J": J, "coarse_vertices": coarse_vertices, "name": name, **params}
        body = {k: v for k, v in body.items() if v is not None or k == "coarse_vertices"}
        job_id = self._send(calls.build_model(dataset, **body))
        if not wait:
            return self.get_job(job_id)
        job = self.wait_job(job_id, timeout=timeout, progress=progress)
        return self.get_model(job.model_id)

    def list_models(self) -> list[Model]:
        return self._send(calls.list_models())

    def get_model(self, model) -> Model:
        """Metadata (eigenvalues, compactness, parameters, build stats) by id or unique name."""
        return self._send(calls.get_model(model))

    def delete_model(self, model, force: bool = False) -> None:
        self._send(calls.delete_model(model, force))

    def download_model(self, model, path: PathLike | None = None) -> bytes:
        """The .spga file's bytes (also written to `path` when given)."""
        data = self._send(calls.model_file(model))
        if path is not None:
            Path(path).write_bytes(data)
        return data

    def upload_model(self, file: PathLike | bytes, filename: str | None = None) -> Model:
        """Upload a .spga file (a path or its bytes); its id is its content digest."""
        if isinstance(file, bytes | bytearray):
            return self._send(calls.upload_model(bytes(file), filename or "model.spga"))
        p = Path(file)
        return self._send(calls.upload_model(p.read_bytes(), filename or p.name))

    def mean(self, model, as_trimesh: bool = False):
        """The mean shape as a `Mesh` (or a trimesh object)."""
        return to_trimesh_if(self._send(calls.mean(model)), as_trimesh)

    def variation(self, model, j: int, t: float = 1.0, as_trimesh: bool = False):
        """The shape at t along the j-th principal geodesic (t = 1: p_j, -1: p_-j, 0: mean)."""
        return to_trimesh_if(self._send(calls.variation(model, j, t)), as_trimesh)

    def download_mean(self, model, path: PathLike, format: str | None = None) -> Path:
        """The mean as a mesh file (format from the suffix unless given: ply, obj, off, stl, glb)."""
        p = Path(path)
        fmt = format or p.suffix.lstrip(".").lower() or "ply"
        p.write_bytes(self._send(calls.mesh_file(f"/v1/models/{calls.ref(model)}/mean", fmt)))
        return p

    # --- projection, reconstruction, editing -----------------------------------------------

    def project(
        self,
        model,
        vertices=None,
        *,
        file: PathLike | None = None,
        return_mesh: bool = False,
        metric: str = "energy",
    ) -> Projection:
        """Project a shape, vertices (M, 3) in the model's vertex order or a mesh file; metric
        'vertex' minimises the vertex distance instead of W (the server's `?metric=`)."""
        return self._send(calls.project(model, vertices, file, return_mesh, metric))

    def reconstruct(
        self, model, alpha, rho: float = 1.0, level: str = "full", as_trimesh: bool = False
    ):
        """The mesh named by (alpha, rho), in the model's frame."""
        return to_trimesh_if(self._send(calls.reconstruct(model, alpha, rho, level)), as_trimesh)

    def edit(self, model, handle_ids, handle_positions, level: str = "full") -> EditResult:
        """The shape nearest the model that meets the handles (vertex ids -> positions)."""
        return self._send(calls.edit(model, handle_ids, handle_positions, level))

    # --- fit sessions ----------------------------------------------------------------------

    def create_fit(
        self,
        model,
        *,
        vertex_ids=None,
        face_ids=None,
        barycentric=None,
        names=None,
        gamma: float = 1.0,
        level: str = "coarse",
        max_rounds: int = 12,
        tracking_radius: float | None = None,
    ) -> FitSession:
        """A fit session: markers at `vertex_ids`, or on `face_ids` at `barycentric` weights;
        `tracking_radius` (coarse level): every frame after the first is answered at once on the
        linearisation at the last exact frame (milliseconds); a frame that moves the model shape
        by more than this times its bounding-box diagonal is answered `provisional` and fitted
        exactly beside the stream, its stored frame replaced (`wait_fit_final`)."""
        layout = calls.layout_spec(vertex_ids, face_ids, barycentric, names)
        return self._send(
            calls.create_fit(model, layout, gamma, level, max_rounds, tracking_radius)
        )

    def get_fit(self, session) -> FitSession:
        return self._send(calls.get_fit(session))

    def wait_fit_final(
        self, session, timeout: float | None = None, poll_interval: float = 0.5
    ) -> FitSession:
        """Wait until no stored frame of the session is provisional (every exact fit of the
        frames answered beyond the tracking radius is stored); raises `Timeout`."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not (info := self.get_fit(session)).final:
            if deadline is not None and time.monotonic() > deadline:
                raise Timeout(
                    f"fit session {info.id}: {info.provisional_frames} frame(s) still "
                    f"provisional after {timeout} s"
                )
            time.sleep(poll_interval)
        return info

    def list_fits(self, model=None) -> list[FitSession]:
        return self._send(calls.list_fits(model))

    def delete_fit(self, session) -> None:
        self._send(calls.delete_fit(session))

    def fit_frames(self, session, frames) -> list[FrameFit]:
        """Fit a batch (F, L, 3) in one request, in order (checked as a whole first)."""
        return self._send(calls.fit_frames(session, frames))

    def fit_recording(
        self,
        session,
        path: PathLike,
        units: str = "m",
        wait: bool = True,
        progress: ProgressArg = True,
    ) -> Job:
        """Fit a recorded file (.c3d, .csv, .npy) as a job; with `wait`, until it ends."""
        job_id = self._send(calls.fit_recording(session, path, units))
        return self.wait_job(job_id, progress=progress) if wait else self.get_job(job_id)

    def stream(
        self, session, frames: Iterable[Any], protocol: str = "websocket", **options: Any
    ) -> FrameStream:
        """Stream frames into a session over "websocket" or "grpc" (see `stream_websocket`,
        `stream_grpc`); an iterator of `FrameFit`."""
        if protocol == "websocket":
            return self.stream_websocket(session, frames, **options)
        if protocol == "grpc":
            return self.stream_grpc(frames, session=session, **options)
        raise ValueError(f"protocol must be 'websocket' or 'grpc', got {protocol!r}")

    def stream_websocket(
        self,
        session,
        frames: Iterable[Any],
        window: int = 1,
        reply_timeout: float | None = 300.0,
        ping_interval: float | None = 20.0,
        ping_timeout: float | None = 20.0,
    ) -> FrameStream:
        """Frames ((L, 3) each) over the session's WebSocket; one `FrameFit` per frame, in
        order; a bad frame raises its typed exception. `window`: frames in flight;
        `ping_interval`, `ping_timeout`: the connection's keepalive (seconds; None: off)."""
        info = self.get_fit(session)  # typed 401/404 before the handshake; L for the encoding
        url = ws_url(self.base_url, info.id)
        results = stream_frames(
            url,
            auth_headers(self.api_key),
            frames,
            info.markers,
            window=window,
            open_timeout=min(self.timeout, 60.0),
            reply_timeout=reply_timeout,
            authorized=True,
            ping_interval=ping_interval,
            ping_timeout=ping_timeout,
        )
        return FrameStream(info.id, results)

    def stream_grpc(
        self,
        frames: Iterable[Any],
        session=None,
        model=None,
        *,
        vertex_ids=None,
        face_ids=None,
        barycentric=None,
        names=None,
        gamma: float | None = None,
        level: str = "coarse",
        max_rounds: int | None = None,
        tracking_radius: float | None = None,
        return_vertices: bool = False,
        allow_missing: bool = False,
    ) -> FrameStream:
        """Frames over gRPC `FitStream`: into an existing `session`, or a new session on `model`
        with a marker layout. `.session_id` of the result names it (retrievable over REST)."""
        layout = None
        if model is not None:
            layout = calls.layout_spec(vertex_ids, face_ids, barycentric, names)
        return self.grpc.fit_stream(
            frames,
            session=session,
            model=model,
            layout=layout,
            gamma=gamma,
            level=level,
            max_rounds=max_rounds,
            tracking_radius=tracking_radius,
            return_vertices=return_vertices,
            allow_missing=allow_missing,
        )

    def sequence(self, session, format: str = "json") -> Sequence:
        """The session's compressed sequence, read from JSON or from the .npz file."""
        return self._send(calls.sequence(session, format))

    def markers(self, session, start: int = 0, stop: int | None = None) -> np.ndarray:
        """The marker frames the session received, start..stop - 1: (F, L, 3), NaN for a
        missing marker (and for every marker of a frame stored before markers were kept)."""
        return self._send(calls.marker_frames(session, start, stop))

    def download_sequence(self, session, path: PathLike) -> Path:
        """The session's sequence as an .npz file (`shellpga reconstruct` reads it)."""
        p = Path(path)
        p.write_bytes(self._send(calls.sequence_file(session)))
        return p

    def play_frames(
        self,
        session,
        start: int = 0,
        stop: int | None = None,
        level: str = "full",
        tolerance: float | None = None,
        dtype: str = "float32",
    ):
        """Frames start..stop - 1 as arrays (`PlayedFrames`): keyframes solved exactly, the
        frames between interpolated to `tolerance` of the bounding-box diagonal (server default
        1e-3; 0: every frame exact), each with its flag and estimated error."""
        return self._send(calls.played_frames(session, start, stop, level, tolerance, dtype))

    def frame_mesh(self, session, k: int, level: str = "full", as_trimesh: bool = False):
        """Frame k reconstructed and placed on its markers, as a `Mesh` (or trimesh object)."""
        return to_trimesh_if(self._send(calls.frame_mesh(session, k, level)), as_trimesh)

    def model_exists(self, model) -> bool:
        try:
            self.get_model(model)
        except NotFound:
            return False
        return True


__all__ = ["Client", "Mesh", "DEFAULT_URL"]
