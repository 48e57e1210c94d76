r"""Starting paths for geodesic solves: vertex-linear, rotation-aware and NRIC blends.

For large articulations the vertex-linear blend shrinks and folds the moving parts (its path
energy can be several times the geodesic's, almost all of it bending). The rotation-aware blend
interpolates the deformation of every face in polar form, A_f = R_f S_f:
    T_f(t) = exp(t log R_f) ((1 - t) I + t S_f),
then reconstructs the shape whose edges best match the blended edges in the least-squares sense
    min_x sum_f a_f sum_{(i, j) in f} |x_i - x_j - T_f(t) (a_i - a_j)|^2
(one sparse Poisson-type solve, factorised once for all t), with the mass centre blended linearly.

The NRIC blend (`nric_blend`) interpolates the rotation-invariant coordinates instead, edge lengths
and dihedral angles, and reconstructs each shape from them by nonlinear least squares (sparse
Levenberg-Marquardt) started from the rotation blend. It matches the bending of the end shapes far
better, and starts with a much lower path energy than either blend
(benchmarks/bench_initial_paths.py).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial.transform import Rotation

from ..errors import FactorizationError, ParameterError, SolverError
from ..mesh.rigid import align_rigidly
from ..mesh.topology import Topology, face_areas, lumped_masses
from ..solvers.linear_solvers import SPDSolver


def linear_blend(a: np.ndarray, b: np.ndarray, ts, faces: np.ndarray) -> np.ndarray:
    """(1 - t) a + t b' for each t, b' = b rigidly aligned to a: (len(ts), M, 3)."""
    b = align_rigidly(b, a, faces)
    ts = np.asarray(ts, dtype=np.float64)
    return (1.0 - ts)[:, None, None] * a + ts[:, None, None] * b


def _face_frames(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3, 3) columns e1, e2 and the normal scaled to length sqrt(|e1 x e2|)."""
    p = x[faces]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    n = np.cross(e1, e2)
    n /= np.sqrt(np.linalg.norm(n, axis=1, keepdims=True))
    return np.stack([e1, e2, n], axis=2)


def rotation_blend(a: np.ndarray, b: np.ndarray, ts, faces: np.ndarray) -> np.ndarray:
    """Shapes at parameters ts between a (t = 0) and b (t = 1), blending per-face rotations and
    stretches (see the module docstring); b is aligned to a first. Returns (len(ts), M, 3)."""
    a = np.asarray(a, dtype=np.float64)
    b = align_rigidly(np.asarray(b, dtype=np.float64), a, faces)
    ts = np.atleast_1d(np.asarray(ts, dtype=np.float64))
    A = _face_frames(b, faces) @ np.linalg.inv(_face_frames(a, faces))
    u, sigma, vt = np.linalg.svd(A)
    flip = np.linalg.det(u @ vt) < 0
    u[flip, :, 2] *= -1
    sigma[flip, 2] *= -1
    R = u @ vt
    S = np.einsum("fji,fj,fjk->fik", vt, sigma, vt)
    rotvec = Rotation.from_matrix(R).as_rotvec()

    # Least-squares edge matching: half-edges (i -> j) of every face, weighted by the face area.
    n_vertices, F = a.shape[0], faces.shape[0]
    i = faces.ravel()
    j = np.roll(faces, -1, axis=1).ravel()
    w = np.repeat(face_areas(a, faces), 3)
    rows = np.arange(3 * F)
    D = sp.csr_matrix(
        (np.r_[np.ones(3 * F), -np.ones(3 * F)], (np.r_[rows, rows], np.r_[i, j])),
        shape=(3 * F, n_vertices),
    )
    L = (D.T @ sp.diags(w) @ D).tocsc()
    keep = np.arange(1, n_vertices)  # vertex 0 carries the translation; fixed, then re-centred
    solve = spla.splu(L[keep][:, keep]).solve
    rest = a[i] - a[j]
    m = lumped_masses(a, faces)
    centre_a, centre_b = m @ a / m.sum(), m @ b / m.sum()

    out = np.empty((ts.size,) + a.shape)
    for n, t in enumerate(ts):
        Rt = Rotation.from_rotvec(t * rotvec).as_matrix()
        Tt = Rt @ ((1.0 - t) * np.eye(3) + t * S)
        target = np.einsum("fij,fkj->fki", Tt, rest.reshape(F, 3, 3)).reshape(3 * F, 3)
        rhs = D.T @ (w[:, None] * target)
        x = np.zeros_like(a)
        x[keep] = solve(rhs[keep])
        centre = (1.0 - t) * centre_a + t * centre_b
        out[n] = x - m @ x / m.sum() + centre
    return out


# --- blending in rotation-invariant coordinates (edge lengths and dihedral angles) ----------------


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - angle, 2.0 * np.pi)


def _edge_lengths(x: np.ndarray, edges: np.ndarray) -> np.ndarray:
    return np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1)


def _dihedral_angles(x: np.ndarray, hinges: np.ndarray, with_gradient: bool = False):
    """Signed dihedral angles of the hinges (i, j, k, l) (as `shell_energy.dihedral_angle`), and
    with_gradient: their gradients (H, 4, 3) with respect to x_i, x_j, x_k, x_l (closed form: the
    opposite vertices move along their face normals over the face heights, the edge vertices take
    the balancing parts in the ratio of the opposite vertices' projections onto the edge)."""
    x0, x1, x2, x3 = (x[hinges[:, c]] for c in range(4))
    e = x1 - x0
    n0 = np.cross(e, x2 - x0)
    n1 = np.cross(x3 - x1, e)
    le2 = np.einsum("ij,ij->i", e, e)
    le = np.sqrt(le2)
    theta = np.arctan2(
        np.einsum("ij,ij->i", np.cross(n0, n1), e) / le, np.einsum("ij,ij->i", n0, n1)
    )
    if not with_gradient:
        return theta
    g2 = -(le / np.einsum("ij,ij->i", n0, n0))[:, None] * n0
    g3 = -(le / np.einsum("ij,ij->i", n1, n1))[:, None] * n1
    s2 = (np.einsum("ij,ij->i", x2 - x0, e) / le2)[:, None]
    s3 = (np.einsum("ij,ij->i", x3 - x0, e) / le2)[:, None]
    g1 = -(s2 * g2 + s3 * g3)
    g0 = -(g2 + g3) - g1
    return theta, np.stack([g0, g1, g2, g3], axis=1)


def _face_areas_and_gradients(x: np.ndarray, faces: np.ndarray):
    """Face areas (F,) and their gradients (F, 3, 3): dA/dx_c = n / 2 x (x_{c+2} - x_{c+1})."""
    p = x[faces]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    double_area = np.linalg.norm(normal, axis=1)
    unit = normal / double_area[:, None]
    grad = 0.5 * np.cross(unit[:, None, :], np.roll(p, -2, axis=1) - np.roll(p, -1, axis=1))
    return 0.5 * double_area, grad


def _heron(l0: np.ndarray, l1: np.ndarray, l2: np.ndarray) -> np.ndarray:
    """Triangle areas from side lengths (Kahan's stable form of Heron's formula)."""
    s = np.sort(np.stack([l0, l1, l2]), axis=0)[::-1]  # a >= b >= c
    a, b, c = s
    prod = (a + (b + c)) * (c - (a - b)) * (c + (a - b)) * (a + (b - c))
    return 0.25 * np.sqrt(np.maximum(prod, 0.0))


class _NormalEquations:
    """Fixed sparse pattern of J^T J for residuals on elements (edges, faces, hinges: index arrays
    (n_el, k) of vertices), 3 x 3 blocks on the vertex pairs the elements couple, CSR with sorted
    columns; the outer products of the element rows are summed into its data by one `bincount`.
    The symbolic analysis of the sparse Cholesky is done once (`SPDSolver`)."""

    def __init__(self, elements: list[np.ndarray], n_vertices: int):
        M = n_vertices
        comp = np.arange(3)
        keys = np.unique(
            np.concatenate(
                [np.arange(M) * (M + 1)]
                + [(el[:, :, None] * M + el[:, None, :]).ravel() for el in elements]
            )
        )
        rows, cols = keys // M, keys % M
        degree = np.bincount(rows, minlength=M)
        start = np.r_[0, np.cumsum(degree)[:-1]]

        def slot(i, block, ci, cj):
            """Data index of entry (3 i + ci, 3 j + cj), block = index of the pair (i, j) in keys:
            row 3 i + ci holds 3 deg(i) entries, the columns of i's neighbours j in order."""
            return 9 * start[i] + 3 * ci * degree[i] + 3 * (block - start[i]) + cj

        block = np.arange(keys.size)
        self.n = 3 * M
        self.nnz = 9 * keys.size
        self.indptr = np.r_[0, np.cumsum(np.repeat(3 * degree, 3))]
        self.indices = np.empty(self.nnz, dtype=np.int64)
        pos = slot(rows[:, None, None], block[:, None, None], comp[:, None], comp)
        self.indices[pos.ravel()] = np.broadcast_to(
            3 * cols[:, None, None] + comp, pos.shape
        ).ravel()
        self.diag_slots = slot(
            np.arange(M)[:, None],
            np.searchsorted(keys, np.arange(M) * (M + 1))[:, None],
            comp,
            comp,
        ).ravel()
        slots, dofs = [], []
        for el in elements:
            k = el.shape[1]
            i = np.broadcast_to(el[:, :, None], (el.shape[0], k, k))
            b = np.searchsorted(keys, el[:, :, None] * M + el[:, None, :])
            s = slot(
                i[:, :, None, :, None],
                b[:, :, None, :, None],
                comp[:, None, None],
                comp,
            )  # (n_el, k, 3, k, 3)
            slots.append(s.ravel())
            dofs.append((3 * el[:, :, None] + comp).ravel())
        self._slots = np.concatenate(slots)
        self._dofs = np.concatenate(dofs)
        self.solver = SPDSolver(self.matrix(np.ones(self.nnz)), check_symmetric=False)

    def matrix(self, data: np.ndarray) -> sp.csr_matrix:
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))

    def assemble(self, residuals: list[np.ndarray], jacobians: list[np.ndarray]):
        """(J^T J data, J^T r) for per-element residuals (n_el,) and Jacobian rows (n_el, 3 k)."""
        outer = np.concatenate([np.einsum("ei,ej->eij", j, j).ravel() for j in jacobians])
        data = np.bincount(self._slots, weights=outer, minlength=self.nnz)
        jr = np.concatenate(
            [(j * r[:, None]).ravel() for r, j in zip(residuals, jacobians, strict=True)]
        )
        return data, np.bincount(self._dofs, weights=jr, minlength=self.n)


#: Default relative weight of dihedral-angle errors (radians) against relative edge-length errors
#: in `nric_blend` (see there).
NRIC_BENDING_WEIGHT = 1.0
#: Default weight of the log face-area errors (a barrier against degenerate triangles).
NRIC_AREA_WEIGHT = 0.25


class _NRICProblem:
    """Weighted residuals of edge lengths, log face areas and dihedral angles against targets:
    r_e = sqrt(w_e) (|x_i - x_j| - l_e) / l_e,   r_f = sqrt(w_f) log(A_f(x) / A_f),
    r_h = sqrt(w_h) wrap(theta_h(x) - theta_h)."""

    def __init__(self, edges, faces, hinges, length, area, theta, w_edge, w_face, w_hinge):
        self.edges, self.faces, self.hinges = edges, faces, hinges
        self.length, self.area, self.theta = length, area, theta
        self.s_edge = np.sqrt(w_edge) / length
        self.s_face = np.sqrt(w_face)
        self.s_hinge = np.sqrt(w_hinge)

    def residuals(self, x, with_jacobian=False):
        d = x[self.edges[:, 0]] - x[self.edges[:, 1]]
        lengths = np.linalg.norm(d, axis=1)
        re = self.s_edge * (lengths - self.length)
        areas, area_grad = _face_areas_and_gradients(x, self.faces)
        with np.errstate(divide="ignore", invalid="ignore"):
            rf = self.s_face * np.log(areas / self.area)
        if not with_jacobian:
            rh = self.s_hinge * _wrap(_dihedral_angles(x, self.hinges) - self.theta)
            return [re, rf, rh]
        angles, angle_grad = _dihedral_angles(x, self.hinges, with_gradient=True)
        rh = self.s_hinge * _wrap(angles - self.theta)
        u = (self.s_edge / lengths)[:, None] * d
        je = np.concatenate([u, -u], axis=1)
        jf = (self.s_face / areas)[:, None] * area_grad.reshape(-1, 9)
        jh = self.s_hinge[:, None] * angle_grad.reshape(-1, 12)
        return [re, rf, rh], [je, jf, jh]


def _objective(residuals: list[np.ndarray]) -> float:
    f = float(sum(np.sum(r * r) for r in residuals))
    return f if np.isfinite(f) else np.inf


def _levenberg_marquardt(problem: _NRICProblem, system: _NormalEquations, x0, max_iter, rtol):
    """Levenberg-Marquardt (Gauss-Newton with Marquardt's diagonal damping) from x0 for
    min_x sum r(x)^2. The rigid motions are null directions of J^T J; a tiny multiple of the
    identity in the damping keeps the system definite (the gradient is orthogonal to them, so the
    steps have no rigid part to speak of). Stops when a step decreases the objective by less than
    rtol relatively, or when no damped step decreases it. Returns (x, objective, iterations)."""
    x = x0.copy()
    residuals, jacobians = problem.residuals(x, with_jacobian=True)
    f = _objective(residuals)
    if not np.isfinite(f):
        raise SolverError("nric_blend: the starting shape has degenerate faces")
    lam, nu = 1e-3, 2.0
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007
        if f == 0.0:
            break
        data, grad = system.assemble(residuals, jacobians)
        diag = data[system.diag_slots]
        floor = 1e-9 * diag.mean()
        accepted = False
        while lam < 1e10:
            damped = data.copy()
            damped[system.diag_slots] += lam * diag + floor
            try:
                step = system.solver.factorize(system.matrix(damped)).solve(-grad)
            except FactorizationError:
                lam, nu = lam * nu, 2.0 * nu
                continue
            trial = x + step.reshape(x.shape)
            f_trial = _objective(problem.residuals(trial)) if np.all(np.isfinite(trial)) else np.inf
            # decrease predicted by the Gauss-Newton model |r + J step|^2
            predicted = -(2.0 * grad @ step + step @ (system.matrix(data) @ step))
            if f_trial < f and predicted > 0:
                accepted = True
                break
            lam, nu = lam * nu, 2.0 * nu
        if not accepted:  # no damped step decreases f: (numerically) stationary
            break
        decrease = f - f_trial
        rho = decrease / predicted
        lam = max(lam * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), 1e-12)  # Nielsen's update
        nu = 2.0
        x, f = trial, f_trial
        residuals, jacobians = problem.residuals(x, with_jacobian=True)
        if decrease <= rtol * (f + decrease):
            break
    return x, f, it


def nric_blend(
    a: np.ndarray,
    b: np.ndarray,
    ts,
    faces: np.ndarray,
    *,
    bending_weight: float = NRIC_BENDING_WEIGHT,
    area_weight: float = NRIC_AREA_WEIGHT,
    max_iter: int = 50,
    rtol: float = 1e-3,
) -> np.ndarray:
    r"""Shapes at parameters ts between a (t = 0) and b (t = 1) blended in rotation-invariant
    coordinates (NRIC): edge lengths and dihedral angles are interpolated linearly,
        l*(t) = (1 - t) l_a + t l_b,   theta*(t) = theta_a + t wrap(theta_b - theta_a),
    and each shape is reconstructed by nonlinear least squares (Levenberg-Marquardt, sparse
    Cholesky of the normal equations), started from `rotation_blend`:
        min_x sum_e A_e / Abar ((|x_i - x_j| - l*_e) / l*_e)^2
              + area_weight sum_f a_f / (4 Abar) log(A_f(x) / a_f)^2
              + bending_weight sum_h l*_h^2 / (a_h + a_h') wrap(theta_h(x) - theta*_h)^2,
    with a_f the areas of the target triangles (Heron, from l*), A_e a third of the target areas
    of the faces at edge e, Abar its mean: the stiffness pattern of the shell energy (area-weighted
    strains, bending weighted by |e|^2 / (a_f + a_f')), scale invariant. The log-area term keeps
    triangles from degenerating where the targets disagree. Each shape is then moved rigidly onto
    the rotation blend and its mass centre placed at the linear blend of the end shapes' centres
    (b aligned to a first). Returns (len(ts), M, 3).

    Raises ParameterError for targets without valid triangles (t far outside [0, 1]) and
    SolverError when a reconstruction does not give finite vertices.
    """
    for name, value in (("bending_weight", bending_weight), ("area_weight", area_weight)):
        if not (np.isfinite(value) and value >= 0):
            raise ParameterError(f"{name} must be a finite number >= 0, got {value}")
    a = np.asarray(a, dtype=np.float64)
    b = align_rigidly(np.asarray(b, dtype=np.float64), a, faces)
    ts = np.atleast_1d(np.asarray(ts, dtype=np.float64))
    faces = np.asarray(faces, dtype=np.int64)
    n_vertices = a.shape[0]
    topo = Topology.from_faces(faces, n_vertices)
    edges, hinges = np.asarray(topo.edges), np.asarray(topo.hinges)
    starts = rotation_blend(a, b, ts, faces)
    system = _NormalEquations([edges, faces, hinges], n_vertices)

    edge_keys = edges[:, 0] * n_vertices + edges[:, 1]

    def edge_ids(i, j):
        return np.searchsorted(edge_keys, np.minimum(i, j) * n_vertices + np.maximum(i, j))

    face_edges = edge_ids(faces, np.roll(faces, -1, axis=1))  # (F, 3)
    hinge_edges = edge_ids(hinges[:, 0], hinges[:, 1])
    length_a, length_b = _edge_lengths(a, edges), _edge_lengths(b, edges)
    theta_a = _dihedral_angles(a, hinges)
    dtheta = _wrap(_dihedral_angles(b, hinges) - theta_a)
    m = lumped_masses(a, faces)
    centre_a, centre_b = m @ a / m.sum(), m @ b / m.sum()

    out = np.empty((ts.size,) + a.shape)
    for n, t in enumerate(ts):
        length = (1.0 - t) * length_a + t * length_b
        area = _heron(*length[face_edges].T) if length.min() > 0 else np.zeros(1)
        if not area.min() > 0:
            raise ParameterError(
                f"nric_blend: at t = {t} the target edge lengths form no valid triangles "
                "(extrapolated too far beyond [0, 1])"
            )
        theta = theta_a + t * dtheta
        edge_area = np.bincount(face_edges.ravel(), np.repeat(area / 3.0, 3), edges.shape[0])
        mean = edge_area.mean()
        problem = _NRICProblem(
            edges,
            faces,
            hinges,
            length,
            area,
            theta,
            w_edge=edge_area / mean,
            w_face=area_weight * area / (4.0 * mean),
            w_hinge=bending_weight * length[hinge_edges] ** 2 / area[topo.hinge_faces].sum(axis=1),
        )
        x, _, _ = _levenberg_marquardt(problem, system, starts[n], max_iter, rtol)
        if not np.all(np.isfinite(x)):
            raise SolverError(f"nric_blend: reconstruction at t = {t} gave non-finite vertices")
        x = align_rigidly(x, starts[n], faces)
        out[n] = x - m @ x / m.sum() + (1.0 - t) * centre_a + t * centre_b
    return out


INITIAL_PATHS = {"linear": linear_blend, "rotation": rotation_blend, "nric": nric_blend}
