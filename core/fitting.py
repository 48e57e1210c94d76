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
converges to the same fixed point as a cold start in fewer rounds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .anchored_shape import AnchoredObjective, relax_anchored
from .errors import ParameterError
from .model_space import ModelSpace, as_model_space
from .newton import NewtonOptions
from .projection import Projection, ProjectionOptions, apply_rigid, project
from .rigid import rigid_alignment


@dataclass(frozen=True)
class FitOptions:
    """gamma: weight of W[s, P[s]] against the squared marker distances (eq. 22); level:
    'coarse' or 'full'; max_rounds, tol: the alternation's cap and relative stopping rule;
    projection, newton: the inner solvers."""

    gamma: float = 1.0
    level: str = "coarse"
    max_rounds: int = 8
    tol: float = 1e-5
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


@dataclass
class FrameFit:
    """One fitted frame: alpha (2J), rho and rigid (4x4, model frame -> marker frame) name the
    reconstruction P[s]; mesh is that reconstruction at the input resolution, placed on the
    markers; marker_rms the RMS distance of its marker points to the markers; fit_rms the same
    for the fitted s (at the level solved); fit_residual W[s, P[s]] there."""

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
    projection: Projection = field(repr=False)

    def as_dict(self) -> dict:
        return {
            "alpha": self.alpha.tolist(),
            "rho": self.rho,
            "marker_rms": self.marker_rms,
            "fit_rms": self.fit_rms,
            "fit_residual": self.fit_residual,
            "rounds": self.rounds,
            "seconds": self.seconds,
        }


def marker_matrix(layout, space: ModelSpace) -> sp.csr_matrix:
    """B (L, M) of a marker layout on the model's input mesh, validated."""
    m = space.model
    layout = layout.validate(m.vertices, m.faces)
    return sp.csr_matrix(layout.matrix(m.vertices, m.faces))


def check_markers(markers, L: int) -> np.ndarray:
    """One frame of markers as (L, 3) float64; a clear error for a wrong shape or NaN/inf."""
    x = np.asarray(markers, dtype=np.float64)
    if x.shape != (L, 3):
        raise ParameterError(f"a frame must hold {L} markers as an ({L}, 3) array, got {x.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(x), axis=1))
    if bad.size:
        raise ParameterError(f"marker {bad[0]} of the frame is NaN or inf ({bad.size} in all)")
    return x


class Fitter:
    """Streams marker frames through eq. 22 with warm starts (see the module docstring)."""

    def __init__(self, model, layout, options: FitOptions = FitOptions()):
        self.space = as_model_space(model)
        self.options = options
        self.layout = layout
        space, m = self.space, self.space.model
        self.B_fine = marker_matrix(layout, space)
        self.L = self.B_fine.shape[0]
        if options.level == "coarse" and space.is_multiresolution:
            self.B = (self.B_fine @ space.linear_prolongation).tocsr()
            self.energy, self.faces = space.coarse_energy, m.coarse_faces
            self.mean = space.coarse_polyhedron.mean
        else:
            self.B = self.B_fine
            self.energy, self.faces = space.fine_energy, m.faces
            self.mean = space.prolong(space.coarse_polyhedron.mean)
        self._coarse = options.level == "coarse" and space.is_multiresolution
        self._check_placement()
        self.reset()

    def _check_placement(self):
        X = self.B_fine @ self.space.model.mean
        sv = np.linalg.svd(X - X.mean(0), compute_uv=False) if self.L >= 3 else np.zeros(3)
        if self.L < 3 or sv[1] <= 1e-9 * max(sv[0], 1e-300):
            raise ParameterError(
                "markers must be at least 3 points not on one line (they fix the rigid motion)"
            )

    def reset(self) -> None:
        """Forget the last frame: the next one starts cold."""
        self._last: tuple[np.ndarray, np.ndarray, Projection] | None = None

    def _offsets(self, s: np.ndarray) -> np.ndarray:
        if not self._coarse:
            return np.zeros((self.L, 3))
        return self.B_fine @ self.space.prolong(s) - self.B @ s

    def _fine(self, level_shape: np.ndarray) -> np.ndarray:
        return self.space.prolong(level_shape) if self._coarse else level_shape

    def fit(self, markers) -> FrameFit:
        """Fit one frame (L, 3); warm-started from the previous frame unless `reset`."""
        start = time.perf_counter()
        x = check_markers(markers, self.L)
        opt = self.options
        if self._last is None:
            o = self._offsets(self.mean)
            R, b = rigid_alignment(self.B @ self.mean + o, x)
            s = p = self.mean @ R.T + b
            warm = None
        else:
            s, p, warm = self._last
        history, proj = [], warm
        for rounds in range(1, opt.max_rounds + 1):
            objective = AnchoredObjective(self.energy, p, opt.gamma, self.B, self._offsets(s), x)
            s, _ = relax_anchored(objective, s, options=opt.newton)
            proj = project(self.space, s, opt.projection, warm=proj)
            p = proj.aligned_mesh
            misfit = objective.misfit(s)
            history.append(float(np.sum(misfit**2)) + opt.gamma * proj.residual)
            if len(history) > 1 and abs(history[-2] - history[-1]) <= opt.tol * history[-1]:
                break
        self._last = (s, p, proj)
        fit_rms = float(np.sqrt(np.mean(np.sum(objective.misfit(s) ** 2, axis=1))))
        rigid = proj.rigid
        mesh = apply_rigid(rigid, self._fine(proj.mesh))
        marker_rms = float(np.sqrt(np.mean(np.sum((self.B_fine @ mesh - x) ** 2, axis=1))))
        frame = FrameFit(
            alpha=proj.alpha,
            rho=proj.rho,
            rigid=rigid,
            marker_rms=marker_rms,
            fit_rms=fit_rms,
            fit_residual=proj.residual,
            rounds=rounds,
            seconds=time.perf_counter() - start,
            shape=s,
            mesh=mesh,
            projection=proj,
        )
        return frame


def fit_markers(model, layout, markers, options: FitOptions = FitOptions()) -> FrameFit:
    """Eq. 22 for one frame, cold."""
    return Fitter(model, layout, options).fit(markers)
