"""Newton's method for smooth energies of shapes, modulo rigid motions.

Minimises f(x) over x in R^n with the gauge dofs of every free shape held fixed (`gauge.py`). Each
step factorises the reduced Hessian, shifted by the trust region's lambda c I (`TrustRegion`), by
sparse Cholesky (the symbolic analysis once per solve, the pattern never changes); a step is
accepted when the energy falls by a share of the quadratic model's prediction; a non-finite
energy rejects it, and so does an objective's `admissible` (a step that turns a triangle over).
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import scipy.sparse as sp

from ..errors import ConvergenceError, FactorizationError, ParameterError
from .linear_solvers import SPDSolver


class Objective(Protocol):
    """A twice differentiable function of the flat vector of free dofs.

    An objective over shapes may carry `length_scale` (or an `energy` that does): the unit of
    length of x. Gradient tolerances apply to length_scale * |grad f|, which does not change when
    the shapes and the unit are scaled together (`shell_energy.ShellEnergy`). It may carry
    `admissible(x, x_new) -> bool`: a step to x_new is refused (as a non-finite energy is) where
    that says False, as for a step that turns a triangle over (`orientation.py`)."""

    def value(self, x: np.ndarray) -> float: ...

    def gradient(self, x: np.ndarray) -> np.ndarray: ...

    def hessian(self, x: np.ndarray) -> sp.spmatrix: ...


#: A step is taken when the energy falls by at least this share of the model's prediction.
ACCEPT_RATIO = 1e-4
#: The factor by which the trust region's shift grows after a poor step and shrinks after a good one.
SHIFT_FACTOR = 4.0
#: The smallest non-zero shift, relative to the mean absolute diagonal of H.
_MIN_SHIFT = 1e-8
#: Trial steps per Newton iteration before the trust region gives up (the shift grows 4^40-fold).
MAX_TRIALS = 40


@dataclass
class NewtonReport:
    """What a Newton solve did: convergence, final state and where the time went."""

    converged: bool = False
    iterations: int = 0
    energy: float = float("nan")
    gradient_norm: float = float("nan")
    initial_gradient_norm: float = float("nan")
    regularisations: int = 0
    seconds: float = 0.0
    seconds_assembly: float = 0.0
    seconds_factorisation: float = 0.0
    seconds_solve: float = 0.0
    seconds_line_search: float = 0.0
    history: list = field(default_factory=list)
    message: str = ""
    #: eps * | |H| |x| |, where the solve stopped at it: the gradient float64 resolves at x
    round_off_floor: float = 0.0
    #: the last iterate, kept when the solve fails (a caller may accept a stall near tol)
    x: np.ndarray | None = field(default=None, repr=False)

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in ("history", "x")}


@dataclass(frozen=True)
class NewtonOptions:
    """tol: stop when |grad f| <= tol (2-norm); max_iter: Newton steps; armijo: sufficient decrease."""

    tol: float = 1e-8
    max_iter: int = 50
    armijo: float = 1e-4
    min_step: float = 1e-12
    backend: str | None = None

    def __post_init__(self):
        if not (self.tol > 0 and np.isfinite(self.tol)):
            raise ParameterError(f"tol must be > 0, got {self.tol}")
        if int(self.max_iter) != self.max_iter or self.max_iter < 1:
            raise ParameterError(f"max_iter must be a positive integer, got {self.max_iter}")


def newton_minimize(
    objective: Objective,
    x0: np.ndarray,
    fixed_dofs: np.ndarray,
    options: NewtonOptions = NewtonOptions(),
    callback: Callable[[NewtonReport], None] | None = None,
) -> tuple[np.ndarray, NewtonReport]:
    """argmin f(x) with the dofs `fixed_dofs` held at their values in x0 (the rigid gauge, see
    `gauge.py`), by Newton's method globalised by a trust region on the exact Hessian.

    Each step solves (H + lambda c I) d = -g on the reduced system (c the mean absolute diagonal
    of H, so lambda has no units). The step is accepted when the energy falls by at least
    `ACCEPT_RATIO` of what the quadratic model m(d) = f + g.d + d.H d / 2 predicts (the model
    always predicts a decrease for such a d). After a step the model predicted well (ratio >= 3/4)
    the next one is tried as an exact Newton step, lambda = 0, and where H is not positive
    definite there, at the trust region's lambda, which shrinks by `SHIFT_FACTOR`; after a poor
    step (ratio < 1/4) or a rejected one lambda grows by that factor. So near a strict minimum the
    steps are exact Newton steps and convergence is quadratic. The solve has converged when
    |grad f| <= tol, or when |grad f| is at its round-off floor (`gradient_round_off`), where the
    tolerance asks for more than float64 resolves. A shift chosen only to make
    H + lambda c I positive definite leaves it nearly singular along the most negative
    curvature, and the step is long and poor there: the ratio test moves lambda off that edge,
    where a line search would only shorten the step.

    Returns (x, report); raises ConvergenceError (with `.report`) when the tolerance is not met.
    """
    start = time.perf_counter()
    rep = NewtonReport()
    x = np.array(x0, dtype=np.float64).ravel()
    fixed = np.asarray(fixed_dofs, dtype=np.int64)
    tol = options.tol / length_scale_of(objective)
    f = objective.value(x)
    if not np.isfinite(f):
        raise ConvergenceError(
            "initial guess has a non-finite energy (a degenerate triangle?)", rep
        )
    g_full = objective.gradient(x)
    g = _free(g_full, fixed)
    rep.initial_gradient_norm = float(np.linalg.norm(g_full))
    region, system, H = TrustRegion(), None, None
    admissible = getattr(objective, "admissible", None)
    while True:
        # Converged on the whole gradient: its gauge components vanish with the free ones (the
        # energy is rigid-invariant) but can lag them where the gauge dofs are poorly conditioned.
        gnorm = float(np.linalg.norm(g_full))
        rep.energy, rep.gradient_norm = float(f), gnorm
        rep.history.append((float(f), gnorm))
        if callback is not None:
            callback(rep)
        if gnorm <= tol:
            rep.converged = True
            break
        t0 = time.perf_counter()
        H = objective.hessian(x).tocsr()
        rep.seconds_assembly += time.perf_counter() - t0
        floor = gradient_round_off(H, x)
        if gnorm <= floor:
            rep.converged, rep.round_off_floor = True, floor
            rep.message = (
                f"converged at the gradient's round-off floor: |grad| = {gnorm:.3e} <= "
                f"eps | |H| |x| | = {floor:.3e}, above the tolerance {tol:.1e}"
            )
            break
        if rep.iterations >= options.max_iter:
            rep.message = f"no convergence in {options.max_iter} iterations (|grad| = {gnorm:.3e})"
            break
        if _stalled_at_floor(rep.history, tol):
            rep.message = (
                f"stalled within 100 x tol: |grad| = {gnorm:.3e} did not halve in "
                f"{_STALL_WINDOW} iterations (its round-off floor is {floor:.1e})"
            )
            break
        if system is None:
            system = ReducedSystem(H, fixed, options.backend, shared=True)
        accepted = False
        for _ in range(MAX_TRIALS):
            dx, used = _shifted_step(system, H, g, region, rep)
            t0 = time.perf_counter()
            x_new = x + dx
            f_new = objective.value(x_new)
            predicted = -float(g @ dx + 0.5 * dx @ (H @ dx))
            ratio = (f - f_new) / predicted if np.isfinite(f_new) and predicted > 0 else -np.inf
            if np.isfinite(f_new) and ratio < ACCEPT_RATIO and _at_round_off(f, f_new, g, dx):
                # Energy differences are at round-off (a sum of many element terms carries a
                # relative error of ~1e-13): judge the step by the gradient instead, asking for
                # a real decrease (a Newton step near a minimum cuts it by far more than half).
                if np.linalg.norm(objective.gradient(x_new)) < 0.5 * gnorm:
                    ratio = 1.0
            if admissible is not None and not admissible(x, x_new):
                ratio = -np.inf  # e.g. a step that turns a triangle over: refused, lambda grows
            rep.seconds_line_search += time.perf_counter() - t0
            accepted = region.update(ratio, used)
            rep.regularisations += int(ratio < 0.25)
            if accepted:
                break
        if not accepted:
            rep.message = (
                f"trust region collapsed at iteration {rep.iterations} (|grad| = {gnorm:.3e}): "
                f"no step of {MAX_TRIALS} tried decreased the energy"
            )
            break
        x, f = x_new, f_new
        g_full = objective.gradient(x)
        g = _free(g_full, fixed)
        rep.iterations += 1
    rep.seconds = time.perf_counter() - start
    if not rep.converged:
        rep.x = x
        raise ConvergenceError("Newton solve failed: " + rep.message, rep)
    return x, rep


@dataclass
class TrustRegion:
    """The shift lambda of the trust-region step (H + lambda c I) d = -g, set by the ratio of
    actual to predicted decrease: after a step the model predicted well (ratio >= 3/4) the next
    is tried as an exact Newton step (lambda = 0) and lambda shrinks by `SHIFT_FACTOR`; after a
    poor shifted step (ratio < 1/4) it grows by that factor; in between, and after a poor exact
    step, it stays (the next trial is at the shrunk lambda)."""

    shift: float = _MIN_SHIFT
    trusted: bool = True

    def trial_shift(self) -> float:
        """The shift to try next: 0 after a trusted step, else the region's."""
        return 0.0 if self.trusted else self.shift

    def raised(self, shift: float) -> float:
        """The next shift to try where `shift` gave no positive definite system or no descent."""
        return max(SHIFT_FACTOR * shift, self.shift, _MIN_SHIFT)

    def update(self, ratio: float, used: float) -> bool:
        """Adapt to a step taken at shift `used` whose decrease was `ratio` of the model's
        prediction; returns whether the step is accepted (ratio >= `ACCEPT_RATIO`)."""
        exact = used == 0
        base = used if not exact else self.shift
        self.trusted = ratio >= 0.75
        if self.trusted:
            self.shift = max(base / SHIFT_FACTOR, _MIN_SHIFT)
        elif ratio < 0.25 and not exact:
            self.shift = max(SHIFT_FACTOR * base, _MIN_SHIFT)
        else:
            # a poor exact step says nothing against the region's (already shrunk) shift: try
            # that next, so that lambda keeps shrinking while shifted steps predict well
            self.shift = max(base, _MIN_SHIFT)
        return ratio >= ACCEPT_RATIO


def length_scale_of(objective) -> float:
    """The unit of length of an objective's x: its `length_scale`, its energy's, or that of the
    objective it wraps; 1 when none says."""
    for holder in (objective, getattr(objective, "energy", None)):
        if holder is not None and getattr(holder, "length_scale", None) is not None:
            return float(holder.length_scale)
    inner = getattr(objective, "objective", None)
    return length_scale_of(inner) if inner is not None else 1.0


def absolute_product(A: sp.spmatrix, v: np.ndarray) -> np.ndarray:
    """|A| |v| (entrywise absolute values), A's index arrays shared rather than copied."""
    A = A.tocsr()
    return sp.csr_matrix((np.abs(A.data), A.indices, A.indptr), shape=A.shape) @ np.abs(v)


def gradient_round_off(H: sp.spmatrix, x: np.ndarray) -> float:
    """eps | |H| |x| | (2-norm, entrywise absolute values): how much the gradient at x changes
    when each coordinate moves by one rounding error, eps |x_i|. No float64 iterate resolves a
    gradient below it, so a gradient there is zero to working precision, whatever the
    tolerance (stiff faces, whose Hessian entries are large, raise it)."""
    return float(np.finfo(np.float64).eps * np.linalg.norm(absolute_product(H, x)))


def _at_round_off(f: float, f_new: float, g: np.ndarray, dx: np.ndarray) -> bool:
    """Whether the change of f and its predicted slope along dx are both at round-off."""
    scale = max(abs(f), 1e-300)
    return abs(f_new - f) <= 1e-12 * scale and abs(float(g @ dx)) <= 1e-10 * scale


#: Newton iterations without the gradient halving, within 100 x tol, that count as a stall.
_STALL_WINDOW = 10


def _stalled_at_floor(history: list, tol: float) -> bool:
    """Whether |grad| has sat within 100 x tol for `_STALL_WINDOW` iterations without halving:
    Newton near a minimum cuts it far more per step, so more steps only wander there. (Below
    `gradient_round_off` the solve has converged instead; this is a stall above that estimate,
    which a caller may accept.)"""
    if len(history) <= _STALL_WINDOW:
        return False
    window = [g for _, g in history[-_STALL_WINDOW - 1 :]]
    return max(window) <= 100.0 * tol and min(window[1:]) > 0.5 * window[0]


class PinnedObjective:
    """f with some dofs pinned (handles, kept vertices): the gradient's pinned components
    (reaction forces of the pins, which never vanish) are dropped, so that Newton's stopping rule
    sees the free ones only."""

    def __init__(self, objective: Objective, fixed: np.ndarray):
        self.objective, self.fixed = objective, np.asarray(fixed, dtype=np.int64)

    def value(self, x):
        return self.objective.value(x)

    def gradient(self, x):
        return _free(self.objective.gradient(x), self.fixed)

    def hessian(self, x):
        return self.objective.hessian(x)

    def admissible(self, x, x_new) -> bool:
        check = getattr(self.objective, "admissible", None)
        return True if check is None else bool(check(x, x_new))


def _free(g: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """The gradient in the free dofs (zero at the gauge dofs, which do not move)."""
    g = np.array(g, dtype=np.float64)
    g[fixed] = 0.0
    return g


class ReducedSystem:
    """Newton matrices with the gauge dofs eliminated, factorised on one fixed sparsity pattern.

    Rows and columns of the fixed dofs are zeroed and their diagonal set to a typical diagonal
    value; the stored pattern never changes, so the symbolic factorisation is done once.
    """

    def __init__(
        self, H: sp.csr_matrix, fixed: np.ndarray, backend: str | None, shared: bool = False
    ):
        n = H.shape[0]
        is_fixed = np.zeros(n, dtype=bool)
        is_fixed[fixed] = True
        rows = np.repeat(np.arange(n), np.diff(H.indptr))
        self.indptr, self.indices = H.indptr.copy(), H.indices.copy()
        diagonal = rows == self.indices
        if np.count_nonzero(diagonal) != n:
            raise FactorizationError("Hessian pattern must store the whole diagonal")
        self.diagonal = np.flatnonzero(diagonal)
        self.killed = np.flatnonzero(is_fixed[rows] | is_fixed[self.indices])
        self.fixed_diagonal = np.flatnonzero(diagonal & is_fixed[rows])
        self.fixed = fixed
        # shared: the thread's solver for this pattern (`_pattern_solver`), for callers that use
        # each factor before the next factorisation; holders of several factors need their own.
        self.solver = (
            _pattern_solver(H, backend) if shared else SPDSolver(H, backend, check_symmetric=False)
        )

    def solve(self, factor, b: np.ndarray) -> np.ndarray:
        """`factor`'s solution for b with the fixed dofs held: zero in b and in the result."""
        b = np.array(b, dtype=np.float64)
        b[self.fixed] = 0.0
        x = factor.solve(b)
        x[self.fixed] = 0.0
        return x

    def matrix(self, H: sp.csr_matrix, tau: float) -> sp.csr_matrix:
        data = np.array(H.data, dtype=np.float64)
        scale = float(np.mean(np.abs(data[self.diagonal]))) or 1.0
        data[self.killed] = 0.0
        data[self.fixed_diagonal] = scale
        if tau:
            data[self.diagonal] += tau * scale
        return sp.csr_matrix((data, self.indices, self.indptr), shape=H.shape)


_SOLVERS = threading.local()


def _pattern_solver(H: sp.csr_matrix, backend: str | None) -> SPDSolver:
    """An `SPDSolver` for H's sparsity pattern, reused across the Newton solves of one thread
    (its symbolic analysis costs as much as a few numeric factorisations on a 1000-vertex mesh,
    and projections and fits run many short solves on one pattern). Per thread, because a solver
    holds one numeric factor at a time."""
    cache = getattr(_SOLVERS, "cache", None)
    if cache is None:
        cache = _SOLVERS.cache = OrderedDict()
    digest = hashlib.blake2b(H.indptr.tobytes(), digest_size=16)
    digest.update(H.indices.tobytes())
    key = (H.shape, H.nnz, backend, digest.digest())
    solver = cache.pop(key, None)
    if solver is None:
        solver = SPDSolver(H, backend, check_symmetric=False)
    cache[key] = solver
    while len(cache) > 8:
        cache.popitem(last=False)
    return solver


def factorize_shifted(factorize: Callable, shift: float, region: TrustRegion, rep):
    """`factorize(shift)`, the shift raised (`TrustRegion.raised`) while it fails with
    FactorizationError (the shifted matrix not positive definite). Returns (its result, the
    shift used); counts the time in rep.seconds_factorisation and each raise in
    rep.regularisations."""
    for _ in range(MAX_TRIALS):
        t0 = time.perf_counter()
        try:
            factor = factorize(shift)
        except FactorizationError:
            shift = region.raised(shift)
            rep.regularisations += 1
            continue
        finally:
            rep.seconds_factorisation += time.perf_counter() - t0
        return factor, shift
    raise ConvergenceError("no positive definite shift found even with strong regularisation", rep)


def _shifted_step(system: ReducedSystem, H, g, region: TrustRegion, rep):
    """The step of (H + shift c I) d = -g on the reduced system at the region's trial shift;
    where the matrix is not positive definite (its Cholesky fails) or d does not descend, the
    shift rises to the region's, then by `SHIFT_FACTOR` at a time. Returns (d, the shift used)."""
    shift = region.trial_shift()
    for _ in range(MAX_TRIALS):
        factor, shift = factorize_shifted(
            lambda s: system.solver.factorize(system.matrix(H, s)), shift, region, rep
        )
        t0 = time.perf_counter()
        dx = system.solve(factor, -g)
        rep.seconds_solve += time.perf_counter() - t0
        if np.all(np.isfinite(dx)) and g @ dx < 0:
            return dx, shift
        shift = region.raised(shift)
        rep.regularisations += 1
    raise ConvergenceError("no descent direction found even with strong regularisation", rep)
