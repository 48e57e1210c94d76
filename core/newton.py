"""Newton's method for smooth energies of shapes, modulo rigid motions.

Minimises f(x) over x in R^n subject to C (x - x0) = 0 (the rigid gauge of every free shape, see
`rigid.py`). Each step solves the KKT system with H regularised by tau I until it is positive
definite on ker C (`kkt.GaugedSystem`), then backtracks (Armijo) and rejects non-finite energies,
which is how a step that collapses a triangle is refused.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import scipy.sparse as sp

from .errors import ConvergenceError, FactorizationError, ParameterError
from .kkt import GaugedSystem


class Objective(Protocol):
    """A twice differentiable function of the flat vector of free dofs."""

    def value(self, x: np.ndarray) -> float: ...

    def gradient(self, x: np.ndarray) -> np.ndarray: ...

    def hessian(self, x: np.ndarray) -> sp.spmatrix: ...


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

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "history"}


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
    constraints: np.ndarray,
    pinned_dofs: np.ndarray,
    options: NewtonOptions = NewtonOptions(),
    callback: Callable[[NewtonReport], None] | None = None,
) -> tuple[np.ndarray, NewtonReport]:
    """argmin f(x) subject to constraints (x - x0) = 0, by damped, regularised Newton.

    Returns (x, report); raises ConvergenceError (with `.report`) when the tolerance is not met.
    """
    start = time.perf_counter()
    rep = NewtonReport()
    x = np.array(x0, dtype=np.float64).ravel()
    f = objective.value(x)
    if not np.isfinite(f):
        raise ConvergenceError("initial guess has a non-finite energy (a degenerate triangle?)", rep)
    g = objective.gradient(x)
    rep.initial_gradient_norm = float(np.linalg.norm(g))
    tau = 0.0
    while True:
        gnorm = float(np.linalg.norm(g))
        rep.energy, rep.gradient_norm = float(f), gnorm
        rep.history.append((float(f), gnorm))
        if callback is not None:
            callback(rep)
        if gnorm <= options.tol:
            rep.converged = True
            break
        if rep.iterations >= options.max_iter:
            rep.message = f"no convergence in {options.max_iter} iterations (|grad| = {gnorm:.3e})"
            break
        t0 = time.perf_counter()
        H = objective.hessian(x).tocsr()
        rep.seconds_assembly += time.perf_counter() - t0
        dx, tau = _regularised_step(H, g, constraints, pinned_dofs, tau, options, rep)
        t0 = time.perf_counter()
        slope = float(g @ dx)
        step, accepted = 1.0, False
        while step >= options.min_step:
            x_new = x + step * dx
            f_new = objective.value(x_new)
            if np.isfinite(f_new) and f_new <= f + options.armijo * step * slope:
                accepted = True
                break
            if np.isfinite(f_new) and abs(f_new - f) <= 1e-14 * max(abs(f), 1e-300):
                # Energy differences are at round-off: judge the step by the gradient instead.
                g_new = objective.gradient(x_new)
                if np.linalg.norm(g_new) < gnorm:
                    accepted = True
                    break
            step *= 0.5
        rep.seconds_line_search += time.perf_counter() - t0
        if not accepted:
            rep.message = f"line search stalled at iteration {rep.iterations} (|grad| = {gnorm:.3e})"
            break
        x, f = x_new, f_new
        g = objective.gradient(x)
        rep.iterations += 1
        tau = tau / 10.0 if tau > 0 else 0.0
    rep.seconds = time.perf_counter() - start
    if not rep.converged:
        raise ConvergenceError("Newton solve failed: " + rep.message, rep)
    return x, rep


def _regularised_step(H, g, C, pinned_dofs, tau, options, rep):
    """Descent direction from the KKT system with H + tau I, raising tau until one exists."""
    scale = float(np.mean(np.abs(H.diagonal()))) or 1.0
    identity = sp.identity(H.shape[0], format="csr")
    for _ in range(40):
        t0 = time.perf_counter()
        try:
            system = GaugedSystem(H + tau * identity if tau > 0 else H, C, pinned_dofs, options.backend)
        except FactorizationError:
            rep.seconds_factorisation += time.perf_counter() - t0
            tau = max(10.0 * tau, 1e-8 * scale)
            rep.regularisations += 1
            continue
        rep.seconds_factorisation += time.perf_counter() - t0
        t0 = time.perf_counter()
        dx, _ = system.solve(-g)
        rep.seconds_solve += time.perf_counter() - t0
        if np.all(np.isfinite(dx)) and g @ dx < 0:
            return dx, tau
        tau = max(10.0 * tau, 1e-8 * scale)
        rep.regularisations += 1
    raise ConvergenceError("no descent direction found even with strong regularisation", rep)
