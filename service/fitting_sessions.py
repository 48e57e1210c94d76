"""Fit sessions in memory and in the database: one fitter and one lock per session.

A session is a row of `fit_sessions` (model, marker layout, gamma, level, frame count); every
frame it fits is a row of `fit_frames`, written (and committed) as soon as the frame is computed
and before its result is sent, so a restart loses no frame a client was told about.

In memory each session has a `Live` entry, made on first use: its fitter (which holds the warm
start of the next frame) and a lock. A session with a tracking radius answers on a
`shellpga.core.StreamFitter`: every frame at once on the current linearisation, the exact fits
in the fitter's worker thread. A frame answered beyond the radius is stored flagged
`provisional`, and its row is replaced in place by its exact fit when that is done
(`_store_refined`, in the worker thread; a second lock orders that write after the frame's first
one). A session without one fits every frame exactly with a `shellpga.core.Fitter`.
`fit(session_id, frames, transport)` runs in a worker thread (the routes call it through
`run_in_threadpool`) and holds the session's lock for the whole call, so the frames of one
session are fitted one after another in the order they came (the next index is the stored frame
count, read under the lock), while other sessions and requests go on in other threads. After a restart the entry is rebuilt from the row: the fitter
starts cold and the frame indices continue after the stored ones.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from shellpga.api.schemas import FrameResult
from shellpga.core import (
    DEGENERATE_FLAGS,
    FALLBACK_FLAGS,
    PROVISIONAL_FLAGS,
    FitOptions,
    FittedSequence,
    Fitter,
    FrameFit,
    MarkerLayout,
    StreamFitter,
    check_markers,
    rigid_alignment,
)
from shellpga.core.errors import ShellPGAError
from sqlalchemy import String, cast, delete, func, select

from .db import FitFrameRow, FitSessionRow, utcnow
from .errors import NotFound
from .ids import check_id
from .store import new_id

if TYPE_CHECKING:
    from .deps import Services

log = logging.getLogger("shellpga.service.fits")


def frame_result(row: FitFrameRow) -> FrameResult:
    """A stored frame as the wire's `FrameResult` (REST, WebSocket and gRPC map from it)."""
    flags = list(row.flags or [])
    return FrameResult(
        frame=row.frame_index,
        alpha=list(row.alpha),
        rho=row.rho,
        marker_rms=row.marker_rms,
        fit_rms=row.fit_rms,
        fit_residual=row.fit_residual,
        rounds=row.rounds,
        tracked=row.rounds == 0,  # only a tracked frame runs no alternation round
        seconds=row.seconds,
        rigid=row.rigid,
        fallback=any(f in FALLBACK_FLAGS for f in flags),
        degenerate=any(f in DEGENERATE_FLAGS for f in flags),
        provisional=any(f in PROVISIONAL_FLAGS for f in flags),
        flags=flags,
        message=row.message or "",
    )


def forced_mean(fitter: Fitter | StreamFitter, x: np.ndarray, f: FrameFit) -> FrameFit:
    """TEST ONLY (`Settings.test_fallback_frames`): frame `f` as if its projection had fallen
    back to the mean: alpha 0, rho 1, the mean placed rigidly onto the markers, flagged "mean"
    (and assessed by the fitter, as any frame)."""
    present = np.all(np.isfinite(x), axis=1)
    points = (fitter.B_fine @ fitter.space.model.mean)[present]
    R, b = rigid_alignment(points, x[present])
    rigid = np.eye(4)
    rigid[:3, :3], rigid[:3, 3] = R, b
    rms = float(np.sqrt(np.mean(np.sum((points @ R.T + b - x[present]) ** 2, axis=1))))
    mean = dataclasses.replace(
        f,
        alpha=np.zeros_like(np.asarray(f.alpha, dtype=float)),
        rho=1.0,
        rigid=rigid,
        marker_rms=rms,
        fit_rms=rms,
        tracked=False,
        flags=(),
        message="",
    )
    why = "the projection fell back to the mean (forced by the test-only test_fallback_frames)"
    return fitter.assess(mean.noted([("mean", why)]))


def session_info(row: FitSessionRow) -> dict:
    """The `api.schemas.FitSessionInfo` fields of a session row."""
    layout = dict(row.layout)
    ids = layout.get("vertex_ids") or layout.get("face_ids") or []
    return {
        "id": row.id,
        "model_id": row.model_id,
        "layout": layout,
        "markers": len(ids),
        "gamma": row.gamma,
        "level": row.level,
        "max_rounds": int((row.options or {}).get("max_rounds", 12)),
        "tracking_radius": (row.options or {}).get("tracking_radius"),
        "state": row.state,
        "frames": row.frames,
        "stream": f"/v1/fits/{row.id}/stream",
        "created": row.created,
        "updated": row.updated,
    }


def fit_options(gamma: float, level: str, options: dict) -> FitOptions:
    """The FitOptions of a session, from its row's gamma, level and options (`max_rounds`,
    `tracking_radius`: None or absent for exact frames)."""
    radius = options.get("tracking_radius")
    return FitOptions(
        gamma=float(gamma),
        level=level,
        max_rounds=int(options.get("max_rounds", 12)),
        tracking=radius is not None,
        tracking_radius=float(radius) if radius is not None else FitOptions.tracking_radius,
    )


def make_fitter(
    services: Services, model_id: str, layout: dict, options: FitOptions, on_refined=None
) -> Fitter | StreamFitter:
    """The session's fitter on the loaded model: a StreamFitter with tracking (`on_refined` its
    callback), a Fitter without; the layout validated against the model's input mesh
    (MarkerError names an out-of-range id)."""
    space = services.registry.get(model_id)
    m = space.model
    marker_layout = MarkerLayout.from_json(layout).validate(m.vertices, m.faces)
    if not options.tracking:
        return Fitter(space, marker_layout, options)
    delay = services.settings.test_fit_delay_seconds  # test only: a slow exact solve
    slow = (lambda _: time.sleep(delay)) if delay else None
    return StreamFitter(space, marker_layout, options, on_refined=on_refined, on_exact=slow)


@dataclass
class Live:
    """A session in memory: its fitter (None until first used), the lock its frames are fitted
    under, the lock its frame rows are written under, the refinements that came before the
    frame's first answer was stored, and the generation of its fitter."""

    fitter: Fitter | StreamFitter | None
    lock: threading.Lock = field(default_factory=threading.Lock)
    rows: threading.Lock = field(default_factory=threading.Lock)
    early: dict = field(default_factory=dict)
    deleted: bool = False
    generation: int = 0  # of the fitter: the refits of a discarded one are not stored

    def close(self, wait: bool = False) -> None:
        """Stop its exact fits not started (wait: until the one running has ended)."""
        if isinstance(self.fitter, StreamFitter):
            self.fitter.close(wait)


class FitSessions:
    """The sessions of one app (`Services.fit_sessions`)."""

    def __init__(self, services: Services):
        self.services = services
        self._lock = threading.Lock()
        self._live: dict[str, Live] = {}

    # --- rows -----------------------------------------------------------------------------------

    def row(self, session_id: str) -> FitSessionRow:
        check_id(session_id, "fit session")
        with self.services.db.session() as s:
            row = s.get(FitSessionRow, session_id)
        if row is None:
            raise NotFound(f"no fit session with id {session_id}")
        return row

    def create(
        self,
        model_id: str,
        layout: dict,
        gamma: float,
        level: str,
        max_rounds: int,
        tracking_radius: float | None = None,
    ):
        """A new session (the model resolved, the layout validated, the Fitter built)."""
        entry = self.services.registry.entry(model_id)
        stored = {"max_rounds": int(max_rounds)}
        if tracking_radius is not None:
            stored["tracking_radius"] = float(tracking_radius)
        options = fit_options(gamma, level, stored)
        session_id = new_id()
        fitter = make_fitter(self.services, entry.id, layout, options, self._on_refined(session_id))
        now = utcnow()
        row = FitSessionRow(
            id=session_id,
            model_id=entry.id,
            layout=fitter.layout.to_json(),
            gamma=float(gamma),
            level=level,
            options={**stored, "markers": fitter.L},
            state="open",
            frames=0,
            created=now,
            updated=now,
        )
        with self.services.db.session() as s:
            s.add(row)
            s.commit()
        with self._lock:
            self._live[row.id] = Live(fitter)
        return row

    def delete(self, session_id: str) -> None:
        self.row(session_id)
        live = self._entry(session_id)
        with live.lock, live.rows:  # waits for a frame being fitted, and for a refit's write
            with self.services.db.session() as s:
                s.execute(delete(FitFrameRow).where(FitFrameRow.session_id == session_id))
                s.execute(delete(FitSessionRow).where(FitSessionRow.id == session_id))
                s.commit()
            live.deleted = True
            live.close()
            with self._lock:
                self._live.pop(session_id, None)
        self.services.playback_plans.forget(session_id)  # its keyframes went with its frames

    def close(self) -> None:
        """Stop every session's exact fits not yet started, and wait for those running (the
        server is stopping)."""
        with self._lock:
            entries = list(self._live.values())
        for live in entries:
            live.close()
        for live in entries:
            live.close(wait=True)

    def refits(self, session_id: str) -> int:
        """Provisional frames of the session whose exact fit is queued or running here."""
        with self._lock:
            live = self._live.get(session_id)
        fitter = live.fitter if live is not None else None
        return fitter.pending if isinstance(fitter, StreamFitter) else 0

    def drop_lost_refits(self) -> None:
        """At start-up: frames still provisional lost their exact fits with the process that
        ran them (their markers are not stored), so they are flagged `refit_failed`, keeping
        their first answers, and their sessions can become final."""
        with self.services.db.session() as s:
            rows = s.scalars(select(FitFrameRow).where(_provisional(FitFrameRow.flags))).all()
            for row in rows:
                flags = [c for c in (row.flags or []) if c != "provisional"]
                row.flags = [*flags, "refit_failed"]
                why = "its exact fit was lost when the server stopped; this is its first answer"
                row.message = f"{why}, which said: {row.message}" if row.message else why
            s.commit()
        if rows:
            log.warning(
                "%d provisional frame(s) lost their exact fits when the server stopped; flagged "
                "refit_failed",
                len(rows),
            )

    def provisional_frames(self, session_id: str) -> int:
        """Stored frames of the session still flagged provisional."""
        query = (
            select(func.count())
            .select_from(FitFrameRow)
            .where(FitFrameRow.session_id == session_id)
            .where(_provisional(FitFrameRow.flags))
        )
        with self.services.db.session() as s:
            return int(s.scalar(query))

    def info(self, row: FitSessionRow) -> dict:
        """The `api.schemas.FitSessionInfo` fields of a session: its row's, and how many of
        its frames are provisional (stored, and being fitted exactly here)."""
        provisional = self.provisional_frames(row.id)
        return {
            **session_info(row),
            "provisional_frames": provisional,
            "refitting": self.refits(row.id),
            "final": provisional == 0,
        }

    def frames(self, session_id: str) -> list[FitFrameRow]:
        with self.services.db.session() as s:
            return list(
                s.scalars(
                    select(FitFrameRow)
                    .where(FitFrameRow.session_id == session_id)
                    .order_by(FitFrameRow.frame_index)
                )
            )

    def marker_frames(self, session_id: str, start: int, stop: int) -> list[list | None]:
        """The stored marker frames start..stop - 1 (`markers_json` rows; None for a frame
        stored without them)."""
        with self.services.db.session() as s:
            rows = s.execute(
                select(FitFrameRow.frame_index, FitFrameRow.markers)
                .where(FitFrameRow.session_id == session_id)
                .where(FitFrameRow.frame_index >= start, FitFrameRow.frame_index < stop)
                .order_by(FitFrameRow.frame_index)
            ).all()
        return [markers for _, markers in rows]

    def frame(self, session_id: str, k: int) -> FitFrameRow:
        row = self.row(session_id)
        with self.services.db.session() as s:
            frame = s.get(FitFrameRow, (session_id, k))
        if frame is None:
            raise NotFound(f"fit session {session_id} has no frame {k} (it has {row.frames})")
        return frame

    def sequence(
        self, session_id: str, frames: list[FitFrameRow] | None = None
    ) -> tuple[FitSessionRow, FittedSequence]:
        """The session's frames (`frames`, else read here) as a core `FittedSequence`."""
        row = self.row(session_id)
        entry_name = ""
        try:
            entry_name = self.services.registry.entry(row.model_id).name
        except NotFound:
            pass
        seq = FittedSequence(
            model_id=row.model_id,
            model_name=entry_name,
            layout=MarkerLayout.from_json(row.layout),
            gamma=row.gamma,
            resolution=row.level,
            options={
                k: v
                for k, v in (row.options or {}).items()
                if k in ("max_rounds", "tracking_radius")
            },
        )
        for f in self.frames(session_id) if frames is None else frames:
            seq.append(
                f.alpha,
                f.rho,
                f.rigid,
                f.marker_rms,
                f.fit_residual or 0.0,
                f.seconds,
                tuple(f.flags or ()),
                f.message or "",
                tracked=f.rounds == 0,  # only a tracked answer runs no alternation round
            )
        return row, seq

    # --- fitting --------------------------------------------------------------------------------

    def _entry(self, session_id: str) -> Live:
        with self._lock:
            live = self._live.get(session_id)
            if live is None:
                live = self._live[session_id] = Live(None)
            return live

    @staticmethod
    def _fit_one(fitter: Fitter, x: np.ndarray, allow_missing: bool):
        """One frame, with core's retries (`Fitter.fit_with_retries`), each logged."""
        return fitter.fit_with_retries(x, allow_missing, on_retry=log.warning)

    def markers(self, session_id: str) -> int:
        """L of the session (from its row)."""
        return session_info(self.row(session_id))["markers"]

    def fit(
        self,
        session_id: str,
        frames: list[np.ndarray],
        transport: str,
        *,
        allow_missing: bool = False,
        check_first: bool = True,
        on_frame=None,
    ) -> list[FrameResult]:
        """Fit `frames` (each (L, 3)) in order as the session's next frames; each is stored as
        it is computed. Blocking: call from a worker thread. `check_first`: every frame is
        checked (shape, NaN, inf) before any is fitted, so a bad batch fits nothing.
        `on_frame(k, result)` after each stored frame (e.g. job progress; may raise to stop)."""
        metrics = self.services.metrics
        live = self._entry(session_id)
        with live.lock:
            if live.deleted:
                raise NotFound(f"fit session {session_id} was deleted")
            row = self.row(session_id)
            if live.fitter is None:  # first use since the start: rebuilt, cold
                try:
                    self.services.registry.entry(row.model_id)
                except NotFound:
                    raise NotFound(
                        f"the model {row.model_id} of fit session {session_id} is not loaded "
                        "(deleted?)"
                    ) from None
                options = fit_options(row.gamma, row.level, row.options or {})
                live.fitter = make_fitter(
                    self.services,
                    row.model_id,
                    row.layout,
                    options,
                    self._on_refined(session_id, live.generation),
                )
            fitter = live.fitter
            if check_first:
                for i, x in enumerate(frames):
                    try:
                        check_markers(x, fitter.L, allow_missing)
                    except ShellPGAError as exc:
                        if len(frames) == 1:
                            raise
                        raise type(exc)(f"frame {i}: {exc}") from None
            next_index = row.frames
            results = []
            settings = self.services.settings
            delay = settings.test_fit_delay_seconds  # both test only
            forced = {int(k) for k in settings.test_fallback_frames.split(",") if k.strip()}
            streaming = isinstance(fitter, StreamFitter)
            for i, x in enumerate(frames):
                if delay and not streaming:  # test only (Settings.test_fit_delay_seconds)
                    time.sleep(delay)  # a slow solve (a StreamFitter's exact fits sleep)
                try:
                    if streaming:  # the session's numbering: it survives restarts
                        f = fitter.answer(x, allow_missing, index=next_index + i)
                    else:
                        f = self._fit_one(fitter, x, allow_missing)
                except ShellPGAError as exc:
                    if not streaming:
                        fitter.reset()  # a failed frame leaves no warm start behind
                    if len(frames) == 1:
                        raise
                    raise type(exc)(
                        f"frame {i}: {exc} ({i} frame(s) of the batch fitted and stored)"
                    ) from None
                except BaseException:
                    if not streaming:
                        fitter.reset()
                    raise
                k = next_index + i
                if k in forced:
                    f = forced_mean(fitter, x, f)
                if f.fallback or f.degenerate:
                    log.warning("fit session %s: frame %d: %s", session_id, k, f.message)
                elif f.flags:  # provisional: a first answer, to be refined
                    log.debug("fit session %s: frame %d: %s", session_id, k, f.message)
                frame_row = FitFrameRow(session_id=session_id, frame_index=k)
                _write_frame(frame_row, f)
                frame_row.markers = markers_json(x)
                try:
                    with live.rows:
                        with self.services.db.session() as s:
                            s.add(frame_row)
                            session_row = s.get(FitSessionRow, session_id)
                            if session_row is None:
                                raise NotFound(f"fit session {session_id} was deleted")
                            session_row.frames = k + 1
                            session_row.updated = utcnow()
                            s.commit()
                        early = live.early.pop(k, None)
                except BaseException:
                    if streaming:  # frame k is not stored: its refit must not land on the next
                        with live.rows:  # frame k (the fitter is rebuilt, cold)
                            live.close()
                            live.fitter = None
                            live.early.clear()
                            live.generation += 1
                    raise
                if early is not None:  # its exact fit was done before this first answer was stored
                    self._on_refined(session_id, live.generation)(k, early)
                metrics.frames_fitted.labels(transport).inc()
                metrics.fit_seconds.labels(transport).observe(f.seconds)
                result = frame_result(frame_row)
                results.append(result)
                if on_frame is not None:
                    on_frame(i, result)
            return results

    # --- refinement ---------------------------------------------------------------------------

    def _on_refined(self, session_id: str, generation: int = 0):
        """The StreamFitter callback of a session's fitter of `generation`: a provisional
        frame's exact fit, stored."""

        def on_refined(k: int, f: FrameFit) -> None:
            try:
                self._store_refined(session_id, k, f, generation)
            except Exception:
                log.exception(
                    "fit session %s: frame %d: the exact fit could not be stored", session_id, k
                )

        return on_refined

    def _store_refined(self, session_id: str, k: int, f: FrameFit, generation: int) -> None:
        """Replace frame k's row by its exact fit `f` (kept for later when the frame's first
        answer is not stored yet; dropped when the session is gone, or the fitter of
        `generation` was discarded)."""
        with self._lock:
            live = self._live.get(session_id)
        if live is None:
            return
        with live.rows:
            if live.deleted or live.generation != generation:
                return
            with self.services.db.session() as s:
                row = s.get(FitFrameRow, (session_id, k))
                if row is None:
                    live.early[k] = f
                    return
                _write_frame(row, f)
                row.refined = True
                s.commit()
        if f.flags:
            log.warning("fit session %s: frame %d refined: %s", session_id, k, f.message)
        self.services.metrics.frames_refined.inc()


def _provisional(flags_column):
    """The SQL condition: a frame row's flags hold "provisional" (flags are a JSON list)."""
    return cast(flags_column, String).like('%"provisional"%')


def markers_json(x: np.ndarray) -> list:
    """An (L, 3) marker frame as stored: rows of floats, None for a missing (NaN) marker."""
    x = np.asarray(x, dtype=float)
    return [None if np.isnan(row).any() else row.tolist() for row in x]


def _write_frame(row: FitFrameRow, f: FrameFit) -> None:
    """The fit `f` into a frame row's columns."""
    row.alpha = np.asarray(f.alpha, dtype=float).tolist()
    row.rho = float(f.rho)
    row.rigid = np.asarray(f.rigid, dtype=float).tolist()
    row.marker_rms = float(f.marker_rms)
    row.fit_rms = float(f.fit_rms)
    row.fit_residual = float(f.fit_residual)
    row.rounds = int(f.rounds)
    row.seconds = float(f.seconds)
    row.flags = list(f.flags)
    row.message = f.message
