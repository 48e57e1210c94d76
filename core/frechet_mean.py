r"""The discrete Fréchet mean over a spider of K-geodesics (paper eq. 10, section 8).

    mean = argmin_m  sum_i w_i E[s^i_0, ..., s^i_K],   s^i_0 = s^i (input),  s^i_K = m,

every arm oriented from its input to the mean (DESIGN.md), so the mean's Euler-Lagrange equation is
eq. 25, sum_i w_i W_,2[s^i_{K-1}, m] = 0, and the mean update is an elastic average with the mean as
the deformed argument. Solved by alternating relaxation (all n arms with the mean fixed, through the
`Executor`; then the mean) and cascadic refinement in K: 1, 2, 4, ..., new nodes initialised as the
elastic averages of their neighbours (eq. 24 at tau = 1/2). Stops when the Euler-Lagrange residuals
of every arm (eq. 23) and of the mean (eq. 25) are below the tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .deformation_energy import DeformationEnergy
from .elastic_average import ElasticAverageObjective, minimize_single_shape, weighted_midpoint
from .errors import ConvergenceError, ParameterError
from .executor import Executor, LocalExecutor
from .gauge import align_to_references, stacked_gauge_dofs
from .geodesic import _check_K, geodesic
from .newton import NewtonOptions, newton_minimize
from .path_energy import PathObjective, euler_lagrange_residual, path_energy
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
) -> Spider:
    """The discrete Fréchet mean of `shapes` (n, M, 3) with K-geodesic arms (see module docstring).

    options.tol bounds every arm's and the mean's Euler-Lagrange residual; `callback(stage, spider)`
    is called after every round. At every K up to `alternating_rounds` alternating rounds run (the
    scheme contracts only linearly, by about (K-1)/K per round); if the final K is not converged
    then, a coupled Newton solve on all arms and the mean finishes it (`coupled`; without it a
    ConvergenceError is raised).
    """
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
            arms = executor.map(lambda arm: _refine(energy, arm, options), list(spider.arms))
        else:  # K not a power of two: new arms of that length, from their default starts
            arms = executor.map(
                lambda a, level=level: geodesic(energy, a[0], a[-1], level, options=options).nodes,
                list(spider.arms),
            )
        spider.arms = np.stack(arms)
        final = level == K
        for round_ in range(alternating_rounds):
            mean = spider.mean

            def relax(arm, mean=mean, level=level):
                return geodesic(energy, arm[0], mean, level, init=arm[1:-1], options=options).nodes

            spider.arms = np.stack(executor.map(relax, list(spider.arms)))
            mean = _mean_update(energy, spider.arms, weights, options)
            spider.arms[:, -1] = mean
            spider.rounds += 1
            residual = float(spider.arm_residuals.max())
            spider.history.append((level, spider.functional, residual))
            if callback is not None:
                callback(f"K={level} round {round_ + 1}", spider)
            if residual <= options.tol and spider.mean_residual <= options.tol:
                break
        else:
            if final and coupled:
                spider = coupled_newton(energy, spider, options)
                if callback is not None:
                    callback(f"K={level} coupled Newton", spider)
            elif final:
                raise ConvergenceError(
                    f"Fréchet mean: {alternating_rounds} alternating rounds at K = {K} left an "
                    f"arm residual of {residual:.3e} (tolerance {options.tol:.1e})"
                )
    return spider
