r"""First derivatives of the projection's parts at a fixed scale rho (the linearised P[s]).

Rescaling. `rescale_path` gives nodes y_0 = mean, y_1, ..., y_N of I(mean, q, t) (h = t / N):
    h < 1:  (1 - h) W_,2[mean, y_1] + h W_,1[y_1, q] = 0               (eq. 24 point)
    h > 1:  (h - 1) W_,2[mean, q] + W_,1[q, y_1] = 0                   (fractional shooting)
    h = 1:  y_1 = q
    k >= 1: W_,2[y_{k-1}, y_k] + W_,1[y_k, y_{k+1}] = 0                (discrete geodesic, eq. 23)
Differentiating each equation gives dy_{k+1} from dy_{k-1}, dy_k: one sparse solve per node, with
W_,12 at that node (the shooting's Jacobian, unsymmetric: gauge rows and columns dropped as in
`shooting.py`), for all directions dq at once. Each node's rigid part is arbitrary (every
equation is invariant under a rigid motion of either neighbour, covariant in its own node); the
end node's is fixed by linearising its alignment onto the mean (mass-weighted, `rigid.py`).
Along t (q fixed, N fixed: h = t / N moves) only y_1's equation depends on h directly:
    h < 1:  M dy_1/dh = W_,2[mean, y_1] - W_,1[y_1, q],  M = (1 - h) W_,22[mean, y_1] + h W_,11[y_1, q]
    h > 1:  W_,12[q, y_1] dy_1/dh = -W_,2[mean, q]
and dy_1/dt = dy_1/dh / N is carried along the path by the same recursion (one more column).
N = ceil(t dist(mean, q) / step) is piecewise constant in t: the derivative is that of the path
with N steps, and I(mean, q, t) jumps where N changes (the discretisation's error, small).

Projection at a fixed scale. For s_loc = I(mean, s, rho) and q = q[beta] the interior minimiser
of W[s_loc, q[beta]] (the local projection, Tq = dq/dbeta):
    ds_loc = -M^{-1} rho W_,12[s_loc, s] ds,   M = (1 - rho) W_,22[mean, s_loc] + rho W_,11[s_loc, s]
    dbeta  = -G^{-1} Tq W_,21[s_loc, q] ds_loc,  G = Tq W_,22[s_loc, q] Tq^T  (Gauss-Newton)
so dbeta = Pi ds with the (J, 3M) matrix Pi (G's Gauss-Newton form drops the term of W_,2 times
the second derivative of q, small where the local projection fits well).
"""

from __future__ import annotations

import numpy as np

from ..errors import FactorizationError, SolverError
from ..geodesics.shooting import factorize_reduced_jacobian
from ..mesh.rigid import rigid_alignment, rigid_constraint_matrix
from ..mesh.topology import lumped_masses
from ..solvers.gauge import gauge_dofs, rigid_fields
from ..solvers.newton import ReducedSystem

_ALL = ("11", "12", "22")


def _csr(energy, blocks):
    return energy.pattern.to_csr(blocks)


def _solve_gauged_symmetric(H, R: np.ndarray, x: np.ndarray, what: str) -> np.ndarray:
    """X with H X = R for H symmetric PSD whose null space is the rigid motions at x (R's columns
    orthogonal to them); the gauge dofs of x are held at zero."""
    fixed = gauge_dofs(x)
    system = ReducedSystem(H, fixed, None, shared=False)
    try:
        factor = system.solver.factorize(system.matrix(H, 0.0))
    except FactorizationError as exc:
        raise SolverError(f"{what}: the Hessian is not positive definite ({exc})") from exc
    R = np.array(R, dtype=np.float64)
    R[fixed] = 0.0
    X = factor.solve(R)
    X[fixed] = 0.0
    return X


def _solve_gauged_unsymmetric(J, R: np.ndarray, rows_at: np.ndarray, cols_at: np.ndarray, what):
    """X with J X = R, dropping the 6 dependent equations (gauge dofs of rows_at) and the 6 rigid
    unknowns (gauge dofs of cols_at, held at zero), as the shooting's Newton does."""
    n = J.shape[0]
    keep_rows = np.setdiff1d(np.arange(n), gauge_dofs(rows_at))
    keep_cols = np.setdiff1d(np.arange(n), gauge_dofs(cols_at))
    lu = factorize_reduced_jacobian(J, keep_rows, keep_cols, what)
    X = np.zeros((n, R.shape[1]))
    X[keep_cols] = lu.solve(np.ascontiguousarray(R[keep_rows]))
    return X


def linearised_alignment(dx: np.ndarray, x: np.ndarray, ref: np.ndarray, faces) -> np.ndarray:
    """dx (k, M, 3) of shapes x aligned onto ref (mass-weighted), made to satisfy the linearised
    alignment: dx minus the rigid field at x that restores C_ref dx = 0 (`rigid_constraint_matrix`)."""
    C = rigid_constraint_matrix(ref, faces)
    F = rigid_fields(x)
    flat = dx.reshape(dx.shape[0], -1)
    a = np.linalg.solve(C @ F, C @ flat.T)
    return (flat - (F @ a).T).reshape(dx.shape)


def rescaling_tangents(
    energy,
    mean: np.ndarray,
    q: np.ndarray,
    t: float,
    nodes: list[np.ndarray],
    dq: np.ndarray,
    scale: bool = False,
) -> np.ndarray:
    """d I(mean, q, t) along the directions dq (k, M, 3) of q, at fixed t; `nodes` are
    `rescale_path(energy, mean, q, t, ...)`'s result (see the module docstring). (k, M, 3);
    with `scale`, (k + 1, M, 3): the last entry d I / dt at the path's number of steps (zero at
    t = 1, where the path is q itself)."""
    faces = energy.topology.faces
    steps = len(nodes) - 1
    h = t / steps
    # rescale_path aligns q onto the mean first: rotate the directions with it
    R, _ = rigid_alignment(q, mean, lumped_masses(mean, faces))
    dq = np.asarray(dq, dtype=np.float64) @ R.T
    q = q @ R.T
    k = dq.shape[0]
    D_q = dq.reshape(k, -1).T  # (3M, k)
    if t - 1.0 < 1e-12:
        out = linearised_alignment(dq, q, mean, faces)
        return np.concatenate([out, np.zeros((1,) + q.shape)]) if scale else out
    y1 = nodes[1]
    if abs(h - 1.0) < 1e-12:
        # y_1 = q; along h, the h < 1 equation at h = 1: W_,11[q, q] dy_1/dh = W_,2[mean, q]
        d1 = D_q
        if scale:
            h11 = _csr(energy, energy.hessian_blocks(q, q, _ALL)[0])
            g = energy.grad2(mean, q).reshape(-1, 1)
            d1 = np.hstack([d1, _solve_gauged_symmetric(h11, g, q, "rescaling derivative")])
    elif h < 1.0:
        h11, h12 = energy.hessian_blocks(y1, q, _ALL)[:2]
        h22_mean = energy.hessian_blocks(mean, y1, _ALL)[2]
        M = _csr(energy, (1.0 - h) * h22_mean + h * h11)
        rhs = -h * (_csr(energy, h12) @ D_q)
        if scale:
            g = (energy.grad2(mean, y1) - energy.grad1(y1, q)).reshape(-1, 1)
            rhs = np.hstack([rhs, g])
        d1 = _solve_gauged_symmetric(M, rhs, y1, "rescaling derivative")
    else:
        h22_mean = energy.hessian_blocks(mean, q, _ALL)[2]
        h11, h12 = energy.hessian_blocks(q, y1, _ALL)[:2]
        rhs = -(_csr(energy, (h - 1.0) * h22_mean + h11) @ D_q)
        if scale:
            rhs = np.hstack([rhs, -energy.grad2(mean, q).reshape(-1, 1)])
        d1 = _solve_gauged_unsymmetric(_csr(energy, h12), rhs, q, y1, "rescaling derivative")
    if scale:
        d1[:, -1] /= steps  # dy_1/dt = dy_1/dh dh/dt
        k += 1
    D = [np.zeros_like(d1), d1]
    prev = energy.hessian_blocks(nodes[0], nodes[1], _ALL)  # blocks of the pair (y_0, y_1)
    for j in range(1, steps):
        cur = energy.hessian_blocks(nodes[j], nodes[j + 1], _ALL)
        # W_,21[y_{j-1}, y_j] dy_{j-1} + (W_,22[y_{j-1}, y_j] + W_,11[y_j, y_{j+1}]) dy_j
        rhs = _csr(energy, prev[2] + cur[0]) @ D[j]
        if j > 1:
            rhs += _csr(energy, energy.pattern.transpose_data(prev[1])) @ D[j - 1]
        D.append(
            _solve_gauged_unsymmetric(
                _csr(energy, cur[1]), -rhs, nodes[j], nodes[j + 1], "rescaling derivative"
            )
        )
        prev = cur
    dP = D[-1].T.reshape((k,) + q.shape)
    return linearised_alignment(dP, nodes[-1], mean, faces)


def projection_jacobian(
    energy,
    mean: np.ndarray,
    s: np.ndarray,
    s_loc: np.ndarray | None,
    rho: float,
    q: np.ndarray,
    Tq: np.ndarray,
) -> np.ndarray:
    """Pi (J, 3M): d beta / d s of the local projection at the fixed scale rho (module
    docstring); s_loc = I(mean, s, rho) (None when rho = 1: s itself), q its local projection,
    Tq = dq/dbeta (J, M, 3) there."""
    J = Tq.shape[0]
    T = Tq.reshape(J, -1)
    sl = s if s_loc is None else s_loc
    _, h12_q, h22_q = energy.hessian_blocks(sl, q, _ALL)
    A1 = _csr(energy, h12_q) @ T.T  # W_,12[s_loc, q] Tq^T, (3M, J)
    G = T @ (_csr(energy, h22_q) @ T.T)
    if s_loc is None:
        # s_loc = s: dbeta = -G^{-1} Tq W_,21[s, q] ds
        return -np.linalg.solve(0.5 * (G + G.T), A1.T)
    h11_s, h12_s, _ = energy.hessian_blocks(sl, s, _ALL)
    h22_mean = energy.hessian_blocks(mean, sl, _ALL)[2]
    M = _csr(energy, (1.0 - rho) * h22_mean + rho * h11_s)
    V = _solve_gauged_symmetric(M, A1, sl, "projection derivative")  # M^{-1} A1
    # dbeta = G^{-1} A1^T M^{-1} rho W_,12[s_loc, s] ds  (the two minus signs cancel)
    Pi_T = rho * (_csr(energy, h12_s).T @ V)
    return np.linalg.solve(0.5 * (G + G.T), Pi_T.T)
