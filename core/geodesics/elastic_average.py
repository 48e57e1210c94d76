r"""Weighted elastic averages: minimisers of sums of deformation energies to fixed shapes.

    q* = argmin_q  sum_i a_i W[s_i, q] + sum_j b_j W[q, t_j]

covers the fractional geodesic interpolation (paper eq. 24: a = 1 - tau on s_m, b = tau on s_{m+1}),
the elastic average of a set (eq. 13 with all weight on the first argument), and later the
polyhedron map q[alpha]. One free shape, solved by `newton_minimize` under the rigid gauge.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..energy.deformation_energy import (
    DeformationEnergy,
    energy_sum,
    grad2_sum,
    hessian22_sum_blocks,
)
from ..errors import ParameterError, SolverError
from ..mesh.orientation import keeps_orientation
from ..mesh.rigid import align_rigidly
from ..solvers.gauge import align_to_references, gauge_dofs
from ..solvers.newton import NewtonOptions, NewtonReport, newton_minimize
from .initial_paths import rotation_blend


class ElasticAverageObjective:
    """sum_i a_i W[s_i, q] + sum_j b_j W[q, t_j] as a function of flat q.

    signed: allow negative weights (their sum still positive), as in the variational reflection;
    the objective may then be non-convex, and Newton finds a local minimiser."""

    def __init__(self, energy: DeformationEnergy, undeformed=(), deformed=(), signed=False):
        self.energy = energy
        self.undeformed = [(float(a), np.asarray(s, dtype=np.float64)) for a, s in undeformed]
        self.deformed = [(float(b), np.asarray(t, dtype=np.float64)) for b, t in deformed]
        weights = [a for a, _ in self.undeformed] + [b for b, _ in self.deformed]
        negative = bool(weights) and min(weights) < 0 and not signed
        if not weights or negative or not np.all(np.isfinite(weights)) or sum(weights) <= 0:
            sign = "" if signed else ", >= 0"
            raise ParameterError(
                f"weights must be finite{sign} and sum to a positive number, got {weights}"
            )
        self.shape = (self.undeformed or self.deformed)[0][1].shape
        self._S = np.stack([s for _, s in self.undeformed]) if self.undeformed else None
        self._a = np.array([a for a, _ in self.undeformed])

    def value(self, x: np.ndarray) -> float:
        q = x.reshape(self.shape)
        first = energy_sum(self.energy, self._S, q, self._a) if self.undeformed else 0.0
        return float(first + sum(b * self.energy.energy(q, t) for b, t in self.deformed if b))

    def gradient(self, x: np.ndarray) -> np.ndarray:
        q = x.reshape(self.shape)
        g = np.zeros(self.shape)
        if self.undeformed:
            g += grad2_sum(self.energy, self._S, q, self._a)
        for b, t in self.deformed:
            if b:
                g += b * self.energy.grad1(q, t)
        return g.ravel()

    def admissible(self, x: np.ndarray, x_new: np.ndarray) -> bool:
        """Whether the step x -> x_new turns no face of q over (`orientation`)."""
        return keeps_orientation(x, x_new, self.shape, self.energy.topology.faces)

    def hessian(self, x: np.ndarray) -> sp.spmatrix:
        q = x.reshape(self.shape)
        data = np.zeros((self.energy.pattern.n_blocks, 3, 3))
        if self.undeformed:
            data += hessian22_sum_blocks(self.energy, self._S, q, self._a)
        for b, t in self.deformed:
            if b:
                data += b * self.energy.hessian_blocks(q, t, ("11",))[0]
        return self.energy.pattern.to_bsr(data)


def minimize_single_shape(
    energy: DeformationEnergy,
    objective,
    x0: np.ndarray,
    options: NewtonOptions = NewtonOptions(),
    callback=None,
) -> tuple[np.ndarray, NewtonReport]:
    """Newton on one free shape; the result is rigidly aligned to the start x0 (`gauge.py`)."""
    x0 = np.asarray(x0, dtype=np.float64)
    x, report = newton_minimize(objective, x0.ravel(), gauge_dofs(x0), options, callback)
    return align_to_references(x.reshape((1,) + x0.shape), x0[None], energy.topology.faces)[
        0
    ], report


def weighted_midpoint(
    energy: DeformationEnergy,
    a,
    b,
    tau: float,
    options: NewtonOptions = NewtonOptions(),
    x0: np.ndarray | None = None,
) -> np.ndarray:
    """argmin_q (1 - tau) W[a, q] + tau W[q, b] (paper eq. 24), 0 < tau < 1, started at x0 (a
    warm start; the result is placed onto it), else at the rotation-aware blend of a and b
    (`initial_paths.rotation_blend`; far better than the vertex blend between distant poses,
    whose limbs it shrinks), else at the vertex blend."""
    objective = ElasticAverageObjective(energy, undeformed=[(1 - tau, a)], deformed=[(tau, b)])
    faces = energy.topology.faces
    if x0 is not None:
        try:
            return minimize_single_shape(energy, objective, x0, options)[0]
        except SolverError:
            pass  # a poor warm start: fall back to the cold ones
    try:
        start = rotation_blend(a, b, [tau], faces)[0]
        if not np.isfinite(objective.value(start.ravel())):
            raise SolverError("degenerate rotation-aware blend")
        return minimize_single_shape(energy, objective, start, options)[0]
    except SolverError:
        start = (1 - tau) * a + tau * align_rigidly(b, a, faces)
        return minimize_single_shape(energy, objective, start, options)[0]


def elastic_average(
    energy: DeformationEnergy,
    shapes: np.ndarray,
    weights=None,
    x0: np.ndarray | None = None,
    options: NewtonOptions = NewtonOptions(),
) -> tuple[np.ndarray, NewtonReport]:
    """argmin_q sum_i w_i W[s_i, q] (weights default 1/n; start: the first shape, or x0)."""
    shapes = np.asarray(shapes, dtype=np.float64)
    n = shapes.shape[0]
    weights = np.full(n, 1.0 / n) if weights is None else np.asarray(weights, dtype=np.float64)
    objective = ElasticAverageObjective(energy, undeformed=list(zip(weights, shapes, strict=True)))
    start = shapes[int(np.argmax(weights))] if x0 is None else x0
    return minimize_single_shape(energy, objective, start, options)
