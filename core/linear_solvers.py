r"""Sparse symmetric positive definite (SPD) factorisations behind one interface, and the exact
gauge-constrained Newton (KKT) solve built on them.

Backends (`available_backends()` lists the importable ones, fastest first):

  "pardiso"   MKL PARDISO through pypardiso (mtype 2, real SPD, supernodal, multithreaded).
              x86_64 only (the `mkl` wheel). Symbolic analysis (phase 11) is reusable: `SPDSolver`
              refactorises a fixed pattern with the numeric phase 22 only.
  "scipy"     SuperLU (`scipy.sparse.linalg.splu`) used as an LDL^T: symmetric MMD ordering on
              A + A^T, SymmetricMode, no pivoting (diag_pivot_thresh=0), so P A P^T = L U with
              U = D L^T and positive definiteness is read off the signs of diag(U). Always available.
              No reusable analysis (SuperLU's Python interface has no refactorisation).
  "cholespy"  CHOLMOD inside cholespy (self-contained wheel, all platforms). In the cholespy build the
              factorisation is simplicial (no BLAS), which makes it slower than SuperLU on shell
              Hessians; no reusable analysis (the constructor does analysis + factorisation).
  "qdldl"     QDLDL (AMD + up-looking LDL^T, single thread); PD is checked on D. `update()` reuses
              the symbolic analysis, but numeric factorisation dominates, so the saving is small.

`factorize_spd(A)` factorises once. `SPDSolver(pattern)` is the per-pattern object for Newton loops:
it does the symbolic analysis once and `factorize(A)` then reuses it when the backend allows
(`reuses_analysis`). Every backend raises `FactorizationError` when A is not (numerically) positive
definite; all work in float64.

`factorize_kkt_pinned` / `PinnedKKTFactor.solve` solve the Newton system with the rigid-motion gauge
constraints exactly, using only an SPD factorisation (method "pinned + low-rank correction"):

    [[H, C^T], [C, 0]] [dx; lam] = [r; c]

H (n x n, symmetric, PSD with the gauge null space, already shifted by tau I if wanted), C (m x n).
Pinning: A = H + S with S = alpha E E^T, E the unit columns of a few pinned dofs (3 far-apart,
non-collinear vertices per shape: 9 dofs), so that A is SPD. With U = [E, C^T] (n x p),
Z = A^{-1} U and D = diag(alpha^{-1} I_{|E|}, 0_m), the KKT system is equivalent to

    A dx = r + U w,   w = [alpha E^T dx; -lam]
    (U^T Z - D) w = [0; c] - U^T A^{-1} r,    dx = A^{-1} r + Z w,    lam = -w_C.

This is exact (no regularisation): it is Woodbury's identity for H = A - S combined with the
constraint elimination. Cost: one SPD factorisation, p + 1 solves (p = 15 per free shape) and a p x p
dense solve. If H is indefinite on the constraint null space the pinned A is usually indefinite too
and the factorisation raises `FactorizationError`: raise tau and retry.
"""

from __future__ import annotations

import importlib.util
import weakref

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import FactorizationError, SolverError

__all__ = [
    "BACKEND_PREFERENCE",
    "PinnedKKTFactor",
    "SPDFactor",
    "SPDSolver",
    "available_backends",
    "default_backend",
    "factorize_kkt_pinned",
    "factorize_spd",
    "pin_vertices",
    "rigid_motion_constraints",
]

# Fastest first, as measured on the cactus K=4 path Hessian (benchmarks/RESULTS_linear_solvers.md).
BACKEND_PREFERENCE = ("pardiso", "scipy", "cholespy", "qdldl")

_MODULES = {"pardiso": "pypardiso", "scipy": "scipy", "cholespy": "cholespy", "qdldl": "qdldl"}
_available_cache: dict[str, bool] = {}


def _importable(backend: str) -> bool:
    if backend not in _available_cache:
        ok = importlib.util.find_spec(_MODULES[backend]) is not None
        if ok and backend == "pardiso":
            try:  # pypardiso is pure Python; the MKL runtime may still be missing
                import pypardiso

                pypardiso.PyPardisoSolver()
            except Exception:
                ok = False
        _available_cache[backend] = ok
    return _available_cache[backend]


def available_backends() -> tuple[str, ...]:
    """Importable backends, in `BACKEND_PREFERENCE` order ("scipy" is always there)."""
    return tuple(b for b in BACKEND_PREFERENCE if _importable(b))


def default_backend() -> str:
    """The first of `available_backends()`."""
    return available_backends()[0]


def _resolve(backend: str | None) -> str:
    if backend is None:
        return default_backend()
    if backend not in _MODULES:
        raise ValueError(f"unknown backend {backend!r}; choose from {list(_MODULES)}")
    if not _importable(backend):
        raise ImportError(f"backend {backend!r} needs the package {_MODULES[backend]!r}")
    return backend


# --- input checks -----------------------------------------------------------------------------------


def _as_csr(A, check_symmetric: bool) -> sp.csr_matrix:
    """Square float64 CSR with sorted, summed indices and a positive stored diagonal."""
    if not sp.issparse(A):
        raise TypeError(f"expected a scipy.sparse matrix, got {type(A).__name__}")
    A = sp.csr_matrix(A, dtype=np.float64)
    if A.shape[0] != A.shape[1]:
        raise FactorizationError(f"matrix must be square, got shape {A.shape}")
    A.sum_duplicates()
    A.sort_indices()
    if not np.all(np.isfinite(A.data)):
        raise FactorizationError("matrix has NaN or inf entries")
    diag = A.diagonal()
    bad = np.flatnonzero(~(diag > 0))
    if bad.size:
        raise FactorizationError(
            f"matrix is not positive definite: diagonal entry {bad[0]} is {diag[bad[0]]:.3e} "
            f"({bad.size} non-positive diagonal entries)"
        )
    if check_symmetric and A.shape[0]:
        asym = abs(A - A.T).max() if A.nnz else 0.0
        scale = abs(A).max()
        if asym > 1e-10 * scale:
            raise FactorizationError(
                f"matrix is not symmetric: max |A - A^T| = {asym:.3e} (max |A| = {scale:.3e})"
            )
    return A


def _as_rhs(b, n: int) -> np.ndarray:
    b = np.asarray(b, dtype=np.float64)
    if b.ndim not in (1, 2) or b.shape[0] != n:
        raise ValueError(f"right-hand side must have shape ({n},) or ({n}, k), got {b.shape}")
    return b


def _not_pd(backend: str, detail: str) -> FactorizationError:
    return FactorizationError(f"matrix is not positive definite ({backend}: {detail})")


# --- backends -----------------------------------------------------------------------------------------
# Each backend is a small class: __init__(A_csr) analyses (and, if it cannot be separated, factorises),
# factorize(A_csr) computes the numeric factor of a matrix with the analysed pattern, solve(b).


class _SciPyBackend:
    reuses_analysis = False

    def __init__(self, A):
        self.n = A.shape[0]
        self._lu = None

    def factorize(self, A):
        try:
            lu = spla.splu(
                A.tocsc(),
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
        except RuntimeError as exc:  # "Factor is exactly singular"
            raise _not_pd("scipy", str(exc)) from exc
        if not np.array_equal(lu.perm_r, lu.perm_c):  # a row interchange: not an LDL^T any more
            raise _not_pd("scipy", "SuperLU had to pivot off the diagonal")
        pivots = lu.U.diagonal()
        bad = np.flatnonzero(~(pivots > 0))
        if bad.size:
            raise _not_pd("scipy", f"{bad.size} non-positive pivots, smallest {pivots.min():.3e}")
        self._lu = lu

    def solve(self, b):
        return self._lu.solve(b)


class _CholespyBackend:
    reuses_analysis = False

    def __init__(self, A):
        self.n = A.shape[0]
        self._solver = None

    def factorize(self, A):
        import cholespy

        try:
            self._solver = cholespy.CholeskySolverD(
                self.n,
                A.indptr.astype(np.int32),
                A.indices.astype(np.int32),
                np.ascontiguousarray(A.data),
                cholespy.MatrixType.CSR,
            )
        except ValueError as exc:  # "Matrix is not positive definite!"
            raise _not_pd("cholespy/CHOLMOD", str(exc)) from exc

    def solve(self, b):
        b = np.ascontiguousarray(b)
        x = np.zeros_like(b)
        self._solver.solve(b, x)
        return x


class _QDLDLBackend:
    reuses_analysis = True

    def __init__(self, A):
        self.n = A.shape[0]
        self._solver = None

    def factorize(self, A):
        import qdldl

        Au = sp.triu(A, format="csc")
        try:
            if self._solver is None:
                self._solver = qdldl.Solver(Au, upper=True)
            else:
                self._solver.update(Au, upper=True)
        except ValueError as exc:  # zero pivot
            self._solver = None
            raise _not_pd("qdldl", str(exc)) from exc
        d = self._solver.factors()[1]
        bad = np.flatnonzero(~(d > 0))
        if bad.size:
            raise _not_pd("qdldl", f"{bad.size} non-positive pivots of D, smallest {d.min():.3e}")

    def solve(self, b):
        if b.ndim == 1:
            return self._solver.solve(b)
        return np.column_stack([self._solver.solve(np.ascontiguousarray(c)) for c in b.T])


def _pardiso_release(ps):
    try:
        ps.free_memory(everything=True)
    except Exception:  # interpreter shutdown
        pass


class _PardisoBackend:
    """MKL PARDISO, real SPD (mtype 2), upper triangle in CSR; phases 11 / 22 / 33.

    Uses pypardiso's low-level `_call_pardiso` (pypardiso's public `solve` re-factorises whenever
    the matrix values change and treats the matrix as nonsymmetric).
    """

    reuses_analysis = True

    def __init__(self, A):
        import pypardiso

        self.n = A.shape[0]
        self._ps = pypardiso.PyPardisoSolver(mtype=2)
        self._finalizer = weakref.finalize(self, _pardiso_release, self._ps)
        Au = self._upper(A)
        self._indptr, self._indices = Au.indptr.copy(), Au.indices.copy()
        self._ps._check_A(Au)
        self._call(11, Au, np.zeros((self.n, 1)))
        self._factorized = False

    @staticmethod
    def _upper(A):
        Au = sp.triu(A, format="csr")
        Au.sort_indices()
        return Au

    def _call(self, phase, Au, b):
        import pypardiso

        self._ps.set_phase(phase)
        try:
            return self._ps._call_pardiso(Au, b)
        except pypardiso.pardiso_wrapper.PyPardisoError as exc:
            if phase == 22 and "-4" in str(exc):
                raise _not_pd("pardiso", "zero or negative pivot (error -4)") from exc
            raise FactorizationError(f"PARDISO phase {phase} failed: {exc}") from exc

    def factorize(self, A):
        Au = self._upper(A)
        if not (
            np.array_equal(Au.indptr, self._indptr) and np.array_equal(Au.indices, self._indices)
        ):
            raise ValueError("matrix pattern differs from the analysed one")
        self._factorized = False
        self._Au = Au
        self._call(22, Au, np.zeros((self.n, 1)))
        self._factorized = True

    def solve(self, b):
        squeeze = b.ndim == 1
        B = np.asfortranarray(b.reshape(self.n, -1))
        x = self._call(33, self._Au, B)
        return x[:, 0] if squeeze else x


_BACKENDS = {
    "pardiso": _PardisoBackend,
    "scipy": _SciPyBackend,
    "cholespy": _CholespyBackend,
    "qdldl": _QDLDLBackend,
}


# --- public interface -------------------------------------------------------------------------------


class SPDFactor:
    """A factorisation of an SPD matrix: `solve(b)` for b of shape (n,) or (n, k).

    A factor obtained from an `SPDSolver` is valid until that solver's next `factorize` call
    (backends with reusable analysis keep one numeric factor per solver); using it afterwards raises
    `SolverError`.
    """

    def __init__(self, owner: SPDSolver, generation: int):
        self._owner = owner
        self._generation = generation
        self.backend = owner.backend
        self.shape = (owner.n, owner.n)

    def solve(self, b) -> np.ndarray:
        if self._generation != self._owner._generation:
            raise SolverError("this SPDFactor was superseded by a later SPDSolver.factorize call")
        b = _as_rhs(b, self.shape[0])
        if b.shape[0] == 0 or (b.ndim == 2 and b.shape[1] == 0):
            return np.zeros_like(b)
        return self._owner._impl.solve(b)

    def __repr__(self) -> str:
        return f"SPDFactor(n={self.shape[0]}, backend={self.backend!r})"


class SPDSolver:
    """Factorisations of SPD matrices sharing one sparsity pattern (a Newton loop).

    The pattern is taken from `pattern` (values are ignored for the analysis, except that the stored
    diagonal must be complete: keep the diagonal in the pattern so tau shifts do not change it).
    `factorize(A)` then factorises a matrix with exactly that (summed, sorted CSR) pattern.
    `reuses_analysis` says whether the backend skips the symbolic phase on refactorisation
    ("pardiso": phase 22 only; "qdldl": `update`); "scipy" and "cholespy" always redo it.
    """

    def __init__(self, pattern, backend: str | None = None, *, check_symmetric: bool = True):
        self.backend = _resolve(backend)
        self.check_symmetric = check_symmetric
        P = sp.csr_matrix(pattern, dtype=np.float64)
        P.sum_duplicates()
        P.sort_indices()
        if P.shape[0] != P.shape[1]:
            raise FactorizationError(f"matrix must be square, got shape {P.shape}")
        self.n = P.shape[0]
        Pu = sp.triu(P, format="csr")
        self._pattern = (Pu.indptr.copy(), Pu.indices.copy())
        if self.backend == "pardiso":  # needs a matrix with a full diagonal for the analysis
            Pu = sp.csr_matrix((np.ones(Pu.nnz), Pu.indices, Pu.indptr), shape=P.shape)
            Pu = Pu + Pu.T - sp.diags(Pu.diagonal())
        self._impl = _BACKENDS[self.backend](Pu) if self.n else None
        self._generation = 0

    @property
    def reuses_analysis(self) -> bool:
        return _BACKENDS[self.backend].reuses_analysis

    def factorize(self, A) -> SPDFactor:
        """Numeric factorisation of A (same pattern); raises FactorizationError if A is not PD."""
        A = _as_csr(A, self.check_symmetric)
        if A.shape != (self.n, self.n):
            raise ValueError(f"matrix shape {A.shape} differs from the solver's {(self.n, self.n)}")
        Au = sp.triu(A, format="csr")
        if not (
            np.array_equal(Au.indptr, self._pattern[0])
            and np.array_equal(Au.indices, self._pattern[1])
        ):
            raise ValueError("matrix sparsity pattern differs from the SPDSolver's pattern")
        self._generation += 1
        if self.n:
            self._impl.factorize(A)
        return SPDFactor(self, self._generation)


def factorize_spd(A, backend: str | None = None, *, check_symmetric: bool = True) -> SPDFactor:
    """Factorise the sparse SPD matrix A once; `backend=None` takes `default_backend()`.

    Raises FactorizationError if A is not square, not symmetric (relative 1e-10, when
    `check_symmetric`), has a non-positive diagonal entry, or is not positive definite.
    """
    solver = SPDSolver(A, backend, check_symmetric=check_symmetric)
    return solver.factorize(A)


# --- exact gauge-constrained Newton solve ------------------------------------------------------------


def rigid_motion_constraints(x_ref: np.ndarray, masses: np.ndarray) -> sp.csr_matrix:
    """C (6, 3M) with C dx = [sum_i m_i dx_i ; sum_i m_i x_ref_i x dx_i] (dofs x0, y0, z0, x1, ...).

    Rows 0-2: mass-weighted translation; rows 3-5: linearised rotation about the origin.
    """
    x = np.asarray(x_ref, dtype=np.float64)
    m = np.asarray(masses, dtype=np.float64)
    M = x.shape[0]
    C = np.zeros((6, M, 3))
    for a in range(3):
        C[a, :, a] = m
    # (x cross dx)_a = eps_abc x_b dx_c
    C[3, :, 1], C[3, :, 2] = -m * x[:, 2], m * x[:, 1]
    C[4, :, 0], C[4, :, 2] = m * x[:, 2], -m * x[:, 0]
    C[5, :, 0], C[5, :, 1] = -m * x[:, 1], m * x[:, 0]
    return sp.csr_matrix(C.reshape(6, 3 * M))


def pin_vertices(x: np.ndarray) -> np.ndarray:
    """Three far-apart, non-collinear vertices of x (M, 3): farthest from the centroid (a), farthest
    from a (b), farthest from the line ab (c)."""
    x = np.asarray(x, dtype=np.float64)
    a = int(np.argmax(np.sum((x - x.mean(axis=0)) ** 2, axis=1)))
    b = int(np.argmax(np.sum((x - x[a]) ** 2, axis=1)))
    u = (x[b] - x[a]) / max(np.linalg.norm(x[b] - x[a]), np.finfo(float).tiny)
    c = int(np.argmax(np.linalg.norm(np.cross(x - x[a], u), axis=1)))
    return np.array([a, b, c], dtype=np.int64)


class PinnedKKTFactor:
    """Factorisation of [[H, C^T], [C, 0]] via the pinned SPD matrix A = H + alpha E E^T (see the
    module docstring). `solve(r, c=None) -> (dx, lam)`."""

    def __init__(self, factor: SPDFactor, C_scaled, row_scale, pin_dofs, alpha, Z, small_lu):
        self.factor = factor
        self._C = C_scaled
        self._row_scale = row_scale
        self.pin_dofs = pin_dofs
        self.alpha = alpha
        self._Z = Z
        self._small = small_lu

    @property
    def backend(self) -> str:
        return self.factor.backend

    def solve(self, r, c=None) -> tuple[np.ndarray, np.ndarray]:
        """dx, lam with H dx + C^T lam = r and C dx = c (c = 0 when omitted); r of shape (n,)."""
        r = np.asarray(r, dtype=np.float64)
        m = self._C.shape[0]
        y = self.factor.solve(r)
        rhs = -np.concatenate([y[self.pin_dofs], self._C @ y])
        if c is not None:
            rhs[self.pin_dofs.size :] += self._row_scale * np.asarray(c, dtype=np.float64)
        w = sla.lu_solve(self._small, rhs)
        dx = y + self._Z @ w
        lam = -w[self.pin_dofs.size :] * self._row_scale if m else np.zeros(0)
        return dx, lam


def factorize_kkt_pinned(
    H,
    C,
    pin_dofs,
    *,
    alpha: float | None = None,
    backend: str | None = None,
    solver: SPDSolver | None = None,
) -> PinnedKKTFactor:
    """Prepare the exact solve of [[H, C^T], [C, 0]] [dx; lam] = [r; c] (module docstring).

    H: sparse symmetric (n, n), including any tau I shift; C: (m, n) constraint rows (sparse or
    dense); pin_dofs: the dof indices of E (e.g. `3 * pin_vertices(x)[:, None] + [0, 1, 2]`, per free
    shape, offset by the shape's first dof); alpha: pin stiffness, default mean(diag H).
    `solver`: an `SPDSolver` on the pattern of H + alpha E E^T to reuse the analysis across Newton
    steps (its current factor is replaced). Raises FactorizationError if H + alpha E E^T is not PD,
    SolverError if the small p x p system is singular (constraints dependent or not fixing the
    null space of H).
    """
    H = sp.csr_matrix(H, dtype=np.float64)
    n = H.shape[0]
    pins = np.unique(np.asarray(pin_dofs, dtype=np.int64).ravel())
    if pins.size and (pins[0] < 0 or pins[-1] >= n):
        raise ValueError(f"pin dofs must lie in [0, {n})")
    if alpha is None:
        alpha = float(H.diagonal().mean())
    if not np.isfinite(alpha) or alpha <= 0:
        raise ValueError(f"alpha must be a finite number > 0, got {alpha}")
    A = H + sp.csr_matrix((np.full(pins.size, alpha), (pins, pins)), shape=(n, n))
    factor = solver.factorize(A) if solver is not None else factorize_spd(A, backend)

    C = sp.csr_matrix(C, dtype=np.float64)
    if C.shape[1] != n:
        raise ValueError(f"C must have {n} columns, got shape {C.shape}")
    row_norm = np.sqrt(np.asarray(C.multiply(C).sum(axis=1)).ravel())
    if np.any(row_norm == 0):
        raise ValueError("C has a zero row")
    row_scale = 1.0 / row_norm  # scaling the constraint rows leaves dx unchanged
    Cs = sp.diags(row_scale) @ C
    U = np.zeros((n, pins.size + C.shape[0]))
    U[pins, np.arange(pins.size)] = 1.0
    U[:, pins.size :] = Cs.T.toarray()
    Z = factor.solve(U)
    small = np.vstack([Z[pins], (Cs @ Z)])
    small[np.arange(pins.size), np.arange(pins.size)] -= 1.0 / alpha
    small = 0.5 * (small + small.T)  # symmetric in exact arithmetic
    lu = sla.lu_factor(small, check_finite=True)
    rcond = np.abs(np.diag(lu[0])).min() / max(np.abs(np.diag(lu[0])).max(), np.finfo(float).tiny)
    if not rcond > 1e-14:
        raise SolverError(
            f"pinned KKT: the {small.shape[0]} x {small.shape[0]} correction system is singular "
            f"(pivot ratio {rcond:.1e}); are the constraints independent and do they fix the null "
            "space of H?"
        )
    return PinnedKKTFactor(factor, Cs, row_scale, pins, alpha, Z, lu)
