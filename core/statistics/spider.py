r"""The spider of the discrete Fréchet mean and its elementary operations.

n arms (n, K+1, M, 3), arm i a discrete K-geodesic from input i (node 0) to the mean (node K):
the functional sum_i w_i E[arm_i] and its Euler-Lagrange residuals (eq. 23 per arm, eq. 25 for
the mean), relaxing the arms with the mean fixed (independent tasks: plain functions of arrays,
run through an `Executor`), updating the mean with the arms fixed, refining K -> 2K.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import numpy as np

from ..energy.deformation_energy import DeformationEnergy, grad2_sum
from ..errors import ConvergenceError
from ..geodesics.elastic_average import (
    ElasticAverageObjective,
    minimize_single_shape,
    weighted_midpoint,
)
from ..geodesics.geodesic import geodesic
from ..geodesics.path_energy import euler_lagrange_residual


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
        return spider_value(self.energy, self.arms, self.weights)

    @property
    def mean_residual(self) -> float:
        """|sum_i w_i W_,2[s^i_{K-1}, mean]| (eq. 25)."""
        return float(
            np.linalg.norm(grad2_sum(self.energy, self.arms[:, -2], self.mean, self.weights))
        )

    @property
    def arm_residuals(self) -> np.ndarray:
        """Euler-Lagrange residual norm (eq. 23) of every arm; zeros for K = 1."""
        if self.K < 2:
            return np.zeros(self.arms.shape[0])
        return np.array(
            [np.linalg.norm(euler_lagrange_residual(self.energy, a)) for a in self.arms]
        )


def spider_value(energy, arms, weights) -> float:
    """sum_i w_i E[arm_i], all n K pairs in one batched energy call."""
    n, K1 = arms.shape[:2]
    K = K1 - 1
    W = energy.energy_batch(
        arms[:, :-1].reshape((-1,) + arms.shape[2:]), arms[:, 1:].reshape((-1,) + arms.shape[2:])
    ).reshape(n, K)
    return float(K * np.sum(weights[:, None] * W))


def spider_residuals(energy, arms, weights):
    """Euler-Lagrange residuals of every arm (n, K-1, M, 3) (eq. 23) and of the mean (M, 3)
    (eq. 25, sum_i w_i W_,2[s^i_{K-1}, mean])."""
    arm = np.stack([euler_lagrange_residual(energy, a) for a in arms])
    return arm, grad2_sum(energy, arms[:, -2], arms[0, -1], weights)


def mean_update(energy, arms, weights, options) -> np.ndarray:
    """argmin_m sum_i w_i W[s^i_{K-1}, m] from the current mean (eq. 25)."""
    objective = ElasticAverageObjective(
        energy, undeformed=list(zip(weights, arms[:, -2], strict=True))
    )
    return minimize_single_shape(energy, objective, arms[0, -1], options)[0]


def refine_arm(energy, arm, options) -> np.ndarray:
    """Arm with K nodes -> 2K: old nodes kept at even indices, midpoints in between; a midpoint
    that does not converge raises ConvergenceError naming it."""
    K = arm.shape[0] - 1
    out = np.empty((2 * K + 1,) + arm.shape[1:])
    out[0::2] = arm
    for k in range(K):
        try:
            out[2 * k + 1] = weighted_midpoint(energy, arm[k], arm[k + 1], 0.5, options)
        except ConvergenceError as exc:
            raise ConvergenceError(
                f"midpoint {k + 1} of {K} on the way to K = {2 * K}: {exc}", exc.report
            ) from exc
    return out


def refine_arm_task(energy, options, item) -> np.ndarray:
    """`refine_arm` of item = (i, arm): the executor task of the cascade in K, whose error names
    arm i (from input shape i), so that a build says which input it could not join to the mean."""
    i, arm = item
    try:
        return refine_arm(energy, arm, options)
    except ConvergenceError as exc:
        raise ConvergenceError(f"arm {i} (from input shape {i}), {exc}", exc.report) from exc


def relax_arm(energy, arm, mean, options, fallback=None):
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


def relax_arm_task(energy, mean, options, item):
    """`relax_arm` of item = (arm, fallback): the executor task of `relax_arms`. Module-level and
    picklable; energy, mean and options are the round's shared part, the item the per-task one."""
    arm, fallback = item
    return relax_arm(energy, arm, mean, options, fallback)


def relax_arms(energy, arms, mean, options, executor, fallback=None, *, required=False):
    """All arms relaxed towards `mean` through the executor: (arms, iterations), or None when an
    arm does not relax; `required`: raise ConvergenceError naming the arms that failed, what was
    tried and why, instead of returning None."""
    fallback = [None] * len(arms) if fallback is None else list(fallback)
    results = executor.map(
        partial(relax_arm_task, energy, mean, options),
        list(zip(arms, fallback, strict=True)),
    )
    failed = [i for i, (nodes, _) in enumerate(results) if nodes is None]
    if failed and required:
        i = failed[0]
        raise ConvergenceError(
            f"Fréchet mean: arm {i} (from input shape {i}; {len(failed)} of {len(arms)} arms "
            f"failed) does not relax towards the mean at K = {arms.shape[1] - 1} from its current "
            f"nodes{', the fallback' if fallback[i] is not None else ''} or the rotation start: "
            f"{results[i][1]}"
        )
    if failed:
        return None
    out = np.stack([nodes for nodes, _ in results])
    out[:, -1] = mean
    return out, [its for _, its in results]
