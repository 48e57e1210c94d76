r"""Streams answered at once: every frame on the current linearisation, exact fits beside it.

A tracking `Fitter` fits a frame beyond its tracking radius exactly before it answers, so a stream
stalls for the 1-2 s of an exact fit there. A `StreamFitter` does not wait (after its first frame):

- Each frame is answered at once, in order, on the linearisation at the last exact frame
  (`tracking.py`). A step that leaves C^J is shortened to |beta|_1 = 0.99.
- A frame within the tracking radius stands as it is (`tracked`).
- A frame beyond the radius is answered on the linearisation all the same, flagged `provisional`,
  and queued for an exact fit, started from its tracked step.
- The first such frame while no reference is being fitted becomes the next reference. Its exact
  fit (and the linearisation at it) runs in the fitter's worker thread, and the frames answered
  once it is done are tracked on its linearisation.
- The other provisional frames are fitted exactly whenever the worker has no reference to fit,
  in frame order, each warm-started from the frame before where the worker fitted that one
  (a tracked step far from its linearisation is a poor start; docs/design.md).

Each exact fit of a provisional frame replaces its answer: `on_refined(index, frame)` is called
in the worker thread with the exact fit, or, where every retry of that fit failed, with the first
answer flagged `refit_failed` instead of `provisional`.

The first frame is fitted exactly before it is answered, as is any frame where there is no
linearisation to answer on (the last exact fit fell back to the mean, or the linearised system
cannot be solved for the frame's markers).

One worker thread runs the exact fits, one at a time. A solve releases the interpreter in its
compiled kernels and sparse factorisations, so answers go on beside it (measured in
docs/design.md, "Streams answered at once").
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..errors import ParameterError, ShellPGAError, SolverError
from .fitting import ExactStart, FitOptions, Fitter, FrameFit, check_markers


@dataclass(eq=False)
class _ExactJob:
    """One exact fit for the worker: frame `index` (markers x), from `start` (None: from the
    last reference, or cold). `reference`: its linearisation answers the frames after it.
    `first`: the frame's first answer (None for a frame answered only once fitted)."""

    index: int
    markers: np.ndarray = field(repr=False)
    allow_missing: bool
    start: ExactStart | None = field(repr=False)
    reference: bool
    first: FrameFit | None = field(repr=False)
    done: threading.Event = field(default_factory=threading.Event, repr=False)
    fit: FrameFit | None = field(default=None, repr=False)
    error: Exception | None = None
    state: tuple | None = field(default=None, repr=False)  # the exact fitter's, after the fit


class StreamFitter:
    """Frames answered at once, exact fits beside them (see the module docstring).

    model, layout, options: as `Fitter`'s; options.tracking must be on (its radius says which
    answers stand). on_refined(index, frame): called in the worker thread when a provisional
    frame's exact fit is done (or failed); on_exact(index): called in the worker thread before
    each exact fit starts. What either raises is kept in `callback_error`, and the worker goes
    on."""

    def __init__(
        self,
        model,
        layout,
        options: FitOptions = FitOptions(tracking=True),
        on_refined: Callable[[int, FrameFit], None] | None = None,
        on_exact: Callable[[int], None] | None = None,
    ):
        if not options.tracking:
            raise ParameterError("a StreamFitter answers on the linearisation: options.tracking")
        self._answers = Fitter(model, layout, options)  # answers only: tracked, never exact
        self._exact = Fitter(self._answers.space, layout, options)  # the worker's
        self.on_refined, self.on_exact = on_refined, on_exact
        self.callback_error: Exception | None = None
        self.frames = 0  # frames answered so far
        self._cond = threading.Condition()
        self._reference: _ExactJob | None = None  # queued, running, or done and not adopted
        self._refits: deque[_ExactJob] = deque()
        self._running: _ExactJob | None = None
        self._closed = False
        self._thread: threading.Thread | None = None

    @property
    def space(self):
        return self._answers.space

    @property
    def layout(self):
        return self._answers.layout

    @property
    def L(self) -> int:
        return self._answers.L

    @property
    def options(self) -> FitOptions:
        return self._answers.options

    @property
    def B_fine(self):
        """(L, M) marker matrix on the input mesh (`Fitter.B_fine`)."""
        return self._answers.B_fine

    def assess(self, frame: FrameFit) -> FrameFit:
        """`frame` with the answers' degenerate-fit flags (`Fitter.assess`)."""
        return self._answers.assess(frame)

    @property
    def pending(self) -> int:
        """Provisional frames whose exact fit is not done yet (queued or running)."""
        with self._cond:  # the running job is the reference or was taken off the refits
            jobs = {*self._refits, self._reference, self._running} - {None}
            return sum(1 for j in jobs if j.first is not None and not j.done.is_set())

    # --- answering ------------------------------------------------------------------------------

    def answer(self, markers, allow_missing: bool = False, index: int | None = None) -> FrameFit:
        """The next frame's first answer. NaN markers are missing samples with `allow_missing`.
        index: the frame's index, which on_refined reports (default `frames`, the frames
        answered so far; a caller that numbers frames itself, e.g. a session resumed after a
        restart, passes its own). Raises what an exact fit raises only for a frame that is
        fitted exactly before it is answered."""
        x, _ = check_markers(markers, self.L, allow_missing)
        index = self.frames if index is None else int(index)
        self._adopt_reference()
        frame = self._track(index, x, allow_missing)
        if frame is None and self._reference is not None:
            # nothing to answer on, but a reference on the way: its linearisation may serve
            self._reference.done.wait()
            self._adopt_reference()
            frame = self._track(index, x, allow_missing)
        if frame is None:
            job = _ExactJob(index, x, allow_missing, None, True, None)
            self._queue(job)
            job.done.wait()
            self._adopt_reference()
            if job.error is not None:
                raise job.error
            frame = job.fit
        self.frames = index + 1
        return frame

    def _track(self, index: int, x: np.ndarray, allow_missing: bool) -> FrameFit | None:
        """Frame `index` on the current linearisation (None where there is none, or its system
        cannot be solved for these markers); beyond the radius, flagged and queued."""
        try:
            answer = self._answers.track(x, allow_missing)
        except SolverError:
            return None
        if answer.within:
            return answer.frame
        why = (
            f"answered on the linearisation at an earlier frame, beyond its radius (it moved "
            f"the model shape by {answer.move:.3g} of the bounding-box diagonal, the radius is "
            f"{self.options.tracking_radius:g}"
            + ("; the step left C^J and was shortened" if answer.outside else "")
            + "): an exact fit of the frame replaces it"
        )
        self._queue(_ExactJob(index, x, allow_missing, answer.start, False, answer.frame))
        return answer.frame.noted([("provisional", why)])

    def _queue(self, job: _ExactJob) -> None:
        """The job to the worker: as the next reference when none is on the way (a frame
        fitted before it is answered always is), else behind the other refits."""
        with self._cond:
            if self._closed:
                raise ParameterError("the stream fitter is closed")
            if self._reference is None:
                job.reference = True
                self._reference = job
            else:
                self._refits.append(job)
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._work, name="shellpga-exact-fits", daemon=True
                )
                self._thread.start()
            self._cond.notify_all()

    def _adopt_reference(self) -> None:
        """Answer on the linearisation of the reference fitted last, once it is done."""
        with self._cond:
            job = self._reference
            if job is None or not job.done.is_set():
                return
            self._reference = None
        if job.state is not None:
            self._answers.continue_from(job.state)

    # --- the worker -----------------------------------------------------------------------------

    def _next_job(self) -> _ExactJob | None:
        with self._cond:
            while True:
                if self._closed:
                    return None
                ref = self._reference
                if ref is not None and ref.fit is None and ref.error is None:
                    if ref is not self._running:
                        self._running = ref
                        return ref
                if self._refits:
                    self._running = self._refits.popleft()
                    return self._running
                self._cond.wait()

    def _work(self) -> None:
        last = None  # the frame the worker fitted last, if that fit succeeded
        while (job := self._next_job()) is not None:
            try:
                last = self._run(job, last)
            finally:  # whatever happened, nobody waits on it for ever
                with self._cond:
                    self._running = None
                    job.done.set()
                    self._cond.notify_all()

    def _run(self, job: _ExactJob, last: int | None) -> int | None:
        """Fit the job exactly and report it; the index of the frame fitted (None: failed)."""
        chain = last is not None and last == job.index - 1  # in order: from the frame before
        start = None if chain else job.start
        try:
            if start is None and not chain:
                self._exact.reset()  # nothing to start from: cold
            if self.on_exact is not None:
                self._call(self.on_exact, job.index)
            job.fit = self._exact.fit_with_retries(
                job.markers,
                job.allow_missing,
                start=start,
                track=False,
                linearise=job.reference,
            )
            last = job.index
            if job.reference:
                job.state = self._exact.warm_state()
        except Exception as exc:  # noqa: BLE001 (a failed refit keeps the first answer)
            job.error, last = exc, None
        if job.first is not None and self.on_refined is not None:  # reported before it is done
            self._call(lambda: self.on_refined(job.index, self._refined(job)))
        return last

    def _call(self, callback, *args) -> None:
        try:
            callback(*args)
        except Exception as exc:  # noqa: BLE001 (the caller's; the worker goes on)
            self.callback_error = exc

    @staticmethod
    def _refined(job: _ExactJob) -> FrameFit:
        """The frame to replace a provisional answer with: its exact fit, or its first answer
        flagged `refit_failed`."""
        if job.fit is not None:
            return job.fit
        what = str(job.error) if isinstance(job.error, ShellPGAError) else repr(job.error)
        why = f"answered on the linearisation beyond its radius; its exact fit failed ({what})"
        return job.first.noted([("refit_failed", why)])

    # --- waiting and closing --------------------------------------------------------------------

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until every exact fit queued so far is done and reported to on_refined; whether
        they are (False: timed out, or closed first)."""

        def idle():
            ref = self._reference
            return self._closed or (
                self._running is None and not self._refits and (ref is None or ref.done.is_set())
            )

        with self._cond:
            return self._cond.wait_for(idle, timeout) and not self._closed

    def close(self, wait: bool = False) -> None:
        """Drop the exact fits not started (a frame waiting on one gets ParameterError); one
        that is running finishes (a solve cannot be interrupted) and is still reported to
        on_refined. wait: until the worker has ended."""
        with self._cond:
            self._closed = True
            dropped = [*self._refits, self._reference]
            self._refits.clear()
            for job in dropped:
                if job is not None and job is not self._running and not job.done.is_set():
                    job.error = ParameterError("the stream fitter was closed before this fit")
                    job.done.set()
            self._cond.notify_all()
            thread = self._thread
        if wait and thread is not None:
            thread.join()
