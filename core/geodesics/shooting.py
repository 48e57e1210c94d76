r"""Discrete geodesic shooting: extrapolation by the Euler-Lagrange equation (paper eq. 23).

Forward:  given s_{k-1}, s_k find s_{k+1} with  W_,2[s_{k-1}, s_k] + W_,1[s_k, s_{k+1}] = 0.
Backward: given s_k, s_{k+1} find s_{k-1} with the same equation.
Both are square nonlinear systems in 3M unknowns with a 6-dimensional rigid gauge (W_,1[s, t] is
invariant under rigid motions of t, W_,2[s, t] under those of s) and 6 equations that hold for every
candidate (the residual is orthogonal to the rigid fields at s_k, so 6 of its components follow
from the others). Newton drops those 6 equations (at the gauge dofs of s_k) and the 6 gauge dofs of
the unknown (`gauge.py`), and solves the square reduced system with the unsymmetric Jacobian
W_,12 or W_,21 by sparse LU; steps are damped on |F| and non-finite energies are rejected; the
factor is kept for the next step while full steps contract |F| at least 4-fold (chord steps). The
result is checked for folded triangles and rigidly aligned to the starting guess.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse.linalg as spla

from ..energy.deformation_energy import DeformationEnergy
from ..errors import ConvergenceError, SolverError
from ..mesh.rigid import align_rigidly
from ..solvers.gauge import gauge_dofs
from ..solvers.newton import NewtonOptions, NewtonReport


def _folded_faces(x: np.ndarray, ref: np.ndarray, faces: np.ndarray) -> int:
    """Faces whose normal turned by more than 150 degrees between ref and x."""

    def normals(p):
        q = p[faces]
        return np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])

    n, m = normals(x), normals(ref)
    cos = np.einsum("ij,ij->i", n, m) / (np.linalg.norm(n, axis=1) * np.linalg.norm(m, axis=1))
    return int(np.sum(~(cos > np.cos(np.deg2rad(150.0)))))


def factorize_reduced_jacobian(J, keep_rows: np.ndarray, keep_cols: np.ndarray, what: str):
    """Sparse LU of the square reduced shooting Jacobian J[keep_rows][:, keep_cols]; SolverError
    naming `what` when it is singular."""
    try:
        # The pattern is structurally symmetric: a symmetric ordering with diagonal pivots
        # preferred factorises 2.5x faster than the default (16 vs 41 ms, 1000 vertices).
        return spla.splu(
            J[keep_rows][:, keep_cols].tocsc(),
            permc_spec="MMD_AT_PLUS_A",
            diag_pivot_thresh=0.1,
            options={"SymmetricMode": True},
        )
    except RuntimeError as exc:
        raise SolverError(f"{what}: singular Jacobian ({exc})") from exc


def _solve_shooting(energy, residual, jacobian, admissible, x0, anchor, options):
    faces = energy.topology.faces
    start = time.perf_counter()
    rep = NewtonReport()
    x = np.array(x0, dtype=np.float64)
    n = x.size
    keep_rows = np.setdiff1d(np.arange(n), gauge_dofs(anchor))
    keep_cols = np.setdiff1d(np.arange(n), gauge_dofs(x0))
    F = residual(x)
    if not (np.all(np.isfinite(F)) and admissible(x)):
        raise SolverError("shooting: the initial guess is degenerate (non-finite energy)")
    fnorm = float(np.linalg.norm(F))
    rep.initial_gradient_norm = fnorm
    lu, fresh = None, False
    while True:
        rep.gradient_norm = fnorm
        rep.history.append((float("nan"), fnorm))
        if fnorm <= options.tol:
            rep.converged = True
            break
        if rep.iterations >= options.max_iter:
            rep.message = f"no convergence in {options.max_iter} iterations (|F| = {fnorm:.3e})"
            break
        if lu is None:
            t0 = time.perf_counter()
            J = jacobian(x)
            rep.seconds_assembly += time.perf_counter() - t0
            t0 = time.perf_counter()
            lu = factorize_reduced_jacobian(J, keep_rows, keep_cols, "shooting")
            rep.seconds_factorisation += time.perf_counter() - t0
            fresh = True
        t0 = time.perf_counter()
        dx = np.zeros(n)
        dx[keep_cols] = lu.solve(-F[keep_rows])
        rep.seconds_solve += time.perf_counter() - t0
        t0 = time.perf_counter()
        step = 1.0
        while step >= options.min_step:
            x_new = x + step * dx.reshape(x.shape)
            if admissible(x_new):
                F_new = residual(x_new)
                new_norm = float(np.linalg.norm(F_new))
                if np.isfinite(new_norm) and new_norm <= (1.0 - 1e-4 * step) * fnorm:
                    break
            step *= 0.5
        rep.seconds_line_search += time.perf_counter() - t0
        if step < options.min_step:
            if not fresh:  # the kept Jacobian is stale: factorise at x and try again
                lu = None
                continue
            # Within 100 x the tolerance a stall is the round-off floor of the residual (a
            # difference of two gradients), not a failure.
            rep.converged = fnorm <= 100.0 * options.tol
            rep.message = f"shooting line search stalled (|F| = {fnorm:.3e})"
            break
        # Chord steps: keep the factor while a full step contracts |F| at least 4-fold (near
        # the solution the Jacobian barely changes; a factorisation costs 10x a solve).
        if not (step == 1.0 and new_norm <= 0.25 * fnorm):
            lu = None
        fresh = False
        x, F, fnorm = x_new, F_new, new_norm
        rep.iterations += 1
    rep.seconds = time.perf_counter() - start
    if not rep.converged:
        raise ConvergenceError("geodesic shooting failed: " + rep.message, rep)
    folded = _folded_faces(x, anchor, faces)
    if folded:
        raise SolverError(
            f"geodesic shooting folded {folded} triangle(s) over: the step is too long for the mesh"
        )
    return align_rigidly(x, x0, faces), rep


def _shooting_tol(options: NewtonOptions, scale: float, unit: float) -> NewtonOptions:
    # The residual is a difference of two gradients of size `scale`: a relative stopping rule, with
    # a round-off floor relative to `unit`, the gradient of a unit stretch (for steps of ~zero size).
    return NewtonOptions(
        tol=max(options.tol * scale, 1e-13 * unit),
        max_iter=options.max_iter,
        min_step=options.min_step,
    )


def _shoot(energy, s_cur, other, rhs, x0, options, forward: bool):
    """The unknown x next to s_cur (after it if forward, before it if not); `other` is the known
    shape on the far side of s_cur, `rhs` its fixed term of the Euler-Lagrange equation."""
    if x0 is None:
        x0 = 2.0 * s_cur - align_rigidly(other, s_cur, energy.topology.faces)
    pattern = energy.pattern

    def pair(x):  # (undeformed, deformed) of the energy term that contains x
        return (s_cur, x) if forward else (x, s_cur)

    def residual(x):
        g = energy.grad1(s_cur, x) if forward else energy.grad2(x, s_cur)
        return (g + rhs).ravel()

    def jacobian(x):
        blocks = energy.hessian_blocks(*pair(x), ("12",))[0]
        # forward: d/dx W_,1[s_cur, x] = W_,12[s_cur, x]; backward: d/dx W_,2[x, s_cur] =
        # W_,21[x, s_cur] = W_,12[x, s_cur]^T. Rows are the dofs of s_cur either way.
        return pattern.to_csr(blocks if forward else pattern.transpose_data(blocks))

    def admissible(x):
        return np.isfinite(energy.energy(*pair(x)))

    scale = float(np.linalg.norm(rhs))
    unit = 100.0 * float(np.linalg.norm(energy.grad2(s_cur, 1.01 * s_cur)))
    return _solve_shooting(
        energy, residual, jacobian, admissible, x0, s_cur, _shooting_tol(options, scale, unit)
    )


def shoot_forward(
    energy: DeformationEnergy,
    s_prev: np.ndarray,
    s_cur: np.ndarray,
    x0: np.ndarray | None = None,
    options: NewtonOptions = NewtonOptions(tol=1e-10),
) -> tuple[np.ndarray, NewtonReport]:
    """s_next with W_,2[s_prev, s_cur] + W_,1[s_cur, s_next] = 0 (one discrete exp step).

    options.tol is relative to |W_,2[s_prev, s_cur]|. Start: s_cur + (s_cur - s_prev), with s_prev
    rigidly aligned to s_cur first (the shapes may sit in different rigid placements), or x0.
    """
    rhs = energy.grad2(s_prev, s_cur)
    return _shoot(energy, s_cur, s_prev, rhs, x0, options, forward=True)


def shoot_fraction(
    energy: DeformationEnergy,
    s_prev: np.ndarray,
    s_cur: np.ndarray,
    factor: float,
    options: NewtonOptions = NewtonOptions(tol=1e-10),
    x0: np.ndarray | None = None,
) -> tuple[np.ndarray, NewtonReport]:
    """s_next with factor W_,2[s_prev, s_cur] + W_,1[s_cur, s_next] = 0, factor > 0: the point
    at t = 1 + factor on the geodesic through s_prev (t = 0) and s_cur (t = 1), i.e. s_cur is
    the eq. 24 point at tau = 1 / (1 + factor) between s_prev and s_next. factor = 1 is
    `shoot_forward`. Start: x0 (a warm start: the solution for a nearby s_cur, rigidly aligned to
    s_cur here), else s_cur + factor (s_cur - s_prev), s_prev rigidly aligned first."""
    if not (np.isfinite(factor) and factor > 0):
        raise SolverError(f"shooting factor must be a positive number, got {factor}")
    rhs = factor * energy.grad2(s_prev, s_cur)
    faces = energy.topology.faces
    if x0 is not None:
        x0 = align_rigidly(np.asarray(x0, dtype=np.float64), s_cur, faces)
    else:
        prev = align_rigidly(s_prev, s_cur, faces)
        x0 = s_cur + factor * (s_cur - prev)
    return _shoot(energy, s_cur, s_prev, rhs, x0, options, forward=True)


def shoot_backward(
    energy: DeformationEnergy,
    s_cur: np.ndarray,
    s_next: np.ndarray,
    x0: np.ndarray | None = None,
    options: NewtonOptions = NewtonOptions(tol=1e-10),
) -> tuple[np.ndarray, NewtonReport]:
    """s_prev with W_,2[s_prev, s_cur] + W_,1[s_cur, s_next] = 0 (a discrete exp step backwards).

    options.tol is relative to |W_,1[s_cur, s_next]|; start as in `shoot_forward`, mirrored."""
    rhs = energy.grad1(s_cur, s_next)
    return _shoot(energy, s_cur, s_next, rhs, x0, options, forward=False)
