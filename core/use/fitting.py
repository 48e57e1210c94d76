r"""Fitting a model to sparse markers (paper section 7, eq. 22), frame by frame.

For markers x (L, 3) at points X(s) = B s of the mesh (vertices or barycentric points of faces),

    s* = argmin_s  sum_l |X_l(s) - x_l|^2 + gamma W[s, P[s]],

by alternating (the paper's scheme): hold p = P[s] (rigidly placed onto s) and minimise over s
(Newton; the data term fixes the rigid motion, so no gauge), then project s again, until the
objective changes by less than `tol` (relative) or `max_rounds` is reached. What a frame keeps is
P[s*] as (alpha, rho) plus the rigid motion placing it on the markers: the compressed frame.

Levels. 'coarse' (the default, fast): s lives on the model's coarse mesh. A marker on the input
mesh is carried there through the prolongation's linear part (kept vertices are themselves, a
removed vertex its attachment point on a coarse face) plus an offset o_l, the prolongation's
local-frame detail, re-evaluated at the current s before every round:
X_l(s) ~= (B P_lin s)_l + o_l. 'full': s lives on the input mesh (slower).

A `Fitter` streams frames: each starts from the last frame's s and projection (warm start), which
converges to the same fixed point as a cold start in fewer rounds. With `tracking`, a frame close
to the last exactly fitted one is solved on that frame's linearised fixed point instead
(`tracking.py`: a few small products and one sparse solve; a new set of present markers also one
factorisation); a frame whose linearised model shape moves by more than `tracking_radius` (RMS,
relative to the bounding-box diagonal) from the reference's or leaves the polyhedron is fitted
exactly and becomes the new reference; a frame with gaps is tracked on its present markers
(fitted exactly, it becomes a reference whose missing markers sit where its fit puts them). A
reference keeps |beta|_1 <= 0.9 (`TRACKING_HEADROOM`): where the alternation ends closer to the
edge of C^J, it is continued at the scale that puts beta at 0.8.
Such an exact fit starts from the rejected linear step; if it fails from there, the frame is fitted
again from the reference's fit. `fit_with_retries` (used by `fit_frames` and the service) retries
a failed frame cold, then with a looser Newton tolerance.

Every frame says whether it can be trusted, as a projection does (`ProjectionStats`'
`fell_back_to_mean` and `message`): `FrameFit.flags` holds a code per reason and `message` the
reasons in words. Fallbacks (`sequence.FALLBACK_FLAGS`): the projection returned the mean
("mean"), the alternation stopped at max_rounds before converging ("not_converged"), the frame
was fitted again after a failed solve ("retried"), the exact fit from a tracked step failed and
restarted from the reference ("reference_restart"). Degenerate fits (`DEGENERATE_FLAGS`): a marker
RMS more than `DEGENERATE_RATIO` times the median of the fitter's last unflagged frames
("high_residual"), or the mean (alpha = 0, rho = 1) although the markers are not at it
("at_mean"); both only above `DEGENERATE_FLOOR` times the mean's bounding-box diagonal, so the
round-off of exact markers is never flagged.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..errors import MarkerError, MeshError, ParameterError, SequenceError, SolverError
from ..mesh.rigid import rigid_alignment
from ..model.model_space import ModelSpace, as_model_space
from ..model.polyhedron import alpha_from_coordinates
from ..solvers.anderson import Anderson
from ..solvers.newton import NewtonOptions
from .anchored_shape import AnchoredObjective, relax_anchored
from .projection import Projection, ProjectionOptions, apply_rigid, project, reconstruct
from .sequence import FittedSequence, FrameFlagged
from .tracking import FrameLinearisation

#: A tracking fit's reference frame keeps |beta|_1 at most this (room for steps outwards).
TRACKING_HEADROOM = 0.9
#: A frame whose marker RMS exceeds this times the typical one (the median of the last
#: `TYPICAL_FRAMES` unflagged frames, once there are `TYPICAL_MIN_FRAMES`) is flagged degenerate.
DEGENERATE_RATIO = 5.0
TYPICAL_FRAMES, TYPICAL_MIN_FRAMES = 32, 3
#: ... and only where that RMS exceeds this times the mean's bounding-box diagonal (also the
#: distance from the markers above which a fit at the mean is "at_mean").
DEGENERATE_FLOOR = 1e-3


@dataclass(frozen=True)
class FitOptions:
    """gamma: weight of W[s, P[s]] against the squared marker distances (eq. 22); level:
    'coarse' or 'full'; max_rounds, tol: the alternation's cap and its stopping rule (a round
    moves s by less than tol times the mesh's bounding-box diagonal, RMS over vertices);
    acceleration: depth of the Anderson acceleration of the alternation (0: plain);
    tracking, tracking_radius: solve warm frames on the last exact frame's linearisation while
    it moves the model shape by at most tracking_radius times the mean's bounding-box diagonal
    (RMS over vertices; module docstring; coarse level);
    projection, newton: the inner solvers."""

    gamma: float = 1.0
    level: str = "coarse"
    max_rounds: int = 12
    tol: float = 1e-4
    acceleration: int = 3
    tracking: bool = False
    tracking_radius: float = 0.01
    projection: ProjectionOptions = ProjectionOptions()
    newton: NewtonOptions = NewtonOptions(max_iter=200)

    def __post_init__(self):
        if not (np.isfinite(self.gamma) and self.gamma > 0):
            raise ParameterError(f"gamma must be a positive number, got {self.gamma}")
        if self.level not in ("coarse", "full"):
            raise ParameterError(f"level must be 'coarse' or 'full', got {self.level!r}")
        if int(self.max_rounds) != self.max_rounds or self.max_rounds < 1:
            raise ParameterError(f"max_rounds must be a positive integer, got {self.max_rounds}")
        if not (np.isfinite(self.tol) and self.tol > 0):
            raise ParameterError(f"tol must be a positive number, got {self.tol}")
        if not (np.isfinite(self.tracking_radius) and self.tracking_radius > 0):
            raise ParameterError(
                f"tracking_radius must be a positive number, got {self.tracking_radius}"
            )
        if self.tracking and self.projection.metric != "energy":
            raise ParameterError(
                "tracking linearises the projection in the energy metric; it cannot follow "
                f"projection metric {self.projection.metric!r}"
            )
        if int(self.acceleration) != self.acceleration or self.acceleration < 0:
            raise ParameterError(
                f"acceleration must be a non-negative integer, got {self.acceleration}"
            )


@dataclass
class FrameFit(FrameFlagged):
    """One fitted frame: alpha (2J), rho and rigid (4x4, model frame -> marker frame) name the
    reconstruction P[s]; mesh is that reconstruction at the input resolution, placed on the
    markers; marker_rms the RMS distance of its marker points to the markers; fit_rms the same
    for the fitted s (at the level solved); fit_residual W[s, P[s]] there. A tracked frame
    (`tracked`, rounds 0) has no projection: its mesh is the linearised P (`tracking.py`)."""

    alpha: np.ndarray
    rho: float
    rigid: np.ndarray
    marker_rms: float
    fit_rms: float
    fit_residual: float
    rounds: int
    seconds: float
    shape: np.ndarray = field(repr=False)
    mesh: np.ndarray = field(repr=False)
    projection: Projection | None = field(repr=False)
    tracked: bool = False
    flags: tuple[str, ...] = ()
    message: str = ""

    def noted(self, notes) -> FrameFit:
        """This frame with more (code, words) notes added to `flags` and `message`."""
        notes = [(c, w) for c, w in notes if c not in self.flags]
        if not notes:
            return self
        words = [self.message] if self.message else []
        return dataclasses.replace(
            self,
            flags=self.flags + tuple(c for c, _ in notes),
            message="; ".join(words + [w for _, w in notes]),
        )

    def as_dict(self) -> dict:
        return {
            "alpha": self.alpha.tolist(),
            "rho": self.rho,
            "marker_rms": self.marker_rms,
            "fit_rms": self.fit_rms,
            "fit_residual": self.fit_residual,
            "rounds": self.rounds,
            "seconds": self.seconds,
            "tracked": self.tracked,
            "fallback": self.fallback,
            "degenerate": self.degenerate,
            "provisional": self.provisional,
            "flags": list(self.flags),
            "message": self.message,
        }


@dataclass(frozen=True)
class ExactStart:
    """Where an exact fit of a tracked frame starts: its tracked s, and the reference frame's
    (s_r, P[s_r]), whose projection warm-starts the fit and from which it is fitted again if it
    fails from s."""

    shape: np.ndarray = field(repr=False)
    reference: tuple = field(repr=False)


@dataclass(frozen=True)
class TrackedAnswer:
    """`Fitter.track`'s answer: the tracked frame, whether it lies within the tracking radius
    and C^J (then it stands as the frame's fit), where its exact fit starts, how far the
    linearisation was followed (move / the mean's bounding-box diagonal) and whether its step
    left C^J (the frame then names the step's point on its edge)."""

    frame: FrameFit
    within: bool
    start: ExactStart
    move: float
    outside: bool


def marker_matrix(layout, space: ModelSpace) -> sp.csr_matrix:
    """B (L, M) of a marker layout on the model's input mesh, validated."""
    m = space.model
    layout = layout.validate(m.vertices, m.faces)
    return sp.csr_matrix(layout.matrix(m.vertices, m.faces))


def check_markers(markers, L: int, allow_missing: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """One frame of markers as (L, 3) float64 and the mask of the markers present. NaN rows are
    missing samples: an error unless `allow_missing` (recorded files have gaps); inf is always
    an error."""
    x = np.asarray(markers, dtype=np.float64)
    if x.shape != (L, 3):
        raise MarkerError(f"a frame must hold {L} markers as an ({L}, 3) array, got {x.shape}")
    if np.any(np.isinf(x)):
        raise MarkerError(f"marker {np.flatnonzero(np.isinf(x).any(1))[0]} of the frame is inf")
    present = np.all(np.isfinite(x), axis=1)
    if not allow_missing and not present.all():
        bad = np.flatnonzero(~present)
        raise MarkerError(f"marker {bad[0]} of the frame is NaN ({bad.size} in all)")
    return x, present


def _check_spread(points: np.ndarray, what: str) -> None:
    sv = np.linalg.svd(points - points.mean(0), compute_uv=False) if len(points) >= 3 else None
    if sv is None or sv[1] <= 1e-9 * max(sv[0], 1e-300):
        raise MarkerError(
            f"{what}: at least 3 markers not on one line are needed (they fix the rigid motion)"
        )


class Fitter:
    """Streams marker frames through eq. 22 with warm starts (see the module docstring)."""

    def __init__(self, model, layout, options: FitOptions = FitOptions()):
        self.space = as_model_space(model)
        self.options = options
        self.layout = layout
        space, m = self.space, self.space.model
        self.B_fine = marker_matrix(layout, space)
        self.L = self.B_fine.shape[0]
        if options.tracking and options.level != "coarse":
            raise ParameterError("tracking fits the coarse level; use level='coarse'")
        if options.level == "coarse" and space.is_multiresolution:
            self.B = (self.B_fine @ space.linear_prolongation).tocsr()
            self.energy, self.faces = space.coarse_energy, m.coarse_faces
            self.mean = space.coarse_polyhedron.mean
        else:
            self.B = self.B_fine
            self.energy, self.faces = space.fine_energy, m.faces
            self.mean = space.prolong(space.coarse_polyhedron.mean)
        self._coarse = options.level == "coarse" and space.is_multiresolution
        self._size = float(np.linalg.norm(np.ptp(self.mean, axis=0)))
        self._check_placement()
        # marker RMS of the last unflagged frames: what is typical (kept across `reset`)
        self._typical: deque = deque(maxlen=TYPICAL_FRAMES)
        self.reset()

    def _check_placement(self):
        _check_spread(self.B_fine @ self.space.model.mean, "marker layout")

    def reset(self) -> None:
        """Forget the last frame: the next one starts cold."""
        # (s, projection, whether the projection is P[s] or an earlier frame's)
        self._last: tuple[np.ndarray, Projection, bool] | None = None
        self._linear: FrameLinearisation | None = None
        self._reference: tuple[np.ndarray, Projection] | None = None  # the linearisation's

    @property
    def is_warm(self) -> bool:
        """Whether the next frame starts from the last one."""
        return self._last is not None

    def assess(self, frame: FrameFit, learn: bool = True) -> FrameFit:
        """`frame` with its degenerate-fit flags ("high_residual", "at_mean"; the module
        docstring) added; an unflagged frame joins what is typical (unless not `learn`)."""
        rms, floor = float(frame.marker_rms), DEGENERATE_FLOOR * self._size
        typical = None
        if len(self._typical) >= TYPICAL_MIN_FRAMES:
            typical = float(np.median(np.asarray(self._typical)))
        notes = []
        if not np.any(np.asarray(frame.alpha)) and frame.rho == 1.0:
            if rms > max(floor, 2.0 * (typical or 0.0)):
                notes.append(
                    (
                        "at_mean",
                        f"the fit is the mean (alpha = 0, rho = 1) although the markers are "
                        f"{rms:.3g} (RMS) from it",
                    )
                )
        if typical is not None and rms > DEGENERATE_RATIO * typical and rms > floor:
            notes.append(
                (
                    "high_residual",
                    f"marker_rms {rms:.3g} is {rms / typical:.1f}x the typical {typical:.3g} "
                    f"(the median of the last {len(self._typical)} unflagged frames)",
                )
            )
        if learn and not notes and not frame.flags:
            self._typical.append(rms)
        return frame.noted(notes)

    def warm_state(self) -> tuple:
        """What the next frame starts from (for `continue_from`): the last frame's fit and the
        linearisation it tracks on."""
        return self._last, self._linear, self._reference

    def continue_from(self, other: Fitter | tuple) -> None:
        """Start the next frame from `other`'s last frame (a Fitter of the same model and
        layout, or its `warm_state`)."""
        state = other.warm_state() if isinstance(other, Fitter) else other
        self._last, self._linear, self._reference = state

    def _fine(self, level_shape: np.ndarray) -> np.ndarray:
        return self.space.prolong(level_shape) if self._coarse else level_shape

    def _frame_rows(self, markers, allow_missing: bool):
        """(x, present, B, B_fine, offsets, all_offsets) of one frame: its present markers, the
        rows of B and B_fine for them, and the marker offsets at s (present ones, all)."""
        x, present = check_markers(markers, self.L, allow_missing)
        B, B_fine = self.B, self.B_fine
        if not present.all():
            _check_spread(x[present], "markers present in this frame")
            B, B_fine, x = B[present], B_fine[present], x[present]

        def all_offsets(s):  # (L, 3), every marker of the layout
            if not self._coarse:
                return np.zeros((self.L, 3))
            return self.B_fine @ self.space.prolong(s) - self.B @ s

        def offsets(s):  # the markers present in this frame
            return all_offsets(s)[present]

        return x, present, B, B_fine, offsets, all_offsets

    def fit(
        self,
        markers,
        allow_missing: bool = False,
        *,
        start: ExactStart | None = None,
        track: bool = True,
        linearise: bool = True,
    ) -> FrameFit:
        """Fit one frame (L, 3); warm-started from the previous frame unless `reset`. With
        `allow_missing`, NaN markers (gaps in a recording) are left out of this frame.

        start: fit exactly from this tracked step instead (`track` gives it). track: with
        tracking, try the frame on the linearisation first (False: fit it exactly).
        linearise: with tracking, linearise at the frame when it is fitted exactly (False: the
        fit only, e.g. to refine an earlier answer; the next frame is then not tracked)."""
        started = time.perf_counter()
        x, present, B, B_fine, offsets, all_offsets = self._frame_rows(markers, allow_missing)
        opt = self.options
        from_tracked, notes = False, []
        if start is not None:
            self._last = (start.shape, start.reference[1], False)
            self._linear, self._reference = None, start.reference
            from_tracked = True
        elif opt.tracking and track and self._linear is not None:
            answer = self._tracked(x, present, B, B_fine, offsets, started)
            if answer is not None and answer.within:
                return self.assess(answer.frame)
            from_tracked = True

        def relax(p, s):
            objective = AnchoredObjective(self.energy, p, opt.gamma, B, offsets(s), x)
            return relax_anchored(objective, s, options=opt.newton)[0], objective

        if self._last is None:
            R, b = rigid_alignment(B @ self.mean + offsets(self.mean), x)
            p = self.mean @ R.T + b
            s, _ = relax(p, p)  # the first round, P[s] = the mean
            proj, current = None, False
        else:
            # when proj is P[s] already, the first round skips projecting s
            s, proj, current = self._last
        try:
            s, proj, rounds = self._alternate(s, proj, current, relax)
        except SolverError:
            if not from_tracked:
                raise
            # a linear step beyond its trust region can be a poor start (seen: a local
            # projection that stalled): from the reference frame's fit instead
            s, proj = self._reference
            s, proj, rounds = self._alternate(s, proj, True, relax)
            notes.append(
                (
                    "reference_restart",
                    "the exact fit from the tracked step failed; fitted from the reference frame",
                )
            )
        if opt.tracking and float(np.abs(proj.beta).sum()) > TRACKING_HEADROOM:
            # A reference on the edge of C^J: a tracked step outwards would leave it. The same
            # fit at the scale that puts it at |beta|_1 = 0.8 (where the projection's own scale
            # reductions aim), warm-started from this one.
            f = 0.8 / float(np.abs(proj.beta).sum())
            smaller = dataclasses.replace(
                proj, rho=proj.rho * f, alpha=proj.alpha * f, scaled=None, path=None
            )
            s, proj, more = self._alternate(s, smaller, False, relax)
            rounds += more
        # report the shape that was projected, with its own data term
        objective = AnchoredObjective(self.energy, proj.aligned_mesh, opt.gamma, B, offsets(s), x)
        self._last = (s, proj, True)
        self._linear, self._reference = None, None
        if opt.tracking and linearise:
            # A missing marker's reference position: where the fit puts it. That adds no residual,
            # so (s, P[s]) stays the fixed point, now for every marker of the layout.
            x_all = self.B @ s + all_offsets(s)
            x_all[present] = x
            self._linear = self._linearise(x_all, s, proj, all_offsets)
            self._reference = (s, proj)
        fit_rms = float(np.sqrt(np.mean(np.sum(objective.misfit(s) ** 2, axis=1))))
        mesh = apply_rigid(proj.rigid, self._fine(proj.mesh))
        marker_rms = float(np.sqrt(np.mean(np.sum((B_fine @ mesh - x) ** 2, axis=1))))
        if proj.stats.fell_back_to_mean:
            why = proj.stats.message or "returned the mean (alpha = 0, rho = 1)"
            notes.append(("mean", f"the projection fell back to the mean: {why}"))
        if not self._converged:
            notes.append(
                (
                    "not_converged",
                    f"the alternation stopped after max_rounds = {opt.max_rounds} rounds before "
                    f"it converged (tol {opt.tol:g})",
                )
            )
        frame = FrameFit(
            alpha=proj.alpha,
            rho=proj.rho,
            rigid=proj.rigid,
            marker_rms=marker_rms,
            fit_rms=fit_rms,
            fit_residual=proj.residual,
            rounds=rounds,
            seconds=time.perf_counter() - started,
            shape=s,
            mesh=mesh,
            projection=proj,
        )
        return self.assess(frame.noted(notes))

    def track(self, markers, allow_missing: bool = False) -> TrackedAnswer:
        """The frame on the last exact frame's linearisation, however far that takes it (a step
        out of C^J shortened to its edge): the frame (`tracked`, assessed), whether it lies within
        the tracking radius and C^J, and the start of its exact fit (`fit(start=...)`).
        SolverError when there is no linearisation (no exact frame yet, or the last one fell
        back to the mean) or the one at hand cannot be solved for this frame's markers."""
        if self._linear is None:
            raise SolverError("no linearisation to track on: no exact frame to linearise at")
        started = time.perf_counter()
        x, present, B, B_fine, offsets, _ = self._frame_rows(markers, allow_missing)
        answer = self._tracked(x, present, B, B_fine, offsets, started)
        if answer is None:
            raise SolverError("the linearised fit cannot be solved for this frame's markers")
        # an answer beyond the radius is no measure of what is typical
        return dataclasses.replace(answer, frame=self.assess(answer.frame, learn=answer.within))

    def fit_with_retries(
        self,
        markers,
        allow_missing: bool = False,
        on_retry=None,
        *,
        start: ExactStart | None = None,
        track: bool = True,
        linearise: bool = True,
    ) -> FrameFit:
        """`fit`, and a frame whose solve fails tried again: cold (when it started warm), then
        cold with a 10x looser Newton tolerance (Newton was seen to stall at |grad| ~ 1e-8, on
        round-off, from some starts where another start converges). on_retry(message) is told
        of each retry; when every try fails, the cold try's error is raised (a warm start's failure
        depends on the frames before) and the next frame starts cold. `start`, `track`,
        `linearise`: as `fit`'s (the retries start cold)."""
        warm = self.is_warm or start is not None
        try:
            return self.fit(markers, allow_missing, start=start, track=track, linearise=linearise)
        except SolverError as exc:
            first = exc
        self.reset()
        if warm:
            if on_retry is not None:
                on_retry(f"fit from the warm start failed ({first}); retrying the frame cold")
            try:
                result = self.fit(markers, allow_missing, linearise=linearise)
                why = f"the fit from the warm start failed ({first}); fitted cold"
                return result.noted([("retried", why)])
            except SolverError as exc:
                first = exc
                self.reset()
        opt = self.options
        loose = dataclasses.replace(
            opt, newton=dataclasses.replace(opt.newton, tol=10 * opt.newton.tol)
        )
        if on_retry is not None:
            on_retry(f"fit failed cold ({first}); retrying with Newton tol {loose.newton.tol:g}")
        retry = Fitter(self.space, self.layout, loose)
        retry._typical = self._typical
        try:
            result = retry.fit(markers, allow_missing, linearise=linearise)
        except SolverError:
            raise first from None
        self.continue_from(retry)  # the next frame starts warm from this one
        why = f"the fit failed cold ({first}); fitted with Newton tol {loose.newton.tol:g}"
        return result.noted([("retried", why)])

    def _alternate(self, s, proj, current: bool, relax):
        """The alternation from s (proj: P[s] when `current`, else a warm start for projecting
        s): (s, P[s], rounds) at its end."""
        opt = self.options
        mixer, s_plain = Anderson(opt.acceleration), s
        projected = proj if current else None
        self._converged = False
        for rounds in range(1, opt.max_rounds + 1):  # noqa: B007 (rounds is reported)
            try:
                if projected is None:
                    proj = project(self.space, s, opt.projection, warm=proj)
                projected = None
            except MeshError:
                if rounds == 1 or mixer.depth == 0:
                    raise
                # an accelerated iterate that tangled a triangle: continue unaccelerated
                mixer = Anderson(0)
                s = s_plain
                proj = project(self.space, s, opt.projection, warm=proj)
            s_plain, _ = relax(proj.aligned_mesh, s)
            moved = float(np.sqrt(np.mean(np.sum((s_plain - s) ** 2, axis=1)))) / self._size
            if moved <= opt.tol:
                self._converged = True
                break
            s = mixer.step(s, s_plain)
        return s, proj, rounds

    def _linearise(self, x, s, proj, offsets) -> FrameLinearisation | None:
        """The linearisation at an exact frame, or None where it does not apply (the projection
        fell back to the mean, or ended on the boundary of C^J) or its solves fail."""
        if proj.stats.fell_back_to_mean or proj.path is None:
            return None
        if float(np.abs(proj.beta).sum()) >= 1.0 - 1e-9:
            return None
        try:
            return FrameLinearisation(
                self.space, self.energy, self.B, offsets, self.options.gamma, x, s, proj
            )
        except SolverError:
            return None

    def _tracked(self, x, present, B, B_fine, offsets, started) -> TrackedAnswer | None:
        """The frame (x: its markers `present`, B and B_fine: their rows) on the last exact
        frame's linearisation (None where its solve fails for these markers); an exact fit of
        the frame then starts from the tracked s."""
        linear = self._linear
        try:
            t = linear.solve(x, present)
        except SolverError:  # the Hessian with this frame's markers only
            return None
        s_prev, proj_prev, _ = self._last
        self._last = (t.shape, proj_prev, False)  # an exact fit of this frame starts here
        if not np.all(np.isfinite(t.shape)):
            return None
        within = t.move <= self.options.tracking_radius * self._size and not t.outside
        mesh = apply_rigid(t.rigid, self._fine(t.model_shape))
        misfit = B @ t.shape + offsets(t.shape) - x
        frame = FrameFit(
            alpha=alpha_from_coordinates(t.beta),
            rho=linear.rho,
            rigid=t.rigid,
            marker_rms=float(np.sqrt(np.mean(np.sum((B_fine @ mesh - x) ** 2, axis=1)))),
            fit_rms=float(np.sqrt(np.mean(np.sum(misfit**2, axis=1)))),
            fit_residual=float(self.energy.energy(t.shape, t.model_shape)),
            rounds=0,
            seconds=time.perf_counter() - started,
            shape=t.shape,
            mesh=mesh,
            projection=None,
            tracked=True,
        )
        move = t.move / self._size
        return TrackedAnswer(frame, within, ExactStart(t.shape, self._reference), move, t.outside)

    def new_sequence(self) -> FittedSequence:
        """An empty compressed sequence for this fitter's model, layout and options."""
        opt = self.options
        return FittedSequence(
            model_id=self.space.digest,
            model_name=self.space.model.name,
            layout=self.layout,
            gamma=opt.gamma,
            resolution=opt.level,
            options={
                "max_rounds": opt.max_rounds,
                "tol": opt.tol,
                "kappa": opt.projection.kappa,
                **({"tracking_radius": opt.tracking_radius} if opt.tracking else {}),
            },
        )

    def fit_frames(
        self, frames, allow_missing: bool = False, progress=None, sequence=None, on_retry=None
    ) -> FittedSequence:
        """Fit every frame of (F, L, 3) in order, warm-started (`fit_with_retries`), into a
        `FittedSequence` (appended to `sequence` when given); progress(done, total) after each
        frame."""
        frames = np.asarray(frames, dtype=np.float64)
        if frames.ndim != 3:
            raise MarkerError(f"marker frames must be (frames, L, 3), got shape {frames.shape}")
        seq = self.new_sequence() if sequence is None else sequence
        for k, markers in enumerate(frames):
            f = self.fit_with_retries(markers, allow_missing, on_retry)
            seq.append(
                f.alpha,
                f.rho,
                f.rigid,
                f.marker_rms,
                f.fit_residual,
                f.seconds,
                f.flags,
                f.message,
                f.tracked,
            )
            if progress is not None:
                progress(k + 1, frames.shape[0])
        return seq


def reconstruct_frame(model, sequence: FittedSequence, k: int, level: str = "full") -> np.ndarray:
    """The mesh of frame k of a compressed sequence, placed on that frame's markers: the
    reconstruction of its (alpha, rho) moved by its rigid motion ('full': input resolution)."""
    space = as_model_space(model)
    if sequence.model_id not in space.known_digests:
        raise SequenceError(
            f"the sequence was fitted to model {sequence.model_id[:12]}, not {space.digest[:12]}"
        )
    if not 0 <= int(k) < sequence.frames:
        raise ParameterError(f"frame {k} is out of range: the sequence has {sequence.frames}")
    x = reconstruct(space, sequence.alpha[k], float(sequence.rho[k]), level=level)
    return apply_rigid(sequence.rigid[k], x)


def fit_markers(model, layout, markers, options: FitOptions = FitOptions()) -> FrameFit:
    """Eq. 22 for one frame, cold."""
    return Fitter(model, layout, options).fit(markers)
