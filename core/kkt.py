r"""Newton steps under the rigid gauge: the saddle-point (KKT) system, solved exactly by Cholesky.

Solves   [H  C^T] [dx]   [r]
         [C   0 ] [lam] = [0]
for a symmetric H (positive definite on ker C) without factorising the indefinite KKT matrix.
A = H + alpha E E^T, with E the unit columns of the coordinates of 3 far-apart vertices per free
shape, is positive definite (a rigid motion that fixes 3 non-collinear points is zero), so it has a
sparse Cholesky factor. With U = [E, C^T] and Z = A^{-1} U the exact KKT solution is
    dx = A^{-1} r + Z w,    (U^T Z - D) w = -U^T A^{-1} r,    D = diag(I / alpha, 0),
a dense system of 15 unknowns per free shape (Sherman-Morrison-Woodbury on the pinning).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from .errors import FactorizationError
from .linear_solvers import factorize_spd


def far_apart_vertices(x: np.ndarray) -> np.ndarray:
    """Three well-spread, non-collinear vertex ids of a shape x (M, 3)."""
    c = x.mean(0)
    v0 = int(np.argmax(np.linalg.norm(x - c, axis=1)))
    v1 = int(np.argmax(np.linalg.norm(x - x[v0], axis=1)))
    axis = (x[v1] - x[v0]) / np.linalg.norm(x[v1] - x[v0])
    rel = x - x[v0]
    off_line = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
    v2 = int(np.argmax(off_line))
    return np.array([v0, v1, v2])


class GaugedSystem:
    """Factorisation of one KKT matrix; `solve(r)` returns (dx, lam).

    H: (n, n) sparse symmetric; C: (m, n) dense constraint rows; pinned_dofs: dof indices (9 per free
    shape) whose pinning makes H + alpha E E^T definite.
    """

    def __init__(self, H: sp.spmatrix, C: np.ndarray, pinned_dofs: np.ndarray, backend=None):
        n = H.shape[0]
        diag = H.diagonal()
        alpha = float(np.mean(np.abs(diag))) or 1.0
        pin = np.zeros(n)
        pin[pinned_dofs] = alpha
        A = (H + sp.diags(pin)).tocsr()
        self.factor = factorize_spd(A, backend=backend)
        self.n, self.C = n, C
        E = np.zeros((n, pinned_dofs.size))
        E[pinned_dofs, np.arange(pinned_dofs.size)] = 1.0
        self.U = np.hstack([E, C.T])
        self.Z = self.factor.solve(self.U)
        D = np.zeros(self.U.shape[1])
        D[: pinned_dofs.size] = 1.0 / alpha
        S = self.U.T @ self.Z - np.diag(D)
        if not np.all(np.isfinite(S)) or np.linalg.cond(S) > 1e14:
            raise FactorizationError(
                "gauge system is singular: the constraints do not fix the rigid motions"
            )
        self._schur = scipy.linalg.lu_factor(S)
        self.n_pinned = pinned_dofs.size

    def solve(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y = self.factor.solve(r)
        w = -scipy.linalg.lu_solve(self._schur, self.U.T @ y)
        dx = y + self.Z @ w
        lam = -w[self.n_pinned :]
        return dx, lam
