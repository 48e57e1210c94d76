r"""The local projection (paper eq. 18): the point q of the polyhedron C^J closest to a shape
s_loc, by projected Gauss-Newton on the canonical coordinates beta, |beta|_1 <= 1.

The gradient comes from the adjoint equations 27-28 (`polyhedron.py`), the curvature is
T^T W_,22[s_loc, q] T with T = dq/dbeta, its eigenvalues clipped so that every step descends;
Levenberg damping and an Armijo line search, each step projected onto the l1 ball. Converged
when the predicted decrease falls below tol * W, or when STALL_ITERATIONS accepted steps in a
row move W by less than STALL_DECREASE of it (the precision of the inner solves).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..errors import ConvergenceError, SolverError
from ..model.polyhedron import Polyhedron, alpha_from_coordinates
from .closeness import closeness
from .projection_options import ProjectionOptions


@dataclass
class LocalProjection:
    """argmin over C^J of W[s_loc, q] (or of the vertex closeness, `ProjectionOptions.metric`;
    `energy` is the value minimised): coordinates beta, weights alpha, the point q, and whether
    the minimiser lies on the boundary |beta|_1 = 1 of the polyhedron; unconstrained_l1 is
    |beta|_1 of the last Gauss-Newton model's unconstrained minimiser (how far outside C^J the
    best point would lie: `project` shrinks rho by it)."""

    beta: np.ndarray
    q: np.ndarray
    energy: float
    on_boundary: bool
    iterations: int
    converged: bool
    unconstrained_l1: float = float("nan")

    @property
    def alpha(self) -> np.ndarray:
        return alpha_from_coordinates(self.beta)


def project_l1_ball(v: np.ndarray, radius: float = 1.0) -> np.ndarray:
    """Euclidean projection of v onto {|x|_1 <= radius} (sort-based, Duchi et al. 2008)."""
    if np.abs(v).sum() <= radius:
        return v.copy()
    u = np.sort(np.abs(v))[::-1]
    cs = np.cumsum(u)
    k = np.arange(1, u.size + 1)
    r = np.nonzero(u * k > cs - radius)[0][-1]
    theta = (cs[r] - radius) / (r + 1.0)
    return np.sign(v) * np.maximum(np.abs(v) - theta, 0.0)


#: the local projection counts as converged after STALL_ITERATIONS consecutive accepted steps
#: that decrease f by less than STALL_DECREASE f
STALL_ITERATIONS, STALL_DECREASE = 3, 1e-5


def local_projection(
    poly: Polyhedron,
    s_loc: np.ndarray,
    beta0: np.ndarray | None = None,
    q0: np.ndarray | None = None,
    options: ProjectionOptions = ProjectionOptions(),
    stop_at_boundary: bool = False,
) -> LocalProjection:
    """argmin_{|beta|_1 <= 1} W[s_loc, q[alpha(beta)]] (eq. 18; with options.metric 'vertex' the
    vertex closeness of `closeness.py` instead) by projected Gauss-Newton.

    stop_at_boundary: return as soon as an iterate is on |beta|_1 = 1 with the unconstrained
    minimiser beyond it (the caller will shrink the scale and solve again anyway)."""
    J = poly.J
    measure = closeness(options.metric, poly.energy, s_loc, poly.mean)
    beta = np.zeros(J) if beta0 is None else project_l1_ball(np.asarray(beta0, dtype=np.float64))
    q, _ = poly.point(alpha_from_coordinates(beta), q0, options.newton)
    f = f0 = measure.value(q)
    damping, converged, it, unconstrained = 1e-6, False, 0, float("nan")
    stalled = 0  # consecutive short steps that barely decrease f (see STALL_* below)
    # A trial point far from q either converges in a few Newton steps from q or is backtracked.
    trial_newton = dataclasses.replace(options.newton, max_iter=min(options.newton.max_iter, 25))
    for it in range(1, options.max_iter + 1):  # noqa: B007 (it is reported)
        T = poly.tangents(beta, q).reshape(J, -1)
        g_s, H_s = measure.derivatives(q)
        grad = T @ g_s
        B = T @ (H_s @ T.T)
        # W_,22[s_loc, q] is indefinite away from s_loc: keep the model convex (eigenvalues
        # clipped), so that every step descends and a small predicted decrease means converged.
        lam, V = np.linalg.eigh(0.5 * (B + B.T))
        lam = np.maximum(lam, 1e-6 * max(float(lam.max()), 1e-300))
        B = (V * lam) @ V.T
        scale = max(float(np.max(np.diag(B))), 1e-300)
        try:
            unconstrained = float(np.abs(beta + np.linalg.solve(B, -grad)).sum())
        except np.linalg.LinAlgError:
            unconstrained = float("inf")
        accepted = False
        while damping < 1e8:
            try:
                d = np.linalg.solve(B + damping * scale * np.eye(J), -grad)
            except np.linalg.LinAlgError:
                damping *= 10.0
                continue
            target = project_l1_ball(beta + d)
            clipped = not np.allclose(target, beta + d, rtol=0.0, atol=1e-14)
            d = target - beta
            predicted = -(grad @ d + 0.5 * d @ B @ d)
            if predicted <= options.tol * max(f, 1e-300):
                if clipped:  # the projected step overshot along the boundary: shorten it
                    damping *= 10.0
                    continue
                converged = True
                break
            step = 1.0
            while step > 1e-4:
                trial = beta + step * d
                try:
                    q_new, _ = poly.point(alpha_from_coordinates(trial), q, trial_newton)
                    f_new = measure.value(q_new)
                except (ConvergenceError, SolverError):
                    f_new = np.inf
                if np.isfinite(f_new) and f_new <= f - 1e-4 * step * predicted:
                    accepted = True
                    break
                step *= 0.5
            if accepted:
                break
            damping *= 10.0
        if converged or not accepted:
            # no step decreases f any more: converged when what is left is round-off of f0
            converged = converged or f <= 1e-12 * f0 or predicted <= 1e-10 * f0
            break
        # Near the minimiser the predicted decrease can stay above tol * f while f moves only in
        # its 6th digit: at the precision of the inner solves (an inexact gradient: steps cut to
        # 1e-3) or zigzagging at half steps (the Gauss-Newton curvature too low), until the
        # iteration cap would raise.
        stalled = stalled + 1 if f - f_new < STALL_DECREASE * f else 0
        beta, q, f = trial, q_new, f_new
        if stalled >= STALL_ITERATIONS:
            converged = True
            break
        damping = max(damping / 10.0, 1e-9)
        if stop_at_boundary and np.abs(beta).sum() >= 1.0 - 1e-9 and unconstrained > 1.0:
            break
    on_boundary = bool(np.abs(beta).sum() >= 1.0 - 1e-9)
    if not converged and not on_boundary:
        raise ConvergenceError(
            f"local projection did not converge in {it} Gauss-Newton iterations "
            f"({options.metric} closeness {f:.6e})"
        )
    return LocalProjection(beta, q, float(f), on_boundary, it, converged, unconstrained)
