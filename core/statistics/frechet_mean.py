r"""The discrete Fréchet mean over a spider of K-geodesics (paper eq. 10, section 8).

    mean = argmin_m  sum_i w_i E[s^i_0, ..., s^i_K],   s^i_0 = s^i (input),  s^i_K = m,

every arm oriented from its input to the mean (docs/design.md, "Rigid gauge"), so the mean's Euler-Lagrange equation is
eq. 25, sum_i w_i W_,2[s^i_{K-1}, m] = 0, and the mean update is an elastic average with the mean as
the deformed argument. Solved by alternating relaxation (all n arms with the mean fixed, through the
`Executor`; then the mean) and cascadic refinement in K: 1, 2, 4, ..., new nodes initialised as the
elastic averages of their neighbours (eq. 24 at tau = 1/2). Stops when the Euler-Lagrange residuals
of every arm (eq. 23) and of the mean (eq. 25) are below the tolerance.

At the final K a Newton solve on all arms and the mean finishes it (`spider_newton.py`): by
default `schur_newton` (the mean block solved by its Schur complement, so a step costs about one
arm factorisation per arm), with `mean_newton` as its fallback; method "direct" is
`coupled_newton` (the whole system factorised, several times slower a step).
"""

from __future__ import annotations

import dataclasses
from functools import partial

import numpy as np

from ..energy.deformation_energy import DeformationEnergy
from ..errors import ConvergenceError, ParameterError
from ..executors.executor import Executor, LocalExecutor
from ..geodesics.elastic_average import ElasticAverageObjective, minimize_single_shape
from ..geodesics.geodesic import _check_K, geodesic
from ..mesh.topology import check_vertices
from ..solvers.newton import NewtonOptions, length_scale_of
from .spider import Spider, mean_update, refine_arm_task, relax_arms
from .spider_newton import coupled_newton, mean_newton, schur_newton

__all__ = ["Spider", "coupled_newton", "frechet_mean", "mean_newton", "schur_newton"]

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


def _arm_of_length(energy, K, options, arm) -> np.ndarray:
    """The K-geodesic between the ends of `arm`, from its default start (an executor task)."""
    return geodesic(energy, arm[0], arm[-1], K, options=options).nodes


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
            arms = executor.map(
                partial(refine_arm_task, energy, loose), list(enumerate(spider.arms))
            )
        else:  # K not a power of two: new arms of that length, from their default starts
            arms = executor.map(partial(_arm_of_length, energy, level, options), list(spider.arms))
        spider.arms = np.stack(arms)
        final = level == K
        converged = False
        for round_ in range(rounds):
            mean = spider.mean
            result = relax_arms(energy, spider.arms, mean, loose, executor, required=True)
            spider.arms = result[0]
            mean = mean_update(energy, spider.arms, weights, options)
            spider.arms[:, -1] = mean
            spider.rounds += 1
            residual = float(spider.arm_residuals.max())
            spider.history.append((level, spider.functional, residual))
            if callback is not None:
                callback(f"K={level} round {round_ + 1}", spider)
            tol = options.tol / length_scale_of(energy)
            if residual <= tol and spider.mean_residual <= tol:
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
