r"""The discrete Fréchet mean over a spider of K-geodesics (paper eq. 10, section 8).

    mean = argmin_m  sum_i w_i E[s^i_0, ..., s^i_K],   s^i_0 = s^i (input),  s^i_K = m,

every arm oriented from its input to the mean (DESIGN.md), so the mean's Euler-Lagrange equation is
eq. 25, sum_i w_i W_,2[s^i_{K-1}, m] = 0, and the mean update is an elastic average with the mean as
the deformed argument. Solved by alternating relaxation (all n arms with the mean fixed, through the
`Executor`; then the mean) and cascadic refinement in K: 1, 2, 4, ..., new nodes initialised as the
elastic averages of their neighbours (eq. 24 at tau = 1/2). Stops when the Euler-Lagrange residuals
of every arm (eq. 23) and of the mean (eq. 25) are below the tolerance.

Finishing solvers at the final K (see `frechet_mean`'s `method`):
  `schur_newton` (default) Newton on all arms and the mean, the mean block solved by PCG on its
                 Schur complement (one Cholesky per arm and one for the mean block, never the
                 coupled matrix, whose mean block fills in densely). Cactus, 15 poses, 1000
                 vertices, K = 4: ~2 s per step, 4 steps from one round per level.
  `mean_newton`  Newton on the reduced functional of the mean, the arms relaxed at every step:
                 slower per step, robust far from the solution; the fallback of `schur_newton`.
  `coupled_newton` the same Newton as `schur_newton` with the whole system factorised (`sp.bmat` +
                 CHOLMOD, ~7 s per step on the cactus): method "direct".
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .deformation_energy import DeformationEnergy
from .elastic_average import ElasticAverageObjective, minimize_single_shape, weighted_midpoint
from .errors import ConvergenceError, FactorizationError, ParameterError
from .executor import Executor, LocalExecutor
from .gauge import align_to_references, gauge_dofs, stacked_gauge_dofs
from .geodesic import _check_K, geodesic
from .newton import NewtonOptions, ReducedSystem, newton_minimize
from .path_energy import (
    PathObjective,
    euler_lagrange_residual,
    path_energy,
    tridiagonal_layout,
)
from .topology import check_vertices


@dataclass
class Spider:
    """Inputs, mean and the n arms (n, K+1, M, 3) from each input (node 0) to the mean (node K)."""

    energy: DeformationEnergy
    weights: np.ndarray
    arms: np.ndarray
    rounds: int = 0
    history: list = field(default_factory=list)

    @property
    def K(self) -> int:
        return self.arms.shape[1] - 1

    @property
    def mean(self) -> np.ndarray:
        return self.arms[0, -1]

    @property
    def inputs(self) -> np.ndarray:
        return self.arms[:, 0]

    @property
    def functional(self) -> float:
        """sum_i w_i E[arm_i] (with unit weights and K = 1: sum_i W[s_i, mean])."""
        return float(
            sum(
                w * path_energy(self.energy, a)
                for w, a in zip(self.weights, self.arms, strict=True)
            )
        )

    @property
    def mean_residual(self) -> float:
        """|sum_i w_i W_,2[s^i_{K-1}, mean]| (eq. 25)."""
        g = sum(
            w * self.energy.grad2(a[-2], a[-1])
            for w, a in zip(self.weights, self.arms, strict=True)
        )
        return float(np.linalg.norm(g))

    @property
    def arm_residuals(self) -> np.ndarray:
        """Euler-Lagrange residual norm (eq. 23) of every arm; zeros for K = 1."""
        if self.K < 2:
            return np.zeros(self.arms.shape[0])
        return np.array(
            [np.linalg.norm(euler_lagrange_residual(self.energy, a)) for a in self.arms]
        )


# Newton steps of `schur_newton` before `mean_newton` takes over (the coupled Newton is fast near
# the solution but can wander far from it).
SCHUR_MAX_ITER = 8
# Tolerance of the cascade's midpoints and relaxations before `schur_newton`.
LOOSE_TOL = 1e-4


def _medoid(energy, shapes, weights) -> int:
    """The input with the least weighted elastic energy to all inputs: the start of the mean."""
    n = shapes.shape[0]
    cost = [
        float(weights @ energy.energy_batch(shapes, np.repeat(shapes[j : j + 1], n, 0)))
        for j in range(n)
    ]
    return int(np.argmin(cost))


def _mean_update(energy, arms, weights, options) -> np.ndarray:
    """argmin_m sum_i w_i W[s^i_{K-1}, m] from the current mean (eq. 25)."""
    objective = ElasticAverageObjective(
        energy, undeformed=list(zip(weights, arms[:, -2], strict=True))
    )
    return minimize_single_shape(energy, objective, arms[0, -1], options)[0]


def _refine(energy, arm, options) -> np.ndarray:
    """Arm with K nodes -> 2K: old nodes kept at even indices, midpoints in between."""
    K = arm.shape[0] - 1
    out = np.empty((2 * K + 1,) + arm.shape[1:])
    out[0::2] = arm
    for k in range(K):
        out[2 * k + 1] = weighted_midpoint(energy, arm[k], arm[k + 1], 0.5, options)
    return out


class SpiderObjective:
    """sum_i w_i E[s^i, x^i_1, ..., x^i_{K-1}, m] over all inner arm nodes and the mean m."""

    def __init__(self, energy, inputs, weights, K):
        self.energy, self.inputs, self.weights, self.K = energy, inputs, weights, K
        n, M = inputs.shape[:2]
        self.n, self.inner = n, (n, K - 1, M, 3)
        self.size = n * (K - 1) * M * 3

    def arms(self, x: np.ndarray) -> np.ndarray:
        inner = x[: self.size].reshape(self.inner)
        mean = x[self.size :].reshape(self.inputs.shape[1:])
        n = self.n
        return np.concatenate(
            [self.inputs[:, None], inner, np.broadcast_to(mean, (n, 1) + mean.shape)], axis=1
        )

    def value(self, x):
        arms = self.arms(x)
        return float(
            sum(w * path_energy(self.energy, a) for w, a in zip(self.weights, arms, strict=True))
        )

    def gradient(self, x):
        arms, K = self.arms(x), self.K
        inner = [
            w * K * euler_lagrange_residual(self.energy, a)
            for w, a in zip(self.weights, arms, strict=True)
        ]
        mean = sum(
            w * K * self.energy.grad2(a[-2], a[-1]) for w, a in zip(self.weights, arms, strict=True)
        )
        return np.concatenate([np.ravel(inner), np.ravel(mean)])

    def hessian(self, x):
        arms, K, pattern = self.arms(x), self.K, self.energy.pattern
        diagonal, coupling = [], []
        mean_block = np.zeros((pattern.n_blocks, 3, 3))
        zero = sp.csr_matrix((3 * pattern.n_rows, 3 * pattern.n_rows))
        for w, a in zip(self.weights, arms, strict=True):
            path = PathObjective(self.energy, a[0], a[-1], K)
            diagonal.append(w * path.hessian(a[1:-1].ravel()).tocsr())
            h12, h22 = self.energy.hessian_blocks(a[-2], a[-1], ("12", "22"))
            mean_block += w * K * h22
            coupling.append(sp.vstack([zero] * (K - 2) + [pattern.to_csr(w * K * h12)]))
        blocks = [[None] * (self.n + 1) for _ in range(self.n + 1)]
        for i in range(self.n):
            blocks[i][i] = diagonal[i]
            blocks[i][self.n] = coupling[i]
            blocks[self.n][i] = coupling[i].T
        blocks[self.n][self.n] = pattern.to_csr(mean_block)
        return sp.bmat(blocks, format="csr")


def coupled_newton(energy, spider: Spider, options: NewtonOptions) -> Spider:
    """All arms and the mean at once by Newton on `SpiderObjective` (K >= 2)."""
    K = spider.K
    objective = SpiderObjective(energy, spider.inputs, spider.weights, K)
    free = np.concatenate([spider.arms[:, 1:-1].reshape(-1, *spider.mean.shape), spider.mean[None]])
    x, report = newton_minimize(objective, free.ravel(), stacked_gauge_dofs(free), options)
    moved = align_to_references(x.reshape(free.shape), free, energy.topology.faces)
    spider.arms = objective.arms(moved.ravel())
    spider.history.append((K, spider.functional, float(spider.arm_residuals.max())))
    return spider


# --- Newton on all arms and the mean, the mean block solved by its Schur complement --------------


def _arm_linearisation(energy, arm, weight):
    """Hessian of w E[arm] in its inner nodes (CSR) and its coupling w K W_,12[x_{K-1}, mean] to
    the mean (CSR, rows: the last inner node). A plain function of arrays: an executor task."""
    K = arm.shape[0] - 1
    pattern = energy.pattern
    diag, upper = [], []
    h22_prev = energy.hessian_blocks(arm[0], arm[1], ("22",))[0]
    coupling = None
    for k in range(1, K):
        if k == K - 1:
            h11, h12 = energy.hessian_blocks(arm[k], arm[k + 1], ("11", "12"))
            diag.append(K * (h22_prev + h11))
            coupling = K * h12
        else:
            h11, h12, h22 = energy.hessian_blocks(arm[k], arm[k + 1], ("11", "12", "22"))
            diag.append(K * (h22_prev + h11))
            upper.append(K * h12)
            h22_prev = h22
    layout = tridiagonal_layout(pattern, K - 1)
    H = layout.assemble(np.stack(diag), np.stack(upper) if upper else np.zeros((0,)))
    return weight * H.tocsr(), pattern.to_csr(weight * coupling)


class _Regularised:
    """A `ReducedSystem` and its factor of H + tau * scale * I, tau raised until H is PD."""

    def __init__(self, fixed, backend):
        self.fixed, self.backend = fixed, backend
        self.system, self.tau, self.factor, self.H = None, 0.0, None, None
        self.regularisations = 0

    def factorize(self, H, tau=None):
        if self.system is None:
            self.system = ReducedSystem(H, self.fixed, self.backend)
        self.H = H
        tau = self.tau if tau is None else tau
        for _ in range(40):
            try:
                self.factor = self.system.solver.factorize(self.system.matrix(H, tau))
                self.tau = tau
                return
            except FactorizationError:
                tau = max(10.0 * tau, 1e-8)
                self.regularisations += 1
        raise ConvergenceError("Fréchet mean: a block stays indefinite under strong regularisation")

    def raise_tau(self):
        self.factorize(self.H, max(10.0 * self.tau, 1e-8))

    def scale(self):
        """The diagonal shift tau * scale of the current factor."""
        data = self.H.data[self.system.diagonal]
        return self.tau * (float(np.mean(np.abs(data))) or 1.0)

    def solve(self, b):
        b = np.array(b, dtype=np.float64)
        b[self.fixed] = 0.0
        x = self.factor.solve(b)
        x[self.fixed] = 0.0
        return x

    def relax(self):
        self.tau = self.tau / 10.0 if self.tau > 1e-12 else 0.0


def _pcg(apply, precondition, b, rtol, max_iter):
    """Preconditioned CG for S x = b; returns (x, iterations, negative_curvature)."""
    x = np.zeros_like(b)
    r = b.copy()
    bnorm = float(np.linalg.norm(b))
    if bnorm == 0.0:
        return x, 0, False
    z = precondition(r)
    p = z.copy()
    rz = float(r @ z)
    for it in range(1, max_iter + 1):
        Sp = apply(p)
        curvature = float(p @ Sp)
        if not curvature > 0.0:
            return x, it, True
        alpha = rz / curvature
        x += alpha * p
        r -= alpha * Sp
        if np.linalg.norm(r) <= rtol * bnorm:
            return x, it, False
        z = precondition(r)
        rz_new = float(r @ z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, max_iter, False


@dataclass
class SchurNewtonReport:
    """What one `schur_newton` solve did."""

    converged: bool = False
    iterations: int = 0
    cg_iterations: list = field(default_factory=list)
    regularisations: int = 0
    arm_residual: float = float("nan")
    mean_residual: float = float("nan")
    seconds: float = 0.0
    seconds_linearisation: float = 0.0
    seconds_factorisation: float = 0.0
    seconds_cg: float = 0.0
    seconds_line_search: float = 0.0
    message: str = ""


def _spider_value(energy, arms, weights) -> float:
    """sum_i w_i E[arm_i], all n K pairs in one batched energy call."""
    n, K1 = arms.shape[:2]
    K = K1 - 1
    W = energy.energy_batch(
        arms[:, :-1].reshape((-1,) + arms.shape[2:]), arms[:, 1:].reshape((-1,) + arms.shape[2:])
    ).reshape(n, K)
    return float(K * np.sum(weights[:, None] * W))


def _spider_residuals(energy, arms, weights):
    """Euler-Lagrange residuals of every arm (n, K-1, M, 3) (eq. 23) and of the mean (M, 3)
    (eq. 25, sum_i w_i W_,2[s^i_{K-1}, mean])."""
    arm = np.stack([euler_lagrange_residual(energy, a) for a in arms])
    return arm, energy.grad2_sum(arms[:, -2], arms[0, -1], weights)


def schur_newton(
    energy: DeformationEnergy,
    spider: Spider,
    options: NewtonOptions = NewtonOptions(),
    tol: float | None = None,
    max_iter: int | None = None,
    executor: Executor | None = None,
    callback=None,
    stage: str = "",
) -> tuple[Spider, SchurNewtonReport]:
    r"""Newton on all inner arm nodes and the mean at once (K >= 2), the linear system solved by
    eliminating the arms:

        [A C; C^T H] [dx; dm] = -[g_x; g_m],  A = diag(A_i) (arm i's path Hessian, block
        tridiagonal), C_i = w_i K W_,12[s^i_{K-1}, m] (only the last inner node couples),
        H = sum_i w_i K W_,22[s^i_{K-1}, m];
        (H - sum_i C_i^T A_i^{-1} C_i) dm = -(g_m - sum_i C_i^T A_i^{-1} g_i)   by PCG,
        preconditioned by H^{-1} (spectrum of the preconditioned Schur complement ~ [1/K, 1]);
        dx_i = -A_i^{-1} (g_i + C_i dm).

    One sparse Cholesky per arm (its own small pattern) and one for H: no factorisation of the
    coupled matrix, whose mean block fills in densely. Every block is regularised by tau I until
    it is positive definite (the mean block also when CG meets negative curvature); the step is
    an Armijo backtracking line search on the functional. Gauge: 6 dofs of every inner node and
    of the mean are held (`gauge.py`); at the end every free shape is aligned rigidly onto its
    start. Stops when every arm's (eq. 23) and the mean's (eq. 25) residual is <= tol
    (default options.tol).
    """
    t_start = time.perf_counter()
    tol = options.tol if tol is None else float(tol)
    max_iter = options.max_iter if max_iter is None else int(max_iter)
    executor = executor or LocalExecutor()
    rep = SchurNewtonReport()
    K, weights = spider.K, np.asarray(spider.weights, dtype=np.float64)
    if K < 2:
        raise ParameterError("schur_newton needs K >= 2 (K = 1 is an elastic average)")
    arms = np.array(spider.arms, dtype=np.float64)
    n, M = arms.shape[0], arms.shape[2]
    dim = 3 * M
    size = (K - 1) * dim
    last = slice((K - 2) * dim, size)
    inner_ref, mean_ref = arms[:, 1:-1].copy(), arms[0, -1].copy()
    arm_blocks = [_Regularised(stacked_gauge_dofs(a), options.backend) for a in inner_ref]
    mean_block = _Regularised(gauge_dofs(mean_ref), options.backend)
    pattern = energy.pattern

    f = _spider_value(energy, arms, weights)
    el, gm = _spider_residuals(energy, arms, weights)
    while True:
        rep.arm_residual = float(np.linalg.norm(el.reshape(n, -1), axis=1).max())
        rep.mean_residual = float(np.linalg.norm(gm))
        if rep.iterations:
            spider.arms = arms
            spider.history.append((K, f, rep.arm_residual))
            if callback is not None:
                callback(f"{stage}Newton {rep.iterations}", spider)
        if rep.arm_residual <= tol and rep.mean_residual <= tol:
            rep.converged = True
            break
        if rep.iterations >= max_iter:
            rep.message = f"no convergence in {max_iter} iterations"
            break
        # gradient of the functional in the free dofs
        g_arm = [w * K * e.ravel() for w, e in zip(weights, el, strict=True)]
        for g, blk in zip(g_arm, arm_blocks, strict=True):
            g[blk.fixed] = 0.0
        g_mean = K * gm.ravel()
        g_mean[mean_block.fixed] = 0.0
        gnorm = float(np.sqrt(sum(g @ g for g in g_arm) + g_mean @ g_mean))

        t0 = time.perf_counter()
        lin = executor.map(
            lambda item: _arm_linearisation(energy, item[0], item[1]),
            list(zip(arms, weights, strict=True)),
        )
        H_mean = pattern.to_csr(energy.hessian22_sum_blocks(arms[:, -2], arms[0, -1], K * weights))
        rep.seconds_linearisation += time.perf_counter() - t0
        t0 = time.perf_counter()
        for blk, (H, _) in zip(arm_blocks, lin, strict=True):
            blk.factorize(H)
        mean_block.factorize(H_mean)
        rep.seconds_factorisation += time.perf_counter() - t0
        couplings = [C for _, C in lin]

        def lift(C, v):
            y = np.zeros(size)
            y[last] = C @ v
            return y

        t0 = time.perf_counter()
        u = [blk.solve(g) for blk, g in zip(arm_blocks, g_arm, strict=True)]  # A_i^{-1} g_i
        rhs = -g_mean + sum(C.T @ ui[last] for C, ui in zip(couplings, u, strict=True))
        rhs[mean_block.fixed] = 0.0
        # forcing term of the inexact Newton step
        rtol = min(1e-2, max(1e-10, gnorm))
        while True:
            shift = mean_block.scale()

            def apply(v, shift=shift, H_mean=H_mean, couplings=couplings):
                out = H_mean @ v + shift * v
                for C, blk in zip(couplings, arm_blocks, strict=True):
                    out -= C.T @ blk.solve(lift(C, v))[last]
                out[mean_block.fixed] = 0.0
                return out

            dm, its, negative = _pcg(apply, mean_block.solve, rhs, rtol, 200)
            rep.cg_iterations.append(its)
            if not negative:
                break
            mean_block.raise_tau()
            rep.regularisations += 1
        dx = [
            -(ui + blk.solve(lift(C, dm)))
            for ui, blk, C in zip(u, arm_blocks, couplings, strict=True)
        ]
        rep.seconds_cg += time.perf_counter() - t0
        slope = float(sum(g @ d for g, d in zip(g_arm, dx, strict=True)) + g_mean @ dm)

        t0 = time.perf_counter()
        step_inner = np.stack(dx).reshape(inner_ref.shape)
        step_mean = dm.reshape(mean_ref.shape)
        step, accepted = 1.0, False
        while slope < 0 and step >= options.min_step:
            trial = arms.copy()
            trial[:, 1:-1] += step * step_inner
            trial[:, -1] += step * step_mean
            f_new = _spider_value(energy, trial, weights)
            if np.isfinite(f_new) and f_new <= f + options.armijo * step * slope:
                accepted = True
                break
            if np.isfinite(f_new) and abs(f_new - f) <= 1e-14 * max(abs(f), 1e-300):
                el_new, gm_new = _spider_residuals(energy, trial, weights)
                if np.sqrt(np.sum(el_new**2) + np.sum(gm_new**2)) < np.sqrt(
                    np.sum(el**2) + np.sum(gm**2)
                ):
                    accepted = True
                    break
            step *= 0.5
        rep.seconds_line_search += time.perf_counter() - t0
        if not accepted:
            rep.message = (
                f"line search stalled at iteration {rep.iterations} (slope {slope:.3e}, "
                f"arm residual {rep.arm_residual:.3e}, mean residual {rep.mean_residual:.3e})"
            )
            break
        arms, f = trial, f_new
        el, gm = _spider_residuals(energy, arms, weights)
        rep.iterations += 1
        for blk in arm_blocks:
            blk.relax()
        mean_block.relax()
    rep.regularisations += sum(b.regularisations for b in arm_blocks) + mean_block.regularisations
    moved = align_to_references(
        np.concatenate([arms[:, 1:-1].reshape((-1, M, 3)), arms[0, -1][None]]),
        np.concatenate([inner_ref.reshape((-1, M, 3)), mean_ref[None]]),
        energy.topology.faces,
    )
    arms[:, 1:-1] = moved[:-1].reshape(inner_ref.shape)
    arms[:, -1] = moved[-1]
    spider.arms = arms
    rep.seconds = time.perf_counter() - t_start
    return spider, rep


def _relax_arm(energy, arm, mean, options, fallback=None):
    """Arm `arm` (K+1, M, 3) relaxed with its ends arm[0] and `mean` fixed (an executor task: a
    plain function of arrays). Started at arm's inner nodes, else at `fallback`'s, else at the
    default initial path; returns (nodes, Newton iterations), or (None, message) when no start
    converges."""
    K = arm.shape[0] - 1
    message = ""
    for start in (arm, fallback, "rotation"):
        if start is None:
            continue
        init = start if isinstance(start, str) else start[1:-1]
        try:
            g = geodesic(energy, arm[0], mean, K, init=init, options=options)
        except ConvergenceError as exc:
            message = str(exc)
            continue
        return g.nodes, g.report.iterations
    return None, message


def _relax_arms(energy, arms, mean, options, executor, fallback=None):
    """All arms relaxed towards `mean` through the executor: (arms, iterations) or None."""
    fallback = [None] * len(arms) if fallback is None else list(fallback)
    results = executor.map(
        lambda item: _relax_arm(energy, item[0], mean, options, item[1]),
        list(zip(arms, fallback, strict=True)),
    )
    if any(nodes is None for nodes, _ in results):
        return None
    out = np.stack([nodes for nodes, _ in results])
    out[:, -1] = mean
    return out, [its for _, its in results]


@dataclass
class MeanNewtonReport:
    """What one `mean_newton` solve did."""

    converged: bool = False
    iterations: int = 0
    fallbacks: int = 0
    cg_iterations: list = field(default_factory=list)
    arm_iterations: list = field(default_factory=list)
    steps: list = field(default_factory=list)
    regularisations: int = 0
    arm_residual: float = float("nan")
    mean_residual: float = float("nan")
    seconds: float = 0.0
    seconds_relaxation: float = 0.0
    seconds_linearisation: float = 0.0
    seconds_cg: float = 0.0
    message: str = ""


def mean_newton(
    energy: DeformationEnergy,
    spider: Spider,
    options: NewtonOptions = NewtonOptions(),
    tol: float | None = None,
    max_iter: int | None = None,
    executor: Executor | None = None,
    callback=None,
    stage: str = "",
    relaxed: bool = False,
) -> tuple[Spider, MeanNewtonReport]:
    r"""Newton on the reduced functional F(m) = sum_i w_i min_{inner nodes} E[s_i, ..., m] (K >= 2):
    the arms are eliminated, every iterate has them relaxed (each a geodesic solve, through the
    executor).

        grad F = sum_i w_i K W_,2[s^i_{K-1}, m]   (envelope theorem; eq. 25 times K)
        Hess F = H - sum_i C_i^T A_i^{-1} C_i,    H = sum_i w_i K W_,22[s^i_{K-1}, m],
                 A_i arm i's path Hessian in its inner nodes, C_i = w_i K W_,12[s^i_{K-1}, m]
                 (only the last inner node couples to the mean).

    Hess F dm = -grad F is solved by PCG preconditioned by H^{-1} (one sparse Cholesky of the mean
    block; the preconditioned operator is I - H^{-1} sum C^T A^{-1} C, spectrum about [1/K, 1]),
    each CG iteration one back-solve per arm with its factor, to a relative tolerance that
    shrinks with |grad F| (inexact Newton). The arms are warm-started at their linear response
    -A_i^{-1} C_i dm. A step is accepted by Armijo on F (arms re-relaxed), halved otherwise; when
    that fails or CG meets negative curvature too often, one alternating round (mean as elastic
    average of the arms' last inner nodes, arms relaxed) replaces it, which never increases F.
    Gauge: 6 dofs of the mean and of every inner node are held, as in `newton_minimize`.
    Stops when every arm's (eq. 23) and the mean's (eq. 25) residual is <= tol (options.tol).
    """
    t_start = time.perf_counter()
    tol = options.tol if tol is None else float(tol)
    max_iter = options.max_iter if max_iter is None else int(max_iter)
    executor = executor or LocalExecutor()
    rep = MeanNewtonReport()
    K, weights = spider.K, np.asarray(spider.weights, dtype=np.float64)
    if K < 2:
        raise ParameterError("mean_newton needs K >= 2 (K = 1 is an elastic average)")
    arm_options = dataclasses.replace(options, tol=tol)
    arms = np.array(spider.arms, dtype=np.float64)
    n, M = arms.shape[0], arms.shape[2]
    dim = 3 * M
    size = (K - 1) * dim
    last = slice((K - 2) * dim, size)
    mean_ref = arms[0, -1].copy()
    pattern = energy.pattern
    if not relaxed:
        t0 = time.perf_counter()
        result = _relax_arms(energy, arms, mean_ref, arm_options, executor)
        if result is None:
            raise ConvergenceError("Fréchet mean: an arm does not relax towards the mean")
        arms, its = result
        rep.arm_iterations.append(its)
        rep.seconds_relaxation += time.perf_counter() - t0
    arm_blocks = [_Regularised(stacked_gauge_dofs(a[1:-1]), options.backend) for a in arms]
    mean_block = _Regularised(gauge_dofs(mean_ref), options.backend)

    def lift(C, v):
        y = np.zeros(size)
        y[last] = C @ v
        return y

    f = _spider_value(energy, arms, weights)
    while True:
        el = np.stack([euler_lagrange_residual(energy, a) for a in arms])
        gm = energy.grad2_sum(arms[:, -2], arms[0, -1], weights)
        rep.arm_residual = float(np.linalg.norm(el.reshape(n, -1), axis=1).max())
        rep.mean_residual = float(np.linalg.norm(gm))
        spider.arms = arms
        spider.history.append((K, f, rep.arm_residual))
        if callback is not None:
            callback(f"{stage}Newton {rep.iterations}", spider)
        if rep.arm_residual <= tol and rep.mean_residual <= tol:
            rep.converged = True
            break
        if rep.iterations >= max_iter:
            rep.message = (
                f"no convergence in {max_iter} iterations (arm residual {rep.arm_residual:.3e}, "
                f"mean residual {rep.mean_residual:.3e})"
            )
            break
        rep.iterations += 1
        g = K * gm.ravel()
        g[mean_block.fixed] = 0.0

        t0 = time.perf_counter()
        lin = executor.map(
            lambda item: _arm_linearisation(energy, item[0], item[1]),
            list(zip(arms, weights, strict=True)),
        )
        H_mean = pattern.to_csr(energy.hessian22_sum_blocks(arms[:, -2], arms[0, -1], K * weights))
        for blk, (H, _) in zip(arm_blocks, lin, strict=True):
            blk.factorize(H)
        mean_block.factorize(H_mean)
        couplings = [C for _, C in lin]
        rep.seconds_linearisation += time.perf_counter() - t0

        t0 = time.perf_counter()
        rtol = min(1e-2, max(1e-10, float(np.linalg.norm(g))))
        dm = None
        for _ in range(8):
            shift = mean_block.scale()

            def apply(v, shift=shift, H_mean=H_mean, couplings=couplings):
                out = H_mean @ v + shift * v
                for C, blk in zip(couplings, arm_blocks, strict=True):
                    out -= C.T @ blk.solve(lift(C, v))[last]
                out[mean_block.fixed] = 0.0
                return out

            x, its, negative = _pcg(apply, mean_block.solve, -g, rtol, 100)
            rep.cg_iterations.append(its)
            if not negative:
                dm = x
                break
            mean_block.raise_tau()
            rep.regularisations += 1
        predictions = (
            None
            if dm is None
            else [-blk.solve(lift(C, dm)) for blk, C in zip(arm_blocks, couplings, strict=True)]
        )
        rep.seconds_cg += time.perf_counter() - t0

        accepted = False
        if dm is not None and float(g @ dm) < 0:
            slope = float(g @ dm)
            step = 1.0
            for _ in range(6):
                trial = arms.copy()
                trial[:, -1] += step * dm.reshape(M, 3)
                trial[:, 1:-1] += step * np.stack(predictions).reshape(trial[:, 1:-1].shape)
                t0 = time.perf_counter()
                result = _relax_arms(
                    energy, trial, trial[0, -1], arm_options, executor, fallback=arms
                )
                rep.seconds_relaxation += time.perf_counter() - t0
                if result is not None:
                    f_new = _spider_value(energy, result[0], weights)
                    if np.isfinite(f_new) and (
                        f_new <= f + options.armijo * step * slope
                        or abs(f_new - f) <= 1e-14 * max(abs(f), 1e-300)
                    ):
                        arms, f, accepted = result[0], f_new, True
                        rep.arm_iterations.append(result[1])
                        rep.steps.append(step)
                        break
                step *= 0.5
        if not accepted:  # one alternating round: never increases F
            rep.fallbacks += 1
            t0 = time.perf_counter()
            mean = _mean_update(energy, arms, weights, arm_options)
            result = _relax_arms(energy, arms, mean, arm_options, executor)
            rep.seconds_relaxation += time.perf_counter() - t0
            if result is None:
                raise ConvergenceError("Fréchet mean: an arm does not relax towards the mean")
            arms = result[0]
            rep.arm_iterations.append(result[1])
            rep.steps.append(0.0)
            f = _spider_value(energy, arms, weights)
        for blk in arm_blocks:
            blk.relax()
        mean_block.relax()
    rep.regularisations += sum(b.regularisations for b in arm_blocks) + mean_block.regularisations
    spider.arms = arms
    rep.seconds = time.perf_counter() - t_start
    return spider, rep


def frechet_mean(
    energy: DeformationEnergy,
    shapes,
    K: int = 4,
    weights=None,
    options: NewtonOptions = NewtonOptions(),
    alternating_rounds: int = 3,
    coupled: bool = True,
    executor: Executor | None = None,
    callback=None,
    method: str = "schur",
) -> Spider:
    """The discrete Fréchet mean of `shapes` (n, M, 3) with K-geodesic arms (see module docstring).

    options.tol bounds every arm's and the mean's Euler-Lagrange residual; `callback(stage, spider)`
    is called after every alternating round and every Newton iteration.

    method "schur" (default, with `coupled`): one alternating round at every K of the cascade (the
    intermediate levels only provide starting points), then Newton on all arms and the mean at the
    final K with the mean block solved by its Schur complement (`schur_newton`); should that not
    converge within `SCHUR_MAX_ITER` steps, Newton on the reduced functional of the mean with the
    arms relaxed at every step (`mean_newton`) finishes it.
    method "direct": up to `alternating_rounds` alternating rounds at every K (the scheme contracts
    only linearly, by about (K-1)/K per round); if the final K is not converged then, the coupled
    Newton with a direct factorisation of the whole system (`coupled_newton`) finishes it.
    Without `coupled`: alternating rounds only, and a ConvergenceError if they do not converge.
    """
    if method not in ("schur", "direct"):
        raise ParameterError(f"method must be 'schur' or 'direct', got {method!r}")
    K = _check_K(K)
    shapes = np.stack(
        [check_vertices(s, energy.topology, name=f"shape {i}") for i, s in enumerate(shapes)]
    )
    n = shapes.shape[0]
    weights = np.full(n, 1.0 / n) if weights is None else np.asarray(weights, dtype=np.float64)
    if weights.shape != (n,) or not np.all(np.isfinite(weights)) or np.any(weights < 0):
        raise ParameterError(f"weights must be {n} finite numbers >= 0")
    if weights.sum() <= 0:
        raise ParameterError("weights must not all be zero")
    executor = executor or LocalExecutor()
    schur = coupled and method == "schur"
    rounds = 1 if schur else alternating_rounds
    # The Schur-complement Newton finishes the final level: the cascade only supplies its start,
    # so its midpoints and relaxations are solved loosely.
    loose = dataclasses.replace(options, tol=max(options.tol, LOOSE_TOL)) if schur else options

    # K = 1: the elastic average sum_i w_i W[s_i, m], from the medoid.
    start = shapes[_medoid(energy, shapes, weights)]
    objective = ElasticAverageObjective(energy, undeformed=list(zip(weights, shapes, strict=True)))
    mean = minimize_single_shape(energy, objective, start, options)[0]
    spider = Spider(energy, weights, np.stack([np.stack([s, mean]) for s in shapes]))
    spider.history.append((1, spider.functional, 0.0))
    if callback is not None:
        callback("K=1", spider)

    levels = []
    k = 2
    while k < K:
        levels.append(k)
        k *= 2
    if K > 1:
        levels.append(K)
    for level in levels:
        current = spider.K
        if level == 2 * current:
            arms = executor.map(lambda arm: _refine(energy, arm, loose), list(spider.arms))
        else:  # K not a power of two: new arms of that length, from their default starts
            arms = executor.map(
                lambda a, level=level: geodesic(energy, a[0], a[-1], level, options=options).nodes,
                list(spider.arms),
            )
        spider.arms = np.stack(arms)
        final = level == K
        converged = False
        for round_ in range(rounds):
            mean = spider.mean
            result = _relax_arms(energy, spider.arms, mean, loose, executor)
            if result is None:
                raise ConvergenceError(
                    f"Fréchet mean: an arm does not relax towards the mean at K = {level}"
                )
            spider.arms = result[0]
            mean = _mean_update(energy, spider.arms, weights, options)
            spider.arms[:, -1] = mean
            spider.rounds += 1
            residual = float(spider.arm_residuals.max())
            spider.history.append((level, spider.functional, residual))
            if callback is not None:
                callback(f"K={level} round {round_ + 1}", spider)
            if residual <= options.tol and spider.mean_residual <= options.tol:
                converged = True
                break
        if converged or not final:
            continue
        if schur:
            spider, report = schur_newton(
                energy,
                spider,
                options,
                max_iter=min(SCHUR_MAX_ITER, options.max_iter),
                executor=executor,
                callback=callback,
                stage=f"K={level} coupled ",
            )
            if not report.converged:
                spider, report = mean_newton(
                    energy,
                    spider,
                    options,
                    executor=executor,
                    callback=callback,
                    stage=f"K={level} reduced ",
                )
            if not report.converged:
                raise ConvergenceError(f"Fréchet mean at K = {K}: {report.message}")
        elif coupled:
            spider = coupled_newton(energy, spider, options)
            if callback is not None:
                callback(f"K={level} coupled Newton", spider)
        else:
            raise ConvergenceError(
                f"Fréchet mean: {alternating_rounds} alternating rounds at K = {K} left an "
                f"arm residual of {residual:.3e} (tolerance {options.tol:.1e})"
            )
    return spider
