r"""Sparse symmetric positive definite (SPD) factorisations behind one interface.

Backends, in `BACKEND_PREFERENCE` order, fastest first on path Hessians (`available_backends()`
lists the importable ones; benchmarks/bench_linear_solvers.py measures them):

  "cvxopt"    CHOLMOD (supernodal, BLAS) from cvxopt's self-contained wheels (every platform): the
              default; symbolic analysis once per pattern.
  "pardiso"   MKL PARDISO through pypardiso (mtype 2: real SPD, supernodal, multithreaded). x86_64
              only (the `mkl` wheel, ~700 MB). The symbolic analysis (phase 11) is reusable:
              `SPDSolver.factorize` runs phase 22 only.
  "scipy"     SuperLU (`scipy.sparse.linalg.splu`) used as an LDL^T: symmetric MMD ordering on
              A + A^T, SymmetricMode, no pivoting (diag_pivot_thresh=0), so P A P^T = L U with
              U = D L^T, and positive definiteness is read off the signs of diag(U) (they give the
              inertia). Stores L and U (several times CHOLMOD's memory). Always available; no
              reusable analysis (scipy exposes no SuperLU refactorisation).
  "cholespy"  CHOLMOD inside cholespy (self-contained wheels for every platform), built to
              factorise simplicially (no BLAS). Batched solves are fast. No reusable analysis (its
              constructor does analysis + factorisation in one).
  "qdldl"     QDLDL (AMD + up-looking LDL^T, one thread), PD checked on D. `update()` reuses the
              symbolic analysis, but the numeric factorisation is what costs.

`factorize_spd(A)` factorises once. `SPDSolver(pattern)` is the per-pattern object for Newton loops:
it analyses once and `factorize(A)` reuses the analysis where the backend allows
(`reuses_analysis`). Every backend raises `FactorizationError` when A is not (numerically) positive
definite; everything is float64. cholespy's CHOLMOD also prints a warning to stderr on failure.

The Newton matrices handed to these factorisations are the gauge-reduced Hessians of
`newton.ReducedSystem`; benchmarks/RESULTS_linear_solvers.md compares that with KKT formulations
of the rigid gauge.
"""

from __future__ import annotations

import importlib.util
import weakref

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import FactorizationError, SolverError

__all__ = [
    "BACKEND_PREFERENCE",
    "SPDFactor",
    "SPDSolver",
    "available_backends",
    "default_backend",
    "factorize_spd",
]

# Best first on path Hessians (benchmarks/bench_linear_solvers.py): scipy is faster per Newton
# step than cholespy but needs more than twice its memory.
BACKEND_PREFERENCE = ("cvxopt", "pardiso", "scipy", "cholespy", "qdldl")

_MODULES = {
    "cvxopt": "cvxopt",
    "pardiso": "pypardiso",
    "scipy": "scipy",
    "cholespy": "cholespy",
    "qdldl": "qdldl",
}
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


# --- input checks ---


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
    if check_symmetric and A.nnz:
        # probe with random vectors: x.(A y) - y.(A x) = x.((A - A^T) y); two matvecs instead of a
        # transpose (which costs ~10x a matvec); misses only asymmetries far below the tolerance
        rng = np.random.default_rng(12345)
        x, y = rng.standard_normal((2, A.shape[0]))
        asym = abs(x @ (A @ y) - y @ (A @ x))
        scale = np.linalg.norm(A.data) * np.linalg.norm(x) * np.linalg.norm(y)
        if asym > 1e-12 * scale:
            raise FactorizationError(
                f"matrix is not symmetric: |x.(A - A^T) y| = {asym:.3e} for random x, y "
                f"(|A|_F |x| |y| = {scale:.3e})"
            )
    return A


def _as_rhs(b, n: int) -> np.ndarray:
    b = np.asarray(b, dtype=np.float64)
    if b.ndim not in (1, 2) or b.shape[0] != n:
        raise ValueError(f"right-hand side must have shape ({n},) or ({n}, k), got {b.shape}")
    return b


def _not_pd(backend: str, detail: str) -> FactorizationError:
    return FactorizationError(f"matrix is not positive definite ({backend}: {detail})")


# --- backends ---
# Each backend is a small class: __init__(Pu) analyses the pattern (upper triangle, CSR, values 1)
# where the backend can separate that; factorize(A, Au) computes the numeric factor from the full
# symmetric CSR matrix A or its upper triangle Au (same pattern); solve(b), b (n,) or (n, k).


class _SciPyBackend:
    reuses_analysis = False

    def __init__(self, Pu):
        self.n = Pu.shape[0]
        self._lu = None

    def factorize(self, A, Au):
        try:
            lu = spla.splu(
                A.T,  # CSC of A^T = A, no conversion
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

    def __init__(self, Pu):
        self.n = Pu.shape[0]
        self._solver = None

    def factorize(self, A, Au):
        import cholespy

        try:
            self._solver = cholespy.CholeskySolverD(
                self.n,
                A.indptr.astype(np.int32),
                A.indices.astype(np.int32),
                np.array(A.data),  # a writable copy: the binding rejects read-only arrays
                cholespy.MatrixType.CSR,
            )
        except ValueError as exc:  # "Matrix is not positive definite!"
            raise _not_pd("cholespy/CHOLMOD", str(exc)) from exc

    def solve(self, b):
        b = np.ascontiguousarray(b)
        x = np.zeros_like(b)
        self._solver.solve(b, x)
        return x


class _CvxoptBackend:
    """CHOLMOD (supernodal, with BLAS) from cvxopt's self-contained wheels; lower triangle in CSC.

    The symbolic analysis (fill-reducing ordering, supernodes) is done once per pattern in
    __init__; `factorize` is CHOLMOD's numeric phase only.
    """

    reuses_analysis = True

    def __init__(self, Pu):
        import cvxopt
        import cvxopt.cholmod

        self.n = Pu.shape[0]
        # Upper-triangle CSR arrays read as CSC are the lower triangle: row = indices, col = row ptr.
        counts = np.diff(Pu.indptr)
        I = cvxopt.matrix(Pu.indices.astype(np.int64))
        J = cvxopt.matrix(np.repeat(np.arange(self.n, dtype=np.int64), counts))
        # One matrix object whose values are overwritten per factorisation (CCS order = Pu order).
        self._matrix = cvxopt.spmatrix(
            cvxopt.matrix(np.ascontiguousarray(Pu.data)), I, J, (self.n, self.n)
        )
        cvxopt.cholmod.options["supernodal"] = 2
        self._symbolic = cvxopt.cholmod.symbolic(self._matrix, uplo="L")
        self._factor = None

    def factorize(self, A, Au):
        import cvxopt
        import cvxopt.cholmod

        self._factor = None
        F = self._symbolic
        self._matrix.V = cvxopt.matrix(np.ascontiguousarray(Au.data))
        try:
            cvxopt.cholmod.numeric(self._matrix, F)
        except ArithmeticError as exc:
            raise _not_pd("cvxopt/CHOLMOD", "not positive definite") from exc
        self._factor = F

    def solve(self, b):
        import cvxopt
        import cvxopt.cholmod

        B = cvxopt.matrix(np.asfortranarray(b.reshape(self.n, -1)))
        cvxopt.cholmod.solve(self._factor, B)
        x = np.array(B)
        return x[:, 0] if b.ndim == 1 else x


class _QDLDLBackend:
    reuses_analysis = True

    def __init__(self, Pu):
        self.n = Pu.shape[0]
        self._solver = None

    def factorize(self, A, Au):
        import qdldl

        Au = Au.tocsc()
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

    def __init__(self, Pu):
        import pypardiso

        self.n = Pu.shape[0]
        self._ps = pypardiso.PyPardisoSolver(mtype=2)
        self._finalizer = weakref.finalize(self, _pardiso_release, self._ps)
        self._ps._check_A(Pu)  # sets iparm(12) for CSR, rejects empty rows
        self._Au = None
        self._call(11, Pu, np.zeros((self.n, 1)))

    def _call(self, phase, Au, b):
        import pypardiso

        self._ps.set_phase(phase)
        try:
            return self._ps._call_pardiso(Au, b)
        except pypardiso.pardiso_wrapper.PyPardisoError as exc:
            if phase == 22 and "-4" in str(exc):
                raise _not_pd("pardiso", "zero or negative pivot (error -4)") from exc
            raise FactorizationError(f"PARDISO phase {phase} failed: {exc}") from exc

    def factorize(self, A, Au):
        self._Au = None
        self._call(22, Au, np.zeros((self.n, 1)))
        self._Au = Au  # phase 33 reads the matrix for iterative refinement

    def solve(self, b):
        squeeze = b.ndim == 1
        B = np.asfortranarray(b.reshape(self.n, -1))
        x = self._call(33, self._Au, B)
        return x[:, 0] if squeeze else x


_BACKENDS = {
    "cvxopt": _CvxoptBackend,
    "pardiso": _PardisoBackend,
    "scipy": _SciPyBackend,
    "cholespy": _CholespyBackend,
    "qdldl": _QDLDLBackend,
}


# --- public interface ---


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
        self._full = (P.indptr.copy(), P.indices.copy())
        rows = np.repeat(np.arange(self.n), np.diff(P.indptr))
        self._upper = np.flatnonzero(P.indices >= rows)
        Pu = sp.triu(P, format="csr")
        self._pattern = (Pu.indptr.copy(), Pu.indices.copy())
        Pu = sp.csr_matrix((np.ones(Pu.nnz), Pu.indices, Pu.indptr), shape=P.shape)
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
        if not (
            np.array_equal(A.indptr, self._full[0]) and np.array_equal(A.indices, self._full[1])
        ):
            raise ValueError("matrix sparsity pattern differs from the SPDSolver's pattern")
        Au = sp.csr_matrix((A.data[self._upper], self._pattern[1], self._pattern[0]), shape=A.shape)
        self._generation += 1
        if self.n:
            self._impl.factorize(A, Au)
        return SPDFactor(self, self._generation)


def factorize_spd(A, backend: str | None = None, *, check_symmetric: bool = True) -> SPDFactor:
    """Factorise the sparse SPD matrix A once; `backend=None` takes `default_backend()`.

    Raises FactorizationError if A is not square, not symmetric (random-probe test, relative 1e-12,
    when `check_symmetric`), has a non-positive diagonal entry, or is not positive definite.
    """
    solver = SPDSolver(A, backend, check_symmetric=check_symmetric)
    return solver.factorize(A)
