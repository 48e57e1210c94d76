r"""The rescaling of a projection (paper eq. 20): I(mean, q, t), t = 1 / rho >= 1, by geodesic
shooting from the mean in equal steps, each checked, refined on failure."""

from __future__ import annotations

import math

import numpy as np

from ..errors import ParameterError, SolverError
from ..geodesics.elastic_average import weighted_midpoint
from ..geodesics.shooting import shoot_forward, shoot_fraction
from ..mesh.rigid import align_rigidly
from .projection_options import ProjectionOptions

#: refinements of the rescaling's steps tried in turn (`rescale_path`): the default, and the
#: walk's, which gives up sooner (a scale that fails at twice the steps is left for a smaller one)
RESCALE_REFINEMENTS = (1, 2, 4)


def rescale_path(
    energy,
    mean: np.ndarray,
    q: np.ndarray,
    t: float,
    step_length: float,
    options: ProjectionOptions = ProjectionOptions(),
    warm: list[np.ndarray] | None = None,
    refinements: tuple[int, ...] = RESCALE_REFINEMENTS,
) -> list[np.ndarray]:
    """The nodes [mean, y_1, ..., y_N] of I(mean, q, t), t >= 1, by geodesic shooting from the
    mean in N equal steps of length at most `step_length` (in sqrt(W) units),
    N = ceil(t dist(mean, q) / step_length): y_1 = I(mean, q, h), h = t / N (an eq. 24 point if
    h < 1, a fractional shooting step from q if h > 1), then N - 1 shooting steps from
    (mean, y_1). If one folds a triangle or fails to converge, N is multiplied by the next of
    `refinements` (the steps halved, then quartered, by default). y_N is rigidly placed onto the
    mean (the model frame). `warm`: the nodes for a nearby q and the same t; with the same N each
    node's Newton solve starts from its counterpart (a stream of projections moves little between
    calls), and a failure retries cold."""
    if t < 1.0:
        raise ParameterError(f"rescaling factor 1/rho must be >= 1, got {t}")
    faces = energy.topology.faces
    q = align_rigidly(q, mean, faces)  # the model frame: every result placed onto the mean
    if t - 1.0 < 1e-12:
        return [mean, q]
    length = t * math.sqrt(max(energy.energy(mean, q), 0.0))
    failure = None
    steps = max(1, math.ceil(length / step_length - 1e-6))
    tries = [(1, warm)] if warm is not None and len(warm) == steps + 1 else []
    for refine, start in tries + [(r, None) for r in refinements]:
        steps = max(1, math.ceil(length / step_length * refine - 1e-6))
        h = t / steps
        guess = [None] * (steps + 1) if start is None else start
        try:
            if abs(h - 1.0) < 1e-12:
                first = q
            elif h < 1.0:
                first = weighted_midpoint(energy, mean, q, h, options.newton, guess[1])
            else:
                first = shoot_fraction(energy, mean, q, h - 1.0, x0=guess[1])[0]
            nodes = [mean, first]
            for k in range(2, steps + 1):
                nodes.append(shoot_forward(energy, nodes[-2], nodes[-1], x0=guess[k])[0])
            nodes[-1] = align_rigidly(nodes[-1], mean, faces)
            return nodes
        except SolverError as exc:
            failure = exc
    raise SolverError(f"rescaling by 1/rho = {t:.4g} failed even in small steps: {failure}")


def rescale(
    energy,
    mean: np.ndarray,
    q: np.ndarray,
    t: float,
    step_length: float,
    options: ProjectionOptions = ProjectionOptions(),
) -> np.ndarray:
    """I(mean, q, t), t >= 1: the last node of `rescale_path`, in the model frame."""
    return rescale_path(energy, mean, q, t, step_length, options)[-1]
