r"""Tracked frames: the marker fit's fixed point, linearised at the last exactly fitted frame.

The alternation of `fitting.py` ends at a fixed point (s, beta) of
    s    = argmin_s |B s + o - x|^2 + gamma W[s, p],   p = P[s] rigidly placed onto s
    beta = the coordinates of P[s] (at the frame's scale rho, which a warm stream keeps).
Around an exact frame (s_r, beta_r, markers x_r) the new markers x, first moved rigidly onto x_r
(y = the rigidly aligned x, dy = y - x_r), change it to first order by
    ds    = K^{-1} (2 B^T dy' - gamma W_,12[s_r, p_r] T dbeta),   K = 2 B^T B + gamma W_,11[s_r, p_r]
    dbeta = Pi ds
with T = dP/dbeta (`rescaling_tangents` after the polyhedron's tangents) and Pi = d beta / d s of
the projection at fixed rho (`projection_jacobian`). Eliminating ds:
    dbeta = (I + gamma Pi K^{-1} W_,12 T)^{-1} 2 Pi K^{-1} B^T dy' = C dy'
a (J, 3L) matrix formed once per exact frame (and once per set of markers present in frames with
gaps: B's rows of those markers only). dy' = dy - (o(s) - o(s_r)) takes the change of the
coarse level's marker offsets into account (two passes). A tracked frame then costs one sparse
solve and a few small products: it names P as beta_r + dbeta at rho_r, and its mesh is the
linearised P_r + T dbeta (what `reconstruct` gives back for that (alpha, rho) differs from it at
second order in dbeta; the fitter bounds the RMS of T dbeta, `TrackedFrame.move`, and fits
exactly beyond).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..errors import FactorizationError, SolverError
from ..mesh.rigid import rigid_alignment
from ..solvers.linear_solvers import factorize_spd
from .anchored_shape import AnchoredObjective
from .projection import Projection, apply_rigid, rigid_transform
from .projection_derivatives import projection_jacobian, rescaling_tangents


@dataclass
class TrackedFrame:
    """A linearised frame: beta (J,), the fitted s and the model shape P (model frame, the
    linearised P_r + T dbeta), the 4x4 motion placing P onto s, dbeta = beta - beta_r,
    move = RMS over vertices of T dbeta (how far the linearisation was followed) and `outside`:
    whether the solved step left C^J (|beta|_1 >= 1; then beta and P are those of the step
    shortened to |beta|_1 = `solve`'s max_l1, and move is the solved step's)."""

    beta: np.ndarray
    shape: np.ndarray
    model_shape: np.ndarray
    rigid: np.ndarray
    move: float
    step: np.ndarray = field(repr=False)
    outside: bool = False


class FrameLinearisation:
    """The linearised fixed point at an exact frame (see the module docstring).

    space: the model space; energy, B, offsets: the fit's energy, marker matrix and offset
    function at the level solved (coarse); gamma; x_ref, s_ref, proj: the exact frame's markers,
    fitted s and P[s_ref]."""

    def __init__(self, space, energy, B, offsets, gamma, x_ref, s_ref, proj: Projection):
        poly = space.coarse_polyhedron
        self.energy, self.B, self.offsets, self.gamma = energy, sp.csr_matrix(B), offsets, gamma
        self.x_ref, self.s_ref, self.rho = x_ref, s_ref, proj.rho
        self.beta_ref = proj.beta
        self.P_ref, self.rigid_ref = proj.coarse, proj.rigid
        self.o_ref = self._offsets(s_ref)
        self.faces = energy.topology.faces
        J = poly.J
        Tq = poly.tangents(self.beta_ref, proj.local)
        T = rescaling_tangents(energy, poly.mean, proj.local, 1.0 / self.rho, proj.path, Tq)
        self.T = T  # (J, M, 3) model frame
        flat = T.reshape(J, -1)
        self._gram = flat @ flat.T / T.shape[1]  # move^2 = dbeta^T gram dbeta
        Tw = (T @ self.rigid_ref[:3, :3].T).reshape(J, -1)  # world (s_ref's) frame
        self._p_ref = proj.aligned_mesh
        # all three blocks: that kernel is compiled already (each set of blocks compiles its own)
        blocks = energy.hessian_blocks(s_ref, self._p_ref, ("11", "12", "22"))
        self._gamma_w11 = gamma * blocks[0]  # the energy's part of every marker set's K
        self._H12Tw = energy.pattern.to_csr(blocks[1]) @ Tw.T  # (3M, J)
        self.Pi = projection_jacobian(
            energy, poly.mean, s_ref, proj.scaled, self.rho, proj.local, Tq
        )  # (J, 3M)
        self._systems: dict[bytes, tuple] = {}
        self._system(np.ones(self.B.shape[0], dtype=bool))  # all markers: fails here if at all

    def _offsets(self, s: np.ndarray) -> np.ndarray:
        """(L, 3) marker offsets at s (zero on a single-level model)."""
        return np.broadcast_to(self.offsets(s), self.x_ref.shape)

    def _system(self, present: np.ndarray):
        """(K solver, Z, C) for the markers `present` (K, Z and C of the module docstring with
        B's rows of those markers); a few recent sets are kept (a gap often lasts frames)."""
        key = present.tobytes()
        if key in self._systems:
            return self._systems[key]
        B = self.B[present]
        data = AnchoredObjective(self.energy, self._p_ref, self.gamma, B).data_blocks
        K = self.energy.pattern.to_csr(self._gamma_w11 + data)
        K.sum_duplicates()
        K.sort_indices()
        try:
            # one factor per marker set: a refactorisation would invalidate the cached ones
            solver = factorize_spd(K, check_symmetric=False)
        except FactorizationError as exc:
            raise SolverError(
                f"the fit's Hessian at the exact frame is not definite ({exc})"
            ) from exc
        J, M, L = self.Pi.shape[0], self.s_ref.shape[0], B.shape[0]
        Z = solver.solve(self._H12Tw)  # (3M, J)
        Q = solver.solve(self.Pi.T)  # K^{-1} Pi^T, (3M, J)
        BQ = (B @ Q.reshape(M, 3 * J)).reshape(3 * L, J)
        C = np.linalg.solve(np.eye(J) + self.gamma * (self.Pi @ Z), 2.0 * BQ.T)  # (J, 3L)
        if len(self._systems) >= 8:
            del self._systems[next(iter(self._systems))]
        self._systems[key] = (solver, Z, C)
        return solver, Z, C

    def solve(
        self,
        x: np.ndarray,
        present: np.ndarray | None = None,
        passes: int = 2,
        max_l1: float = 0.99,
    ):
        """The linearised fixed point (a `TrackedFrame`) for the markers x (L', 3) of the
        markers `present` (a mask over the layout's L; all when None). A step that leaves C^J
        names the point of the step at |beta|_1 = max_l1 instead (`TrackedFrame.outside`)."""
        if present is None:
            present = np.ones(self.B.shape[0], dtype=bool)
        K, Z, C = self._system(present)
        B, x_ref, o_ref = self.B[present], self.x_ref[present], self.o_ref[present]
        R, b = rigid_alignment(x, x_ref)
        y = x @ R.T + b
        dy = y - x_ref
        shift = np.zeros_like(dy)
        s = self.s_ref
        for _ in range(passes):
            step = C @ (dy - shift).ravel()
            rhs = 2.0 * (B.T @ (dy - shift)).ravel()
            ds = K.solve(rhs) - self.gamma * (Z @ step)
            s = self.s_ref + ds.reshape(self.s_ref.shape)
            shift = self._offsets(s)[present] - o_ref
        move = float(np.sqrt(max(step @ self._gram @ step, 0.0)))
        outside = float(np.abs(self.beta_ref + step).sum()) >= 1.0
        if outside:
            step = step * _l1_fraction(self.beta_ref, step, max_l1)
        P = self.P_ref + np.tensordot(step, self.T, axes=1)
        # s lives in the reference frame's placement; move it and P's placement back onto x
        back = np.eye(4)
        back[:3, :3], back[:3, 3] = R.T, -R.T @ b
        s_world = apply_rigid(back, s)
        rigid = back @ rigid_transform(P, s, self.faces)
        return TrackedFrame(self.beta_ref + step, s_world, P, rigid, move, step, outside)


def _l1_fraction(beta: np.ndarray, step: np.ndarray, bound: float) -> float:
    """The c in [0, 1] with |beta + c step|_1 = bound, for |beta|_1 < bound <= |beta + step|_1
    (bisection: the norm is convex in c, below the bound at 0 and above it at 1)."""
    lo, hi = 0.0, 1.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if float(np.abs(beta + mid * step).sum()) <= bound:
            lo = mid
        else:
            hi = mid
    return lo
