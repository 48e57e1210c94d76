"""Sparse SPD factorisation backends (core.linear_solvers), and the rigid gauge fixed by eliminating
6 dofs per free shape (core.gauge + core.newton.ReducedSystem) on top of them."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import random_closed_mesh, random_open_mesh
from shellpga.core.energy.shell_energy import ShellEnergy
from shellpga.core.errors import FactorizationError, SolverError
from shellpga.core.geodesics.path_energy import PathObjective
from shellpga.core.mesh.demo_shapes import tube_vertices
from shellpga.core.mesh.rigid import rigid_constraint_matrix
from shellpga.core.solvers import linear_solvers as ls
from shellpga.core.solvers.gauge import (
    far_apart_vertices,
    gauge_dofs,
    rigid_fields,
    stacked_gauge_dofs,
)
from shellpga.core.solvers.newton import ReducedSystem

BACKENDS = ls.available_backends()


def rel_residual(A, x, b):
    return np.linalg.norm(A @ x - b) / np.linalg.norm(b)


def random_spd(n=300, density=0.01, seed=0):
    rng = np.random.default_rng(seed)
    B = sp.random(n, n, density=density, random_state=rng)
    return (B @ B.T + 0.1 * sp.eye(n)).tocsr()


def random_indefinite_positive_diagonal(n=200, seed=1):
    """Symmetric, positive diagonal, but indefinite (the diagonal test alone does not catch it)."""
    A = random_spd(n, seed=seed).tolil()
    A[3, 7] = A[7, 3] = 2.0 * np.sqrt(A[3, 3] * A[7, 7])  # 2x2 minor with negative determinant
    return A.tocsr()


def edge_length_jacobian(x, edges):
    """(E, 3M) Jacobian of the edge lengths |x_j - x_i|: J r = 0 for every infinitesimal rigid
    motion r, and (for a closed convex triangulated surface, infinitesimally rigid by Dehn's
    theorem) for nothing else."""
    d = x[edges[:, 1]] - x[edges[:, 0]]
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    E = edges.shape[0]
    rows = np.repeat(np.arange(E), 6)
    cols = np.concatenate([3 * edges[:, :1] + np.arange(3), 3 * edges[:, 1:] + np.arange(3)], 1)
    vals = np.concatenate([-u, u], 1)
    return sp.csr_matrix((vals.ravel(), (rows, cols.ravel())), shape=(E, 3 * x.shape[0]))


def reduced_step(H, g, fixed, backend, tau=0.0):
    """The Newton step of core.newton: gauge dofs eliminated, dx = 0 there."""
    system = ReducedSystem(H, fixed, backend)
    g = np.array(g, dtype=np.float64)
    g[fixed] = 0.0
    dx = system.solver.factorize(system.matrix(H, tau)).solve(-g)
    dx[fixed] = 0.0
    return dx


def dense_kkt_step(H, C, g):
    """dx of [[H, C^T], [C, 0]] [dx; lam] = [-g; 0], dense."""
    n, m = H.shape[0], C.shape[0]
    K = np.block([[H.toarray(), C.T], [C, np.zeros((m, m))]])
    return np.linalg.solve(K, np.concatenate([-g, np.zeros(m)]))[:n]


def off_rigid(d, R):
    """The part of d orthogonal to the column span of R (least-squares projection residual)."""
    return d - R @ np.linalg.lstsq(R, d, rcond=None)[0]


@pytest.fixture(scope="module")
def spring_path():
    """Two free closed shapes (perturbed icospheres, 42 vertices each, one topology) and a sparse
    PSD Hessian whose null space is exactly their 12 rigid motions:
    H = diag(J1^T J1, J2^T J2) + 0.3 [J1, -J2]^T [J1, -J2], J_k the edge-length Jacobians (the
    spring-network Hessian at rest, plus a rigid-invariant coupling of the two shapes).
    Returns (H, shapes (2, M, 3), faces)."""
    x1, top = random_closed_mesh(seed=0)
    x2, _ = random_closed_mesh(seed=5, noise=0.05)
    J1, J2 = edge_length_jacobian(x1, top.edges), edge_length_jacobian(x2, top.edges)
    coupling = sp.hstack([J1, -J2])
    H = sp.block_diag([J1.T @ J1, J2.T @ J2]) + 0.3 * (coupling.T @ coupling)
    H = H.tocsr()
    H.sort_indices()
    return H, np.stack([x1, x2]), top.faces


@pytest.fixture(scope="module")
def closed_shell_hessian(closed_mesh):
    """(x, W_,22[x, x]) of a perturbed icosphere: PSD, null space = the 6 rigid motions."""
    x, top = closed_mesh
    return x, ShellEnergy(top).hess22(x, x).tocsr()


# --- the SPD backends ---


def test_available_backends():
    assert "scipy" in BACKENDS
    assert ls.default_backend() == BACKENDS[0]
    assert list(BACKENDS) == [b for b in ls.BACKEND_PREFERENCE if b in BACKENDS]
    assert ls.BACKEND_PREFERENCE[0] == "cvxopt"
    with pytest.raises(ValueError, match="unknown backend"):
        ls.factorize_spd(random_spd(20), backend="nope")


@pytest.mark.parametrize("backend", BACKENDS)
def test_random_spd(backend):
    A = random_spd()
    f = ls.factorize_spd(A, backend)
    assert f.backend == backend
    rng = np.random.default_rng(2)
    b = rng.standard_normal(A.shape[0])
    x = f.solve(b)
    assert x.shape == b.shape
    assert rel_residual(A, x, b) < 1e-10
    B = rng.standard_normal((A.shape[0], 5))
    X = f.solve(B)
    assert X.shape == B.shape
    assert rel_residual(A, X, B) < 1e-10
    x2 = f.solve(B[:, 2])
    assert np.linalg.norm(X[:, 2] - x2) <= 1e-10 * np.linalg.norm(x2)


@pytest.mark.parametrize("backend", BACKENDS)
def test_mesh_hessian_plus_shift(backend, spring_path):
    H = spring_path[0]
    A = (H + 1e-6 * H.diagonal().mean() * sp.eye(H.shape[0])).tocsr()  # cond ~ 1e7
    b = np.random.default_rng(3).standard_normal(A.shape[0])
    x = ls.factorize_spd(A, backend).solve(b)
    assert rel_residual(A, x, b) < 1e-10


@pytest.mark.parametrize("backend", BACKENDS)
def test_not_positive_definite_raises(backend, spring_path):
    indefinite = random_indefinite_positive_diagonal()
    assert np.all(indefinite.diagonal() > 0)
    assert np.linalg.eigvalsh(indefinite.toarray())[0] < 0
    with pytest.raises(FactorizationError, match="not positive definite"):
        ls.factorize_spd(indefinite, backend)
    H = spring_path[0]  # PSD, singular: a slightly negative shift makes it indefinite
    A = (H - 1e-3 * H.diagonal().mean() * sp.eye(H.shape[0])).tocsr()
    with pytest.raises(FactorizationError, match="not positive definite"):
        ls.factorize_spd(A, backend)
    with pytest.raises(FactorizationError, match="diagonal entry 0"):
        ls.factorize_spd(-random_spd(30), backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_input(backend):
    A = random_spd(40).tolil()
    A[0, 5] += 1.0
    with pytest.raises(FactorizationError, match="not symmetric"):
        ls.factorize_spd(A.tocsr(), backend)
    with pytest.raises(FactorizationError, match="square"):
        ls.factorize_spd(sp.random(4, 5, density=0.5, format="csr"), backend)
    with pytest.raises(ValueError, match="right-hand side"):
        ls.factorize_spd(random_spd(40), backend).solve(np.ones(39))


@pytest.mark.parametrize("backend", BACKENDS)
def test_spd_solver_reuses_pattern(backend):
    A = random_spd(250, seed=4)
    solver = ls.SPDSolver(A, backend)
    assert solver.reuses_analysis == (backend in ("cvxopt", "pardiso", "qdldl"))
    b = np.random.default_rng(5).standard_normal(A.shape[0])
    first = solver.factorize(A)
    assert rel_residual(A, first.solve(b), b) < 1e-10
    A2 = (A + 3.0 * sp.eye(A.shape[0])).tocsr()  # diagonal already stored: same pattern
    second = solver.factorize(A2)
    assert rel_residual(A2, second.solve(b), b) < 1e-10
    with pytest.raises(SolverError, match="superseded"):
        first.solve(b)
    D = sp.diags(A.diagonal())
    indefinite = (D + 5.0 * (A - D)).tocsr()  # same pattern, positive diagonal
    assert np.all(indefinite.diagonal() > 0)
    assert np.linalg.eigvalsh(indefinite.toarray())[0] < 0
    with pytest.raises(FactorizationError, match="not positive definite"):
        solver.factorize(indefinite)
    with pytest.raises(ValueError, match="pattern"):
        solver.factorize(random_spd(250, seed=9))
    # same upper triangle, one extra (explicitly zero) entry below the diagonal: still refused
    i, j = 200, 3
    assert A[i, j] == 0
    coo = A.tocoo()
    lower_only = sp.csr_matrix(
        (np.append(coo.data, 0.0), (np.append(coo.row, i), np.append(coo.col, j))), shape=A.shape
    )
    assert lower_only.nnz == A.nnz + 1
    with pytest.raises(ValueError, match="pattern"):
        solver.factorize(lower_only)
    third = solver.factorize(A)  # usable again after failures
    assert rel_residual(A, third.solve(b), b) < 1e-10
    B = np.random.default_rng(6).standard_normal((A.shape[0], 3))
    assert rel_residual(A, third.solve(B), B) < 1e-10


def test_scipy_pivot_signs_give_inertia():
    """SuperLU in SymmetricMode without pivoting is an LDL^T: diag(U) has the inertia of A."""
    import scipy.sparse.linalg as spla

    A = (random_spd(120, density=0.05, seed=7) - 1.5 * sp.eye(120)).tocsc()
    lu = spla.splu(
        A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
    )
    assert np.array_equal(lu.perm_r, lu.perm_c)
    assert np.sum(lu.U.diagonal() < 0) == np.sum(np.linalg.eigvalsh(A.toarray()) < 0) > 0


# --- the gauge: 6 eliminated dofs per free shape ---


@pytest.mark.parametrize("backend", BACKENDS)
def test_gauge_elimination_makes_shell_hessian_pd(backend, closed_shell_hessian):
    """W_,22[x, x] of a closed mesh is singular (exactly the 6 rigid motions); with the 6 gauge
    dofs eliminated it is positive definite, and every backend factorises it."""
    x, H = closed_shell_hessian
    ev = np.linalg.eigvalsh(H.toarray())
    assert np.all(np.abs(ev[:6]) < 1e-12 * ev[-1])  # H is singular, PSD ...
    assert ev[6] > 1e-3 * ev[-1]  # ... with no other null direction
    assert np.linalg.norm(H @ rigid_fields(x)) < 1e-12 * np.linalg.norm(H.data)
    fixed = gauge_dofs(x)
    system = ReducedSystem(H, fixed, backend)
    A = system.matrix(H, 0.0)
    assert (A.indptr.tolist(), A.indices.tolist()) == (H.indptr.tolist(), H.indices.tolist())
    evr = np.linalg.eigvalsh(A.toarray())
    assert evr[0] > 1e-4 * evr[-1]
    factor = system.solver.factorize(A)
    b = np.random.default_rng(11).standard_normal(A.shape[0])
    assert rel_residual(A, factor.solve(b), b) < 1e-10


@pytest.mark.parametrize(
    "name, x",
    [
        ("icosphere", random_closed_mesh()[0]),
        ("open grid (nearly flat)", random_open_mesh()[0]),
        ("tube", tube_vertices(8, 6, length=2.0, bend=0.7, twist=0.2)),
        ("scaled icosphere", 100.0 * random_closed_mesh(seed=3)[0] + 50.0),
    ],
)
def test_gauge_dofs_well_conditioned(name, x):
    """The rigid fields restricted to the gauge dofs form a well-conditioned 6 x 6 matrix (no rigid
    motion keeps the gauge dofs fixed). rigid_fields is scale-free (rotations divided by the
    shape's radius), so the choice does not depend on the size of the shape."""
    fixed = gauge_dofs(x)
    assert fixed.shape == (6,) and len(set(fixed.tolist())) == 6
    v = far_apart_vertices(x)
    assert set((fixed // 3).tolist()) <= set(v.tolist())
    fields = rigid_fields(x)[fixed]
    sigma = np.linalg.svd(fields, compute_uv=False)
    assert sigma[-1] > 0.1, (name, sigma)
    assert sigma[0] / sigma[-1] < 20, (name, sigma)


def test_stacked_gauge_dofs(spring_path):
    _, shapes, _ = spring_path
    size = shapes[0].size
    fixed = stacked_gauge_dofs(shapes)
    assert fixed.shape == (12,)
    assert np.array_equal(fixed[:6], gauge_dofs(shapes[0]))
    assert np.array_equal(fixed[6:], gauge_dofs(shapes[1]) + size)


def test_spring_path_null_space_is_rigid(spring_path):
    H, shapes, _ = spring_path
    R = sp.block_diag([rigid_fields(x) for x in shapes]).toarray()
    assert np.linalg.norm(H @ R) < 1e-12 * np.linalg.norm(H.data)
    ev = np.linalg.eigvalsh(H.toarray())
    assert np.all(np.abs(ev[:12]) < 1e-12 * ev[-1]) and ev[12] > 1e-3 * ev[-1]


@pytest.mark.parametrize("backend", BACKENDS)
def test_reduced_step_is_kkt_step_modulo_rigid_motions(backend, spring_path):
    """For H with exactly the rigid null space and g orthogonal to the rigid fields (as the gradient
    of a rigid-invariant energy is), the reduced Newton step and the exact KKT step with the 6
    mass-weighted constraints per shape (core.rigid.rigid_constraint_matrix) differ by an
    infinitesimal rigid motion per shape: both solve H dx = -g."""
    H, shapes, faces = spring_path
    R = sp.block_diag([rigid_fields(x) for x in shapes]).toarray()
    C = sp.block_diag([rigid_constraint_matrix(x, faces) for x in shapes]).toarray()
    g = off_rigid(np.random.default_rng(3).standard_normal(H.shape[0]), R)
    fixed = stacked_gauge_dofs(shapes)
    dx = reduced_step(H, g, fixed, backend)
    dx_kkt = dense_kkt_step(H, C, g)
    scale = np.linalg.norm(dx_kkt)
    assert np.linalg.norm(C @ dx_kkt) < 1e-12 * scale
    assert np.all(dx[fixed] == 0)
    assert g @ dx < 0
    assert rel_residual(H, dx, -g) < 1e-10
    d = dx - dx_kkt
    assert np.linalg.norm(d) > 1e-3 * scale  # the two gauges really differ ...
    assert np.linalg.norm(off_rigid(d, R)) < 1e-9 * scale  # ... by a rigid motion only
    # and the reduced step moved into the mass-weighted gauge is the KKT step
    lam = np.linalg.solve(C @ R, C @ dx)
    assert np.linalg.norm(dx - R @ lam - dx_kkt) < 1e-9 * scale


@pytest.mark.slow
@pytest.mark.parametrize("backend", BACKENDS)
def test_shell_path_hessian(backend):
    """The real discrete path Hessian (K = 3, two free shapes, closed mesh, vertex-linear blend
    between a perturbed icosphere and a stretched, sheared one): with the gauge eliminated, every
    backend agrees with the dense eigenvalues on whether it is PD (for tau = 0 and tau shifts), and
    solves to 1e-10 where it is."""
    a, top = random_closed_mesh(seed=2)
    b = a @ np.array([[1.4, 0.2, 0.0], [0.0, 0.9, 0.1], [0.0, 0.0, 0.7]]).T
    K = 3
    objective = PathObjective(ShellEnergy(top), a, b, K)
    inner = np.stack([(1 - k / K) * a + (k / K) * b for k in range(1, K)])
    H = objective.hessian(inner.ravel()).tocsr()
    H.sort_indices()
    fixed = stacked_gauge_dofs(inner)
    system = ReducedSystem(H, fixed, backend)
    g = objective.gradient(inner.ravel())
    seen_pd = False
    for tau in (0.0, 1e-4, 1e-3, 1e-2, 1e-1, 1.0):
        A = system.matrix(H, tau)
        lam_min = np.linalg.eigvalsh(A.toarray())[0]
        if lam_min < -1e-10 * abs(A).max():
            with pytest.raises(FactorizationError, match="not positive definite"):
                system.solver.factorize(A)
        elif lam_min > 1e-10 * abs(A).max():
            seen_pd = True
            rhs = -g.copy()
            rhs[fixed] = 0.0
            assert rel_residual(A, system.solver.factorize(A).solve(rhs), rhs) < 1e-10
    assert seen_pd
