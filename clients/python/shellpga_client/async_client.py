"""`AsyncClient`: the REST calls of `Client` on httpx.AsyncClient (the same `calls`), waiting for
jobs by their event stream, and fit streams over WebSocket as `async for` iterators."""

from __future__ import annotations

import asyncio
import itertools
import time
from collections.abc import AsyncIterable, Iterable
from pathlib import Path
from typing import Any

import httpx

from . import calls
from .calls import Call
from .client import DEFAULT_URL, EVENTS_READ_TIMEOUT, auth_headers, job_outcome, transport_error
from .errors import Overloaded, Timeout
from .frames import AsyncFrameStream
from .meshes import PathLike, to_trimesh_if
from .progress import EventParser, Progress, ProgressArg, job_of_event
from .results import Dataset, EditResult, FitSession, FrameFit, Job, Model, Projection, Sequence
from .ws_stream import astream_frames, ws_url


class AsyncClient:
    """`Client` for asyncio: `async with AsyncClient(url, api_key) as c: await c.list_models()`."""

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        api_key: str | None = None,
        timeout: float = 120.0,
        transport: httpx.AsyncBaseTransport | None = None,
        overload_retries: int = 2,
    ):
        self.base_url = base_url.rstrip("/")
        self.overload_retries = overload_retries
        self.api_key = api_key
        self.timeout = timeout
        self._http = httpx.AsyncClient(
            base_url=self.base_url,
            headers=auth_headers(api_key),
            timeout=timeout,
            transport=transport,
        )

    async def _send(self, call: Call) -> Any:
        for attempt in itertools.count():
            try:
                r = await self._http.request(call.method, call.path, **call.request_kwargs())
            except httpx.HTTPError as exc:
                raise transport_error(exc) from None
            try:
                return call.parse(calls.check(r))
            except Overloaded as exc:
                if attempt >= self.overload_retries:
                    raise
                await asyncio.sleep(calls.retry_delay(exc))

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    # --- health, datasets, jobs -------------------------------------------------------------

    async def health(self) -> dict:
        return await self._send(calls.health())

    async def ready(self) -> dict:
        return await self._send(calls.ready())

    async def upload_dataset(
        self, files: Iterable[PathLike] | None = None, *, vertices=None, faces=None, name=None
    ) -> Dataset:
        files = None if files is None else list(files)
        return await self._send(calls.upload_dataset(files, vertices, faces, name))

    async def list_datasets(self) -> list[Dataset]:
        return await self._send(calls.list_datasets())

    async def get_dataset(self, dataset) -> Dataset:
        return await self._send(calls.get_dataset(dataset))

    async def delete_dataset(self, dataset) -> None:
        await self._send(calls.delete_dataset(dataset))

    async def get_job(self, job) -> Job:
        return await self._send(calls.get_job(job))

    async def list_jobs(self) -> list[Job]:
        return await self._send(calls.list_jobs())

    async def cancel_job(self, job) -> Job:
        return await self._send(calls.cancel_job(job))

    async def wait_job(
        self,
        job,
        timeout: float | None = None,
        progress: ProgressArg = None,
        poll_interval: float = 0.5,
        events: bool = True,
    ) -> Job:
        """As `Client.wait_job` (no bar by default: `progress=True` asks for one)."""
        job_id = getattr(job, "id", job)
        deadline = None if timeout is None else time.monotonic() + timeout
        reporter = Progress(progress, "job")
        try:
            final = await self._follow_events(job_id, reporter, deadline) if events else None
            while final is None:
                info = await self.get_job(job_id)
                reporter.update(info)
                if info.done:
                    final = info
                    break
                if deadline is not None and time.monotonic() > deadline:
                    raise Timeout(f"job {job_id} still {info.state} after {timeout} s")
                await asyncio.sleep(poll_interval)
        finally:
            reporter.close()
        return job_outcome(final)

    async def _follow_events(self, job_id: str, reporter: Progress, deadline) -> Job | None:
        parser = EventParser()
        path = f"/v1/jobs/{calls.ref(job_id)}/events"
        timeout = httpx.Timeout(self.timeout, read=EVENTS_READ_TIMEOUT)
        try:
            async with self._http.stream("GET", path, timeout=timeout) as r:
                if not r.is_success:
                    await r.aread()
                    calls.check(r)
                async for line in r.aiter_lines():
                    got = job_of_event(parser.feed(line))
                    if got is not None:
                        reporter.update(got[0])
                        if got[1]:
                            return got[0]
                    if deadline is not None and time.monotonic() > deadline:
                        raise Timeout(f"job {job_id} not finished after the timeout")
        except httpx.HTTPError:
            return None
        return None

    # --- models -----------------------------------------------------------------------------

    async def build_model(
        self,
        dataset,
        *,
        K: int = 4,
        J: int | None = None,
        coarse_vertices: int | None = 1000,
        name: str | None = None,
        wait: bool = True,
        progress: ProgressArg = None,
        timeout: float | None = None,
        **params: Any,
    ) -> Model | Job:
        body = {"K": K, "J": J, "coarse_vertices": coarse_vertices, "name": name, **params}
        body = {k: v for k, v in body.items() if v is not None or k == "coarse_vertices"}
        job_id = await self._send(calls.build_model(dataset, **body))
        if not wait:
            return await self.get_job(job_id)
        job = await self.wait_job(job_id, timeout=timeout, progress=progress)
        return await self.get_model(job.model_id)

    async def list_models(self) -> list[Model]:
        return await self._send(calls.list_models())

    async def get_model(self, model) -> Model:
        return await self._send(calls.get_model(model))

    async def delete_model(self, model, force: bool = False) -> None:
        await self._send(calls.delete_model(model, force))

    async def download_model(self, model, path: PathLike | None = None) -> bytes:
        data = await self._send(calls.model_file(model))
        if path is not None:
            Path(path).write_bytes(data)
        return data

    async def upload_model(self, file: PathLike | bytes, filename: str | None = None) -> Model:
        if isinstance(file, bytes | bytearray):
            return await self._send(calls.upload_model(bytes(file), filename or "model.spga"))
        p = Path(file)
        return await self._send(calls.upload_model(p.read_bytes(), filename or p.name))

    async def mean(self, model, as_trimesh: bool = False):
        return to_trimesh_if(await self._send(calls.mean(model)), as_trimesh)

    async def variation(self, model, j: int, t: float = 1.0, as_trimesh: bool = False):
        return to_trimesh_if(await self._send(calls.variation(model, j, t)), as_trimesh)

    async def project(
        self,
        model,
        vertices=None,
        *,
        file: PathLike | None = None,
        return_mesh: bool = False,
        metric: str = "energy",
    ) -> Projection:
        return await self._send(calls.project(model, vertices, file, return_mesh, metric))

    async def reconstruct(
        self, model, alpha, rho: float = 1.0, level: str = "full", as_trimesh: bool = False
    ):
        mesh = await self._send(calls.reconstruct(model, alpha, rho, level))
        return to_trimesh_if(mesh, as_trimesh)

    async def edit(self, model, handle_ids, handle_positions, level: str = "full") -> EditResult:
        return await self._send(calls.edit(model, handle_ids, handle_positions, level))

    # --- fit sessions -----------------------------------------------------------------------

    async def create_fit(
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
        layout = calls.layout_spec(vertex_ids, face_ids, barycentric, names)
        return await self._send(
            calls.create_fit(model, layout, gamma, level, max_rounds, tracking_radius)
        )

    async def get_fit(self, session) -> FitSession:
        return await self._send(calls.get_fit(session))

    async def wait_fit_final(
        self, session, timeout: float | None = None, poll_interval: float = 0.5
    ) -> FitSession:
        """As `ShellPGAClient.wait_fit_final`."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not (info := await self.get_fit(session)).final:
            if deadline is not None and time.monotonic() > deadline:
                raise Timeout(
                    f"fit session {info.id}: {info.provisional_frames} frame(s) still "
                    f"provisional after {timeout} s"
                )
            await asyncio.sleep(poll_interval)
        return info

    async def list_fits(self, model=None) -> list[FitSession]:
        return await self._send(calls.list_fits(model))

    async def delete_fit(self, session) -> None:
        await self._send(calls.delete_fit(session))

    async def fit_frames(self, session, frames) -> list[FrameFit]:
        return await self._send(calls.fit_frames(session, frames))

    async def stream_websocket(
        self,
        session,
        frames: Iterable[Any] | AsyncIterable[Any],
        window: int = 1,
        reply_timeout: float | None = 300.0,
        ping_interval: float | None = 20.0,
        ping_timeout: float | None = 20.0,
    ) -> AsyncFrameStream:
        """Frames over the session's WebSocket; `async for fit in await c.stream_websocket(...)`."""
        info = await self.get_fit(session)
        results = astream_frames(
            ws_url(self.base_url, info.id),
            auth_headers(self.api_key),
            frames,
            info.markers,
            window=window,
            open_timeout=min(self.timeout, 60.0),
            reply_timeout=reply_timeout,
            ping_interval=ping_interval,
            ping_timeout=ping_timeout,
        )
        return AsyncFrameStream(info.id, results)

    async def sequence(self, session, format: str = "json") -> Sequence:
        return await self._send(calls.sequence(session, format))

    async def markers(self, session, start: int = 0, stop: int | None = None):
        """`Client.markers`: (F, L, 3), NaN for a missing marker."""
        return await self._send(calls.marker_frames(session, start, stop))

    async def play_frames(
        self,
        session,
        start: int = 0,
        stop: int | None = None,
        level: str = "full",
        tolerance: float | None = None,
        dtype: str = "float32",
    ):
        """As `Client.play_frames`."""
        return await self._send(calls.played_frames(session, start, stop, level, tolerance, dtype))

    async def frame_mesh(self, session, k: int, level: str = "full", as_trimesh: bool = False):
        return to_trimesh_if(await self._send(calls.frame_mesh(session, k, level)), as_trimesh)
