r"""Newton solvers for the whole spider at the final K: all inner arm nodes and the mean together.

`schur_newton`   the mean block solved by PCG on its Schur complement (one Cholesky per arm and
                 one for the mean block, never the coupled matrix, whose mean block fills in
                 densely); the default finisher of `frechet_mean`.
`mean_newton`    Newton on the reduced functional of the mean, the arms relaxed at every step:
                 slower per step, robust far from the solution; the fallback of `schur_newton`.
`coupled_newton` the same Newton as `schur_newton` with the whole system factorised
                 (`SpiderObjective`, `sp.bmat` + CHOLMOD).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from functools import partial

import numpy as np
import scipy.sparse as sp

from ..energy.deformation_energy import DeformationEnergy, hessian22_sum_blocks
from ..errors import ConvergenceError, FactorizationError, ParameterError
from ..executors.executor import Executor, LocalExecutor
from ..geodesics.path_energy import (
    PathObjective,
    euler_lagrange_residual,
    path_energy,
    tridiagonal_layout,
)
from ..mesh.orientation import turned_faces
from ..solvers.gauge import align_to_references, gauge_dofs, stacked_gauge_dofs
from ..solvers.newton import (
    ACCEPT_RATIO,
    MAX_TRIALS,
    NewtonOptions,
    ReducedSystem,
    TrustRegion,
    absolute_product,
    factorize_shifted,
    length_scale_of,
    newton_minimize,
)
from .spider import Spider, mean_update, relax_arms, spider_residuals, spider_value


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


# --- what both spider Newtons share ---------------------------------------------------------------


@dataclass(frozen=True)
class _SpiderLayout:
    """Sizes of a spider's Newton system: n arms of K segments on M vertices; an arm's inner
    nodes are `size` unknowns, of which `last` is the node next to the mean."""

    K: int
    weights: np.ndarray
    n: int
    M: int
    size: int
    last: slice

    @classmethod
    def of(cls, spider: Spider, arms: np.ndarray, solver: str) -> _SpiderLayout:
        K = spider.K
        if K < 2:
            raise ParameterError(f"{solver} needs K >= 2 (K = 1 is an elastic average)")
        n, M = arms.shape[0], arms.shape[2]
        dim = 3 * M
        size = (K - 1) * dim
        weights = np.asarray(spider.weights, dtype=np.float64)
        return cls(K, weights, n, M, size, slice((K - 2) * dim, size))

    def lift(self, C, v: np.ndarray) -> np.ndarray:
        """C v placed at the last inner node of an arm's unknowns."""
        y = np.zeros(self.size)
        y[self.last] = C @ v
        return y


def _linearise(energy, arms, layout: _SpiderLayout, executor: Executor):
    """(arm Hessians A_i, couplings C_i, mean block H) at `arms` (the arms through `executor`)."""
    lin = executor.map(
        partial(_arm_linearisation_task, energy), list(zip(arms, layout.weights, strict=True))
    )
    H_mean = energy.pattern.to_csr(
        hessian22_sum_blocks(energy, arms[:, -2], arms[0, -1], layout.K * layout.weights)
    )
    return [H for H, _ in lin], [C for _, C in lin], H_mean


def _residual_round_off(arm_hessians, couplings, H_mean, arms, layout: _SpiderLayout):
    """(floor of each arm's residual (n,), floor of the mean's): `newton.gradient_round_off` of
    the coupled system, eps | |Hess| |x| | over an arm's inner nodes and over the mean, in the
    residuals' units (eqs. 23 and 25: the gradient over w_i K, and over K)."""
    eps = np.finfo(np.float64).eps
    m = arms[0, -1].ravel()
    mean_sum = absolute_product(H_mean, m)
    arm_floor = np.empty(layout.n)
    for i, (A, C) in enumerate(zip(arm_hessians, couplings, strict=True)):
        x = arms[i, 1:-1].ravel()
        arm_sum = absolute_product(A, x)
        arm_sum[layout.last] += absolute_product(C, m)  # only the last inner node couples
        scale = layout.weights[i] * layout.K  # 0 for an input of weight 0: no floor
        arm_floor[i] = eps * np.linalg.norm(arm_sum) / scale if scale else 0.0
        mean_sum += absolute_product(C.T, x[layout.last])
    return arm_floor, float(eps * np.linalg.norm(mean_sum) / layout.K)


def _schur_complement(H_mean, couplings, solve_arm, shift, fixed, layout: _SpiderLayout):
    """v -> (H + shift I - sum_i C_i^T A_i^{-1} C_i) v on the mean's free dofs, A_i^{-1} applied by
    `solve_arm(i, b)`."""

    def apply(v):
        out = H_mean @ v + shift * v
        for i, C in enumerate(couplings):
            out -= C.T @ solve_arm(i, layout.lift(C, v))[layout.last]
        out[fixed] = 0.0
        return out

    return apply


def _residual_norms(el, gm, n) -> tuple[float, float]:
    """(largest arm residual, mean residual) of the Euler-Lagrange residuals (eqs. 23, 25)."""
    return float(np.linalg.norm(el.reshape(n, -1), axis=1).max()), float(np.linalg.norm(gm))


def _drive_spider_newton(
    energy, spider, arms, layout, tol, max_iter, rep, step, callback, stage, *, record_start
):
    """The Newton loop both spider solvers run: residuals of every arm (eq. 23) and of the mean
    (eq. 25) into `rep`, the iterate into `spider.history` (from the start with `record_start`,
    else from the first step) and the `callback`, stop at tol or after max_iter steps;
    `step(arms, f, el, gm)` gives the next (arms, f), or None where it found no step (its
    message in `rep`). Returns the last arms."""
    f = spider_value(energy, arms, layout.weights)
    el, gm = spider_residuals(energy, arms, layout.weights)
    while True:
        rep.arm_residual, rep.mean_residual = _residual_norms(el, gm, layout.n)
        if rep.iterations or record_start:
            spider.arms = arms
            spider.history.append((layout.K, f, rep.arm_residual))
            if callback is not None:
                callback(f"{stage}Newton {rep.iterations}", spider)
        if rep.arm_residual <= tol and rep.mean_residual <= tol:
            rep.converged = True
            return arms
        if rep.iterations >= max_iter:
            rep.message = (
                f"no convergence in {max_iter} iterations (arm residual {rep.arm_residual:.3e}, "
                f"mean residual {rep.mean_residual:.3e})"
            )
            return arms
        taken = step(arms, f, el, gm)
        if taken is None:
            return arms
        arms, f = taken
        el, gm = spider_residuals(energy, arms, layout.weights)
        rep.iterations += 1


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


def _arm_linearisation_task(energy, item):
    """`_arm_linearisation` of item = (arm, weight): the executor task (module-level, picklable)."""
    return _arm_linearisation(energy, item[0], item[1])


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
        return self.system.solve(self.factor, b)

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
    #: where it converged at the residuals' round-off floor (above tol): the larger floor
    round_off_floor: float = 0.0


class _ShiftedBlocks:
    """Factors of every arm block A_i + lambda c_i I and of the mean block H + lambda c I at one
    trust-region shift lambda (c: a block's mean absolute diagonal), each on its fixed pattern."""

    def __init__(self, arm_fixed, mean_fixed, backend):
        self.arm_fixed, self.mean_fixed, self.backend = arm_fixed, mean_fixed, backend
        self.arm_systems, self.mean_system = None, None
        self.arm_factors, self.mean_factor, self.mean_shift = [], None, 0.0

    def factorize(self, arm_hessians, H_mean, shift: float) -> None:
        """Raises FactorizationError where a shifted block is not positive definite."""
        if self.arm_systems is None:
            self.arm_systems = [
                ReducedSystem(H, fixed, self.backend)
                for H, fixed in zip(arm_hessians, self.arm_fixed, strict=True)
            ]
            self.mean_system = ReducedSystem(H_mean, self.mean_fixed, self.backend)
        self.arm_factors = [
            system.solver.factorize(system.matrix(H, shift))
            for system, H in zip(self.arm_systems, arm_hessians, strict=True)
        ]
        self.mean_factor = self.mean_system.solver.factorize(self.mean_system.matrix(H_mean, shift))
        diagonal = H_mean.data[self.mean_system.diagonal]
        self.mean_shift = shift * (float(np.mean(np.abs(diagonal))) or 1.0)

    def solve_arm(self, i, b):
        return self.arm_systems[i].solve(self.arm_factors[i], b)

    def solve_mean(self, b):
        return self.mean_system.solve(self.mean_factor, b)


def _schur_step(blocks, H_mean, couplings, g_arm, g_mean, layout, rtol, rep):
    """The step of the shifted coupled system by the Schur complement of the mean block, PCG
    preconditioned by the shifted mean block. Returns (dx per arm, dm), or None where CG meets
    negative curvature (the shifted system is not positive definite)."""
    last = layout.last
    u = [blocks.solve_arm(i, g) for i, g in enumerate(g_arm)]  # A_i^{-1} g_i
    rhs = -g_mean + sum(C.T @ ui[last] for C, ui in zip(couplings, u, strict=True))
    rhs[blocks.mean_fixed] = 0.0
    apply = _schur_complement(
        H_mean, couplings, blocks.solve_arm, blocks.mean_shift, blocks.mean_fixed, layout
    )
    dm, its, negative = _pcg(apply, blocks.solve_mean, rhs, rtol, 200)
    rep.cg_iterations.append(its)
    if negative:
        return None
    dx = [
        -(ui + blocks.solve_arm(i, layout.lift(C, dm)))
        for i, (ui, C) in enumerate(zip(u, couplings, strict=True))
    ]
    return dx, dm


def _model_curvature(arm_hessians, H_mean, couplings, dx, dm, last) -> float:
    """d . H d of the unshifted coupled Hessian for the step d = (dx, dm)."""
    curvature = float(dm @ (H_mean @ dm))
    for A, C, d in zip(arm_hessians, couplings, dx, strict=True):
        curvature += float(d @ (A @ d)) + 2.0 * float(d[last] @ (C @ dm))
    return curvature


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
    coupled matrix, whose mean block fills in densely. Globalised by the trust region of
    `newton_minimize` (`TrustRegion`): every block is shifted by lambda c I (c its mean absolute
    diagonal); lambda rises where a shifted block is not positive definite or CG meets negative
    curvature, and a step is accepted when the functional falls by a share of the quadratic
    model's prediction. Gauge: 6 dofs of every inner node and of the mean are held
    (`gauge.py`); at the end every free shape is aligned rigidly onto its start. Stops when every
    arm's (eq. 23) and the mean's (eq. 25) residual is <= tol (default options.tol), or at most
    its round-off floor (`newton.gradient_round_off` of the coupled system) where that is larger.
    """
    t_start = time.perf_counter()
    tol = (options.tol if tol is None else float(tol)) / length_scale_of(spider.energy)
    max_iter = options.max_iter if max_iter is None else int(max_iter)
    executor = executor or LocalExecutor()
    rep = SchurNewtonReport()
    arms = np.array(spider.arms, dtype=np.float64)
    layout = _SpiderLayout.of(spider, arms, "schur_newton")
    K, weights, M = layout.K, layout.weights, layout.M
    inner_ref, mean_ref = arms[:, 1:-1].copy(), arms[0, -1].copy()
    blocks = _ShiftedBlocks(
        [stacked_gauge_dofs(a) for a in inner_ref], gauge_dofs(mean_ref), options.backend
    )
    region = TrustRegion()

    def step(arms, f, el, gm):
        """One trust-region step of the coupled system, by the Schur complement."""
        # gradient of the functional in the free dofs
        g_arm = [w * K * e.ravel() for w, e in zip(weights, el, strict=True)]
        for g, fixed in zip(g_arm, blocks.arm_fixed, strict=True):
            g[fixed] = 0.0
        g_mean = K * gm.ravel()
        g_mean[blocks.mean_fixed] = 0.0
        gnorm = float(np.sqrt(sum(g @ g for g in g_arm) + g_mean @ g_mean))
        residual_norm = float(np.sqrt(np.sum(el**2) + np.sum(gm**2)))

        t0 = time.perf_counter()
        arm_hessians, couplings, H_mean = _linearise(energy, arms, layout, executor)
        rep.seconds_linearisation += time.perf_counter() - t0
        arm_floor, mean_floor = _residual_round_off(arm_hessians, couplings, H_mean, arms, layout)
        arm_norms = np.linalg.norm(el.reshape(layout.n, -1), axis=1)
        if np.all(arm_norms <= np.maximum(tol, arm_floor)) and np.linalg.norm(gm) <= max(
            tol, mean_floor
        ):
            rep.converged = True
            rep.round_off_floor = max(float(arm_floor.max()), mean_floor)
            rep.message = (
                f"converged at the residuals' round-off floor (arm residual "
                f"{rep.arm_residual:.3e}, mean residual {rep.mean_residual:.3e}; floors "
                f"{arm_floor.max():.3e}, {mean_floor:.3e}), above the tolerance {tol:.1e}"
            )
            return None
        # forcing term of the inexact Newton step
        rtol = min(1e-2, max(1e-10, gnorm))
        accepted = False
        for _ in range(MAX_TRIALS):
            shift, step = region.trial_shift(), None
            for _ in range(MAX_TRIALS):
                _, shift = factorize_shifted(
                    partial(blocks.factorize, arm_hessians, H_mean), shift, region, rep
                )
                t0 = time.perf_counter()
                step = _schur_step(blocks, H_mean, couplings, g_arm, g_mean, layout, rtol, rep)
                rep.seconds_cg += time.perf_counter() - t0
                slope = (
                    None
                    if step is None
                    else float(sum(g @ d for g, d in zip(g_arm, step[0], strict=True)))
                    + float(g_mean @ step[1])
                )
                if slope is not None and np.isfinite(slope) and slope < 0:
                    break
                step = None
                shift = region.raised(shift)
                rep.regularisations += 1
            if step is None:
                raise ConvergenceError(
                    "Fréchet mean: no descent direction found even with strong regularisation"
                )
            dx, dm = step
            t0 = time.perf_counter()
            predicted = -(
                slope + 0.5 * _model_curvature(arm_hessians, H_mean, couplings, dx, dm, layout.last)
            )
            trial = arms.copy()
            trial[:, 1:-1] += np.stack(dx).reshape(inner_ref.shape)
            trial[:, -1] += dm.reshape(mean_ref.shape)
            f_new = spider_value(energy, trial, weights)
            finite = bool(np.isfinite(f_new))
            ratio = (f - f_new) / predicted if finite and predicted > 0 else -np.inf
            if finite and ratio < ACCEPT_RATIO and abs(f_new - f) <= 1e-12 * max(abs(f), 1e-300):
                # at round-off in the functional: judge the step by the residuals
                el_new, gm_new = spider_residuals(energy, trial, weights)
                if np.sqrt(np.sum(el_new**2) + np.sum(gm_new**2)) < 0.5 * residual_norm:
                    ratio = 1.0
            faces = energy.topology.faces  # inner nodes per arm, the shared mean once
            if turned_faces(arms[:, 1:-1], trial[:, 1:-1], faces) or turned_faces(
                arms[0, -1], trial[0, -1], faces
            ):
                ratio = -np.inf  # the step turns a triangle over (`orientation.py`)
            rep.seconds_line_search += time.perf_counter() - t0
            rep.regularisations += int(ratio < 0.25)
            if region.update(ratio, shift):
                accepted = True
                break
        if not accepted:
            rep.message = (
                f"trust region collapsed at iteration {rep.iterations} (arm residual "
                f"{rep.arm_residual:.3e}, mean residual {rep.mean_residual:.3e}): no step of "
                f"{MAX_TRIALS} tried decreased the functional"
            )
            return None
        return trial, f_new

    arms = _drive_spider_newton(
        energy, spider, arms, layout, tol, max_iter, rep, step, callback, stage, record_start=False
    )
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
    tol = (options.tol if tol is None else float(tol)) / length_scale_of(spider.energy)
    max_iter = options.max_iter if max_iter is None else int(max_iter)
    executor = executor or LocalExecutor()
    rep = MeanNewtonReport()
    arms = np.array(spider.arms, dtype=np.float64)
    layout = _SpiderLayout.of(spider, arms, "mean_newton")
    K, weights, M = layout.K, layout.weights, layout.M
    arm_options = dataclasses.replace(options, tol=tol)
    mean_ref = arms[0, -1].copy()
    if not relaxed:
        t0 = time.perf_counter()
        result = relax_arms(energy, arms, mean_ref, arm_options, executor, required=True)
        arms, its = result
        rep.arm_iterations.append(its)
        rep.seconds_relaxation += time.perf_counter() - t0
    arm_blocks = [_Regularised(stacked_gauge_dofs(a[1:-1]), options.backend) for a in arms]
    mean_block = _Regularised(gauge_dofs(mean_ref), options.backend)

    def step(arms, f, el, gm):
        """One Newton step on the reduced functional, the arms relaxed; an alternating round
        where no step decreases it."""
        g = K * gm.ravel()
        g[mean_block.fixed] = 0.0

        t0 = time.perf_counter()
        arm_hessians, couplings, H_mean = _linearise(energy, arms, layout, executor)
        for blk, H in zip(arm_blocks, arm_hessians, strict=True):
            blk.factorize(H)
        mean_block.factorize(H_mean)
        rep.seconds_linearisation += time.perf_counter() - t0

        t0 = time.perf_counter()
        rtol = min(1e-2, max(1e-10, float(np.linalg.norm(g))))
        dm = None
        for _ in range(8):
            apply = _schur_complement(
                H_mean,
                couplings,
                lambda i, b: arm_blocks[i].solve(b),
                mean_block.scale(),
                mean_block.fixed,
                layout,
            )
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
            else [
                -blk.solve(layout.lift(C, dm)) for blk, C in zip(arm_blocks, couplings, strict=True)
            ]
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
                if turned_faces(arms[0, -1], trial[0, -1], energy.topology.faces):
                    step *= 0.5  # the mean step turns a triangle over (`orientation.py`)
                    continue
                t0 = time.perf_counter()
                result = relax_arms(
                    energy, trial, trial[0, -1], arm_options, executor, fallback=arms
                )
                rep.seconds_relaxation += time.perf_counter() - t0
                if result is not None:
                    f_new = spider_value(energy, result[0], weights)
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
            mean = mean_update(energy, arms, weights, arm_options)
            result = relax_arms(energy, arms, mean, arm_options, executor, required=True)
            rep.seconds_relaxation += time.perf_counter() - t0
            arms = result[0]
            rep.arm_iterations.append(result[1])
            rep.steps.append(0.0)
            f = spider_value(energy, arms, weights)
        for blk in arm_blocks:
            blk.relax()
        mean_block.relax()
        return arms, f

    arms = _drive_spider_newton(
        energy, spider, arms, layout, tol, max_iter, rep, step, callback, stage, record_start=True
    )
    rep.regularisations += sum(b.regularisations for b in arm_blocks) + mean_block.regularisations
    spider.arms = arms
    rep.seconds = time.perf_counter() - t_start
    return spider, rep
