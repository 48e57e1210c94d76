"""Model builds as jobs (kind "build"), and the demo model.

`POST /v1/models` checks everything it can before queueing (the request's types and ranges,
`BuildOptions`, the dataset's size against J), so a bad parameter is a 422 at once, never a
failed job. The runner loads the dataset from the store, runs `shellpga.core.build_model` with
the job's progress callback (cancel = the callback raising), stores the model under its digest
and loads it into the registry.

Cluster. With `Settings.dask_address` (SHELLPGA_DASK_ADDRESS) set, a build's independent tasks
run on that Dask cluster (`core.dask_executor`): one connection, made at the first build and
shared by every build after it (the workers keep their compiled kernels), remade when it has
dropped. The job's cancel check goes with each build's executor, so a cancel cancels the round's
futures at once instead of at the next progress report; an unreachable or stalled cluster fails
the job with an `ExecutorError` saying so.

Demo. With `Settings.demo` on, the first start stores a dataset of five generated tubes
(`shellpga.core.demo_tubes`, no third-party meshes) and queues a build of it (K = 2, J = 2, 120
coarse vertices; the first time mostly JAX compilation, minutes on a loaded two-core machine, 517 s
at load 9 with a cold cache on 2026-12-21; about a second in a process with the kernels
compiled), named "demo-tubes": the server answers at once and
`GET /v1/jobs` shows the build. It is built once: a later start queues it again only when no demo
model exists and no demo job is queued, running or succeeded (so a deleted demo stays deleted).
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
from shellpga.api.schemas import BuildRequest, JobState
from shellpga.core import (
    DEMO_GRID,
    DEMO_TUBES,
    BuildOptions,
    NewtonOptions,
    build_model,
    tube_faces,
    tube_vertices,
)
from shellpga.core.errors import MeshError, ParameterError
from sqlalchemy import select

from .catalog import register_model
from .db import DatasetRow, JobRow, ModelRow, utcnow
from .jobs import JobContext
from .store import new_id

log = logging.getLogger("shellpga.service")

KIND = "build"

DEMO_NAME = "demo-tubes"
DEMO_BUILD = {"K": 2, "J": 2, "coarse_vertices": 120}


def build_options(params: dict) -> BuildOptions:
    """`BuildOptions` of a build job's parameters (raises ParameterError)."""
    coarse = params.get("coarse_vertices")
    return BuildOptions(
        K=params["K"],
        J=params.get("J"),
        variance=params.get("variance"),
        coarse_vertices=None if coarse in (None, 0) else coarse,
        mu=params["mu"],
        lam=params["lam"],
        eta=params["eta"],
        length_scale=params.get("length_scale"),
        newton=NewtonOptions(tol=params["tol"], max_iter=params["max_iter"]),
        fine_relaxation=bool(params.get("fine_relaxation", False)),
        modes_by=params.get("modes_by", "energy"),
        name=params.get("name") or "model",
    )


def validate_build(request: BuildRequest, dataset: DatasetRow) -> dict:
    """The job parameters of a build request on `dataset`; ParameterError names what is wrong."""
    params = request.model_dump()
    params["dataset_id"] = dataset.id  # the request may name it
    params["name"] = params.get("name") or dataset.name
    build_options(params)  # BuildOptions checks K, J, variance, coarse_vertices, Newton options
    if dataset.n < 2:
        raise ParameterError(
            f"dataset {dataset.id} holds {dataset.n} mesh; a model needs at least 2"
        )
    if request.J is not None and request.J > dataset.n - 1:
        raise ParameterError(
            f"J must be an integer in [1, {dataset.n - 1}] for a dataset of {dataset.n} meshes "
            f"(n - 1 principal variations at most), got {request.J}"
        )
    return params


class ClusterLink:
    """The service's connection to the Dask cluster at `address` (None: builds run in-process)."""

    def __init__(self, address: str | None):
        self.address = address
        self._executor = None
        self._lock = threading.Lock()

    def executor(self, check):
        """A `DaskExecutor` on the shared connection with the job's cancel `check`, or None."""
        if not self.address:
            return None
        with self._lock:
            if self._executor is None or not self._executor.running:
                from shellpga.core import DaskExecutor

                if self._executor is not None:  # dropped: free its client (and local cluster)
                    self._close_quietly()
                self._executor = DaskExecutor.connect(self.address)
                log.info("build jobs run on the Dask cluster %s", self.address)
            return self._executor.with_check(check)

    def _close_quietly(self) -> None:
        try:
            self._executor.close()
        except Exception:  # a connection already gone may fail to close: nothing to keep
            log.warning("closing the Dask connection to %s failed", self.address, exc_info=True)
        self._executor = None

    def close(self) -> None:
        """Close the shared connection (the service's shutdown); a later build reconnects."""
        with self._lock:
            if self._executor is not None:
                self._close_quietly()


def make_runner(services, cluster: ClusterLink):
    """The runner of build jobs, bound to the app's services, its tasks run through `cluster`."""

    def run(ctx: JobContext) -> dict:
        params = ctx.params
        options = build_options(params)
        ctx.progress("loading", 0.0)
        try:
            shapes, faces = services.store.load_dataset(ctx.dataset_id)
        except (FileNotFoundError, ValueError, TypeError):
            raise MeshError(f"dataset {ctx.dataset_id} is no longer stored") from None
        start = time.perf_counter()
        executor = cluster.executor(ctx.check)
        model = build_model(shapes, faces, options, executor=executor, progress=ctx.progress)
        seconds = time.perf_counter() - start
        ctx.check()  # a cancel during the last stage still counts
        source = "demo" if ctx.source == "demo" else "build"
        row = register_model(
            services, model, source=source, dataset_id=ctx.dataset_id, job_id=ctx.job_id
        )
        services.metrics.build_seconds.observe(seconds)
        log.info("job %s: built model %s (%s) in %.1f s", ctx.job_id, row.id, row.name, seconds)
        return {"model_id": row.id, "seconds": seconds}

    return run


def register(services) -> None:
    """Register the runner of build jobs (resumable: a build restarts from its dataset)."""
    services.jobs.register(KIND, make_runner(services, services.cluster), resumable=True)


# --- the demo ------------------------------------------------------------------------------------


def demo_shapes() -> tuple[np.ndarray, np.ndarray]:
    faces = tube_faces(*DEMO_GRID)
    shapes = np.stack([tube_vertices(*DEMO_GRID, bend=b, twist=t) for b, t in DEMO_TUBES])
    return shapes, faces


def demo_status(services) -> dict:
    """{"state": off | ready | building | failed | absent, "model_id", "job_id"}."""
    if not services.settings.demo:
        return {"state": "off"}
    with services.db.session() as s:
        model = s.scalars(
            select(ModelRow).where(ModelRow.source == "demo").order_by(ModelRow.created)
        ).first()
        job = s.scalars(
            select(JobRow).where(JobRow.source == "demo").order_by(JobRow.created.desc())
        ).first()
    job_id = job.id if job is not None else None
    if model is not None:
        return {"state": "ready", "model_id": model.id, "job_id": job_id}
    if job is not None and job.state in (JobState.queued.value, JobState.running.value):
        return {"state": "building", "job_id": job_id}
    if job is not None and job.state in (JobState.failed.value, JobState.cancelled.value):
        return {"state": "failed", "job_id": job_id}
    return {"state": "absent", "job_id": job_id}


def ensure_demo(services) -> str | None:
    """Queue the demo build if it is due (see the module docstring); returns the job id."""
    if not services.settings.demo:
        return None
    with services.db.session() as s:
        if s.scalars(select(ModelRow.id).where(ModelRow.source == "demo")).first():
            return None
        due = s.scalars(
            select(JobRow.id).where(
                JobRow.source == "demo",
                JobRow.state.in_(
                    [JobState.queued.value, JobState.running.value, JobState.succeeded.value]
                ),
            )
        ).first()
        if due:
            return None
        dataset = s.scalars(select(DatasetRow).where(DatasetRow.source == "demo")).first()
        dataset_id = dataset.id if dataset is not None else None
    if dataset_id is None:
        shapes, faces = demo_shapes()
        dataset_id = new_id()
        size, sha = services.store.put_dataset(
            dataset_id, shapes, faces, [f"tube_{i}" for i in range(len(shapes))]
        )
        with services.db.session() as s:
            s.add(
                DatasetRow(
                    id=dataset_id,
                    name=DEMO_NAME,
                    n=int(shapes.shape[0]),
                    vertices=int(shapes.shape[1]),
                    faces=int(faces.shape[0]),
                    files=[f"tube_{i}" for i in range(len(shapes))],
                    source="demo",
                    bytes=size,
                    sha256=sha,
                    created=utcnow(),
                )
            )
            s.commit()
    with services.db.session() as s:
        dataset = s.get(DatasetRow, dataset_id)
        params = validate_build(
            BuildRequest(dataset_id=dataset_id, name=DEMO_NAME, **DEMO_BUILD), dataset
        )
    info = services.jobs.submit(KIND, params, dataset_id=dataset_id, source="demo")
    log.info("demo model: build queued as job %s", info["id"])
    return info["id"]
