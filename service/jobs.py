"""Background jobs: a bounded pool of worker threads, every state change persisted.

A job is a row of the jobs table plus, while this process owns it, a live entry in memory (the
freshest state, which the REST and event-stream routes read). Kinds are registered with a runner
`runner(ctx) -> result dict` at start-up: the model build (`builds.register`) is kind "build",
a recorded marker file's fit (`recordings.register`) kind "fit_file".

States: queued -> running -> succeeded | failed | cancelled (queued -> cancelled directly).
`ctx.progress(stage, fraction)` records progress (the stage and a fraction in [0, 1]); it persists
to the database at most every `persist_interval` seconds (and on every stage change) and notifies
event-stream subscribers every time. It is also where a job stops: after `cancel(job_id)` it
raises `JobCancelled`, during shutdown `JobInterrupted`; core's `build_model` lets an exception
from its progress callback abort the build, so a cancel takes effect at the build's next progress
report (seconds apart on small models).

Restart. At start `recover()` looks at the jobs left queued or running by the previous process
(a crash or SIGKILL leaves them so; a clean shutdown re-queues what it interrupts):
  - a cancel was requested: cancelled;
  - resumable kind (builds are: parameters and dataset are persisted), resume_jobs on, and the job
    has been started fewer than `max_attempts` times: queued again and run from the start (builds
    have no checkpoints); its `attempts` counts the starts, so a job that crashes the server is
    not resumed forever;
  - otherwise: failed, with the reason ("the server restarted while the job was running ...").
No job stays "running" across a restart.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from shellpga.api.schemas import TERMINAL_STATES, JobState
from shellpga.core.errors import ShellPGAError
from sqlalchemy import func, select

from .db import Database, JobRow, utcnow
from .errors import Conflict, NotFound, core_error_status
from .metrics import Metrics
from .store import new_id

log = logging.getLogger("shellpga.service.jobs")


class JobCancelled(Exception):
    """Raised from `JobContext.progress` after the job was cancelled."""


class JobInterrupted(Exception):
    """Raised from `JobContext.progress` while the server shuts down; the job is re-queued."""


class JobContext:
    """What a runner gets: the job's id, kind and parameters, and the progress callback."""

    def __init__(self, manager: JobManager, info: dict):
        self._manager = manager
        self.job_id: str = info["id"]
        self.kind: str = info["kind"]
        self.params: dict = info["params"]
        self.dataset_id: str | None = info["dataset_id"]
        self.source: str = info["source"]
        self.attempt: int = info["attempts"]

    def check(self) -> None:
        """Raise JobCancelled / JobInterrupted if the job should stop now."""
        self._manager._check(self.job_id)

    def progress(self, stage: str, fraction: float) -> None:
        """Record progress (`fraction` of the whole job in [0, 1]); may raise (see `check`)."""
        self._manager._check(self.job_id)
        self._manager._progress(self.job_id, str(stage), float(fraction))


Runner = Callable[[JobContext], dict]


@dataclass
class _Kind:
    runner: Runner
    resumable: bool


@dataclass
class _Live:
    info: dict
    cancel: threading.Event = field(default_factory=threading.Event)
    persisted_at: float = 0.0
    persisted_stage: str = ""


def job_info(row: JobRow) -> dict:
    """The `api.schemas.JobInfo` fields of a row."""
    return {
        "id": row.id,
        "kind": row.kind,
        "state": row.state,
        "stage": row.stage,
        "progress": min(max(float(row.progress or 0.0), 0.0), 1.0),
        "model_id": row.model_id,
        "error": row.error,
        "dataset_id": row.dataset_id,
        "params": dict(row.params or {}),
        "result": row.result,
        "cancel_requested": bool(row.cancel_requested),
        "attempts": int(row.attempts or 0),
        "source": row.source,
        "created": row.created,
        "started": row.started,
        "finished": row.finished,
        "updated": row.updated,
    }


class JobManager:
    def __init__(
        self,
        db: Database,
        metrics: Metrics,
        *,
        workers: int = 1,
        resume: bool = True,
        max_attempts: int = 2,
        persist_interval: float = 0.5,
    ):
        self.db = db
        self.metrics = metrics
        self.workers = int(workers)
        self.resume = resume
        self.max_attempts = int(max_attempts)
        self.persist_interval = persist_interval
        self._kinds: dict[str, _Kind] = {}
        self._live: dict[str, _Live] = {}
        self._subscribers: dict[str, list[Callable[[dict], None]]] = {}
        self._lock = threading.RLock()
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._threads: list[threading.Thread] = []
        self._stopping = threading.Event()
        metrics.watch_jobs(self.counts)

    # --- set-up ---------------------------------------------------------------------------------

    def register(self, kind: str, runner: Runner, *, resumable: bool = True) -> None:
        """Declare a job kind. `resumable`: may be started again from its persisted parameters
        after a restart interrupted it."""
        self._kinds[kind] = _Kind(runner, resumable)

    def start(self) -> None:
        for i in range(self.workers):
            t = threading.Thread(target=self._work, name=f"shellpga-job-{i}", daemon=True)
            t.start()
            self._threads.append(t)

    def recover(self) -> dict[str, int]:
        """Settle the jobs a previous process left queued or running (see the module doc)."""
        summary = {"resumed": 0, "failed": 0, "cancelled": 0}
        requeue: list[str] = []
        now = utcnow()
        with self.db.session() as s:
            rows = s.scalars(
                select(JobRow)
                .where(JobRow.state.in_([JobState.queued.value, JobState.running.value]))
                .order_by(JobRow.created)
            ).all()
            for row in rows:
                kind = self._kinds.get(row.kind)
                was = row.state
                if row.cancel_requested:
                    row.state, row.error = JobState.cancelled.value, "cancelled (by request)"
                    row.finished = now
                    summary["cancelled"] += 1
                elif kind is None or not kind.resumable or not self.resume:
                    row.state = JobState.failed.value
                    row.error = f"the server restarted while the job was {was}; submit it again"
                    row.finished = now
                    summary["failed"] += 1
                elif was == JobState.running.value and row.attempts >= self.max_attempts:
                    row.state = JobState.failed.value
                    row.error = (
                        f"the server restarted while the job was running, {row.attempts} times "
                        f"(at most {self.max_attempts} starts); not resumed again"
                    )
                    row.finished = now
                    summary["failed"] += 1
                else:
                    row.state = JobState.queued.value
                    row.stage = (
                        "queued (resumed after a server restart)"
                        if was == JobState.running.value
                        else "queued"
                    )
                    row.progress = 0.0
                    requeue.append(row.id)
                    summary["resumed"] += 1
                row.updated = now
                if row.state in (JobState.failed.value, JobState.cancelled.value):
                    self.metrics.jobs_finished.labels(row.kind, row.state).inc()
            s.commit()
            for row in rows:
                if row.id in requeue:
                    with self._lock:
                        self._live[row.id] = _Live(job_info(row))
        for job_id in requeue:
            self._queue.put(job_id)
        if any(summary.values()):
            log.info("jobs after restart: %s", summary)
        return summary

    def shutdown(self, grace: float = 10.0) -> None:
        """Stop the workers: running jobs are interrupted at their next progress report and
        re-queued (resumed at the next start); after `grace` seconds the rest are re-queued in
        the database as they are, and their threads (daemons) end with the process."""
        self._stopping.set()
        for _ in self._threads:
            self._queue.put(None)
        deadline = time.monotonic() + grace
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        with self._lock:
            stuck = [j for j, live in self._live.items() if live.info["state"] == "running"]
        if stuck:
            with self.db.session() as s:
                for job_id in stuck:
                    row = s.get(JobRow, job_id)
                    if row is not None and row.state == JobState.running.value:
                        self._requeue_row(row)
                s.commit()
            log.warning(
                "shutdown: %d job(s) still running, re-queued for the next start", len(stuck)
            )

    def _requeue_row(self, row: JobRow) -> None:
        row.state = JobState.queued.value
        row.stage = "interrupted by a shutdown; resumes at the next start"
        row.progress = 0.0
        row.attempts = max(0, (row.attempts or 0) - 1)  # a clean stop is not a failed start
        row.updated = utcnow()

    # --- the API --------------------------------------------------------------------------------

    def submit(
        self, kind: str, params: dict, *, dataset_id: str | None = None, source: str = "api"
    ) -> dict:
        """Queue a job; returns its info (state queued)."""
        if kind not in self._kinds:
            raise ValueError(f"unknown job kind {kind!r}")
        now = utcnow()
        row = JobRow(
            id=new_id(),
            kind=kind,
            state=JobState.queued.value,
            stage="queued",
            progress=0.0,
            params=params,
            dataset_id=dataset_id,
            source=source,
            attempts=0,
            cancel_requested=False,
            created=now,
            updated=now,
        )
        with self.db.session() as s:
            s.add(row)
            s.commit()
            info = job_info(row)
        with self._lock:
            self._live[row.id] = _Live(dict(info))
        self._queue.put(row.id)
        return info

    def get(self, job_id: str) -> dict:
        with self._lock:
            live = self._live.get(job_id)
            if live is not None:
                return dict(live.info)
        with self.db.session() as s:
            row = s.get(JobRow, job_id)
            if row is None:
                raise NotFound(f"no job with id {job_id}")
            return job_info(row)

    def list(self, *, state: str | None = None, kind: str | None = None, limit: int = 100) -> list:
        with self.db.session() as s:
            q = select(JobRow).order_by(JobRow.created.desc()).limit(limit)
            if state:
                q = q.where(JobRow.state == state)
            if kind:
                q = q.where(JobRow.kind == kind)
            infos = [job_info(r) for r in s.scalars(q)]
        with self._lock:
            return [dict(self._live[i["id"]].info) if i["id"] in self._live else i for i in infos]

    def counts(self) -> dict[tuple[str, str], int]:
        with self.db.session() as s:
            rows = s.execute(
                select(JobRow.kind, JobRow.state, func.count()).group_by(JobRow.kind, JobRow.state)
            ).all()
        return {(kind, state): int(n) for kind, state, n in rows}

    def active(self, *, dataset_id: str | None = None) -> list[str]:
        """Ids of the queued or running jobs (of a dataset)."""
        with self.db.session() as s:
            q = select(JobRow.id).where(
                JobRow.state.in_([JobState.queued.value, JobState.running.value])
            )
            if dataset_id is not None:
                q = q.where(JobRow.dataset_id == dataset_id)
            return list(s.scalars(q))

    def cancel(self, job_id: str) -> tuple[dict, bool]:
        """Cancel a job: (info, done). A queued job is cancelled at once (done True); a running
        one is asked to stop (done False: it stops at its next progress report). Conflict for a
        job that has already ended."""
        with self._lock:
            with self.db.session() as s:
                row = s.get(JobRow, job_id)
                if row is None:
                    raise NotFound(f"no job with id {job_id}")
                if row.state in {st.value for st in TERMINAL_STATES}:
                    raise Conflict(f"job {job_id} has already {row.state}; nothing to cancel")
                now = utcnow()
                row.cancel_requested = True
                row.updated = now
                done = row.state == JobState.queued.value
                if done:
                    row.state = JobState.cancelled.value
                    row.stage = "cancelled"
                    row.error = "cancelled before it started"
                    row.finished = now
                s.commit()
                info = job_info(row)
            live = self._live.get(job_id)
            if live is not None:
                live.cancel.set()
                if done:
                    self._live.pop(job_id, None)
                else:
                    live.info.update(cancel_requested=True, updated=info["updated"])
                    info = dict(live.info)
        if done:
            self.metrics.jobs_finished.labels(info["kind"], JobState.cancelled.value).inc()
        self._notify(job_id, info)
        return info, done

    def subscribe(self, job_id: str, callback: Callable[[dict], None]) -> Callable[[], None]:
        """Call `callback(info)` (from a worker thread) on every change of the job; returns the
        function that unsubscribes."""
        with self._lock:
            self._subscribers.setdefault(job_id, []).append(callback)

        def unsubscribe():
            with self._lock:
                subs = self._subscribers.get(job_id, [])
                if callback in subs:
                    subs.remove(callback)
                if not subs:
                    self._subscribers.pop(job_id, None)

        return unsubscribe

    # --- inside the workers ---------------------------------------------------------------------

    def _notify(self, job_id: str, info: dict) -> None:
        with self._lock:
            subs = list(self._subscribers.get(job_id, ()))
        for callback in subs:
            try:
                callback(dict(info))
            except Exception:  # a subscriber's failure is its own
                log.exception("job event subscriber failed")

    def _check(self, job_id: str) -> None:
        with self._lock:
            live = self._live.get(job_id)
        if live is not None and live.cancel.is_set():
            raise JobCancelled()
        if self._stopping.is_set():
            raise JobInterrupted()

    def _progress(self, job_id: str, stage: str, fraction: float) -> None:
        fraction = min(max(fraction, 0.0), 1.0)
        now = time.monotonic()
        with self._lock:
            live = self._live.get(job_id)
            if live is None:
                return
            live.info.update(stage=stage, progress=fraction, updated=utcnow())
            info = dict(live.info)
            persist = (
                stage != live.persisted_stage or now - live.persisted_at >= self.persist_interval
            )
            if persist:
                live.persisted_at, live.persisted_stage = now, stage
        if persist:
            with self.db.session() as s:
                row = s.get(JobRow, job_id)
                if row is not None and row.state == JobState.running.value:
                    row.stage, row.progress, row.updated = stage, fraction, info["updated"]
                    s.commit()
        self._notify(job_id, info)

    def _work(self) -> None:
        while True:
            job_id = self._queue.get()
            if job_id is None:
                return
            try:
                self._run(job_id)
            except Exception:  # pragma: no cover (the runner's errors are handled in _run)
                log.exception("job %s: unexpected failure in the job runner", job_id)

    def _run(self, job_id: str) -> None:
        with self._lock:
            if self._stopping.is_set():
                return  # stays queued: resumed at the next start
            with self.db.session() as s:
                row = s.get(JobRow, job_id)
                if row is None or row.state != JobState.queued.value:
                    self._live.pop(job_id, None)
                    return  # cancelled while queued
                now = utcnow()
                row.state = JobState.running.value
                row.stage = "starting"
                row.progress = 0.0
                row.attempts = (row.attempts or 0) + 1
                row.started = now
                row.updated = now
                s.commit()
                info = job_info(row)
            live = self._live.setdefault(job_id, _Live(info))
            live.info = dict(info)
            live.persisted_at, live.persisted_stage = time.monotonic(), "starting"
            kind = self._kinds.get(info["kind"])
        self._notify(job_id, info)
        ctx = JobContext(self, info)
        try:
            if kind is None:
                raise RuntimeError(f"no runner registered for job kind {info['kind']!r}")
            result = kind.runner(ctx) or {}
        except JobCancelled:
            self._finish(job_id, JobState.cancelled, error="cancelled by request")
        except JobInterrupted:
            with self.db.session() as s:
                row = s.get(JobRow, job_id)
                if row is not None:
                    self._requeue_row(row)
                    s.commit()
            with self._lock:
                self._live.pop(job_id, None)
            log.info("job %s interrupted by the shutdown; re-queued", job_id)
        except ShellPGAError as exc:
            _, _, detail = core_error_status(exc)
            self._finish(job_id, JobState.failed, error=detail)
        except Exception as exc:
            log.exception("job %s (%s) failed", job_id, info["kind"])
            self._finish(
                job_id,
                JobState.failed,
                error=f"internal error ({type(exc).__name__}); the server log has the details",
            )
        else:
            self._finish(job_id, JobState.succeeded, result=result)

    def _finish(self, job_id: str, state: JobState, *, error: str | None = None, result=None):
        now = utcnow()
        with self._lock:
            with self.db.session() as s:
                row = s.get(JobRow, job_id)
                if row is None:  # deleted meanwhile
                    self._live.pop(job_id, None)
                    return
                row.state = state.value
                row.finished = now
                row.updated = now
                row.error = error
                if state is JobState.succeeded:
                    row.progress = 1.0
                    row.stage = "done"
                    row.result = result
                    row.model_id = (result or {}).get("model_id")
                elif job_id in self._live:  # where it stopped (the row may lag behind)
                    live = self._live[job_id].info
                    row.stage, row.progress = live["stage"], live["progress"]
                s.commit()
                info = job_info(row)
            self._live.pop(job_id, None)
        self.metrics.jobs_finished.labels(info["kind"], state.value).inc()
        self._notify(job_id, info)
