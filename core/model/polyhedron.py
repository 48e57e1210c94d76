r"""The model's Riemannian polyhedron: weighted elastic averages of the mean and the variations.

With the 2J corners p_-J, ..., p_-1, p_1, ..., p_J (the principal variations and their
reflections at the mean, paper section 5) and weights alpha >= 0 with sum alpha <= 1,

    q[alpha] = argmin_q  alpha_0 W[mean, q] + sum_{j != 0} alpha_j W[p_j, q],
    alpha_0 = 1 - sum_{j != 0} alpha_j                                            (eq. 19)

(alpha_0 carries the mean). Every point of the polyhedron C^J has many weight vectors (p_j and
p_-j average to about the mean), so a projection searches the canonical ones only: coordinates
beta in R^J with |beta|_1 <= 1, alpha_j = max(beta_j, 0), alpha_-j = max(-beta_j, 0) -- at most one
of each pair of opposite corners is used, the rest is the mean's. q is then continuous in beta and,
because (p_-j, mean, p_j) is a discrete geodesic, differentiable to first order at beta_j = 0.

Derivatives by the adjoint method (eqs. 27-29): at q = q[alpha], with
G[alpha, q] = sum_k alpha_k W_,2[p_k, q] = 0 and H = dG/dq = sum_k alpha_k W_,22[p_k, q],
    dq/dbeta_j = -H^{-1} r_j,   r_j = dG/dbeta_j = +-(W_,2[p_+-j, q] - W_,2[mean, q]),
H being singular only along the rigid motions of q, which the gauge removes.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..energy.deformation_energy import DeformationEnergy, grad2_batch, hessian22_sum_blocks
from ..errors import FactorizationError, ParameterError, SolverError
from ..geodesics.elastic_average import ElasticAverageObjective, minimize_single_shape
from ..solvers.gauge import gauge_dofs
from ..solvers.newton import NewtonOptions, NewtonReport, ReducedSystem


def corner_order(J: int) -> np.ndarray:
    """The signed variation index of each entry of alpha: (-J, ..., -1, 1, ..., J)."""
    return np.r_[np.arange(-J, 0), np.arange(1, J + 1)]


def alpha_from_coordinates(beta: np.ndarray) -> np.ndarray:
    """Canonical weights alpha (2J,) (order `corner_order`) of coordinates beta (J,)."""
    beta = np.asarray(beta, dtype=np.float64)
    return np.r_[np.maximum(-beta, 0.0)[::-1], np.maximum(beta, 0.0)]


def coordinates_from_alpha(alpha: np.ndarray) -> np.ndarray:
    """beta_j = alpha_j - alpha_-j: the canonical coordinates of the point alpha names (exact for
    canonical alpha, about the same point otherwise)."""
    alpha = np.asarray(alpha, dtype=np.float64)
    J = alpha.size // 2
    return alpha[J:] - alpha[:J][::-1]


def check_alpha(alpha, J: int) -> np.ndarray:
    """alpha as a float array (2J,), finite, >= 0 and summing to at most 1 (the mean takes the
    rest); a clear error otherwise."""
    a = np.asarray(alpha, dtype=np.float64)
    if a.shape != (2 * J,):
        raise ParameterError(f"alpha must have 2J = {2 * J} entries, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ParameterError("alpha contains NaN or inf")
    if a.min() < -1e-9:
        raise ParameterError(f"alpha must be >= 0, got min {a.min():.3g}")
    if a.sum() > 1.0 + 1e-9:
        raise ParameterError(
            f"alpha must sum to at most 1 (the mean takes the rest), got {a.sum():.6g}"
        )
    return np.clip(a, 0.0, None)


@dataclass(frozen=True, eq=False)
class Polyhedron:
    """The corners of C^J on one mesh: `mean` (m, 3) and `corners` (2J, m, 3) in `corner_order`."""

    energy: DeformationEnergy
    mean: np.ndarray
    corners: np.ndarray

    @property
    def J(self) -> int:
        return self.corners.shape[0] // 2

    @property
    def shapes(self) -> np.ndarray:
        """(2J + 1, m, 3): the mean, then the corners (the order of `weights`)."""
        return np.concatenate([self.mean[None], self.corners])

    @cached_property
    def gradient_scale(self) -> float:
        """max_k |W_,2[p_k, mean]|: the size of the forces the corners exert on the mean."""
        return max(float(np.linalg.norm(self.energy.grad2(c, self.mean))) for c in self.corners)

    def weights(self, alpha: np.ndarray) -> np.ndarray:
        """(2J + 1,): alpha_0 = 1 - sum alpha, then alpha."""
        alpha = np.asarray(alpha, dtype=np.float64)
        return np.r_[max(1.0 - alpha.sum(), 0.0), alpha]

    def terms(self, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(shapes, weights) of the sum sum_k w_k W[shape_k, q] that q[alpha] minimises.

        For canonical alpha (at most one of alpha_j, alpha_-j positive for every j, as
        `alpha_from_coordinates` gives) the mean and one corner of each pair, J + 1 terms, a
        fixed number (one kernel compilation), half the kernel work of all 2J + 1; otherwise
        all of them (`shapes`, `weights`)."""
        w = self.weights(alpha)
        J = self.J
        minus, plus = w[J:0:-1], w[J + 1 :]  # weights of p_-j and p_j, j = 1..J
        if np.any((minus > 0) & (plus > 0)):
            return self.shapes, w
        pick = np.where(plus > 0, J + np.arange(J), J - 1 - np.arange(J))
        shapes = np.concatenate([self.mean[None], self.corners[pick]])
        return shapes, np.r_[w[0], np.maximum(minus, plus)]

    def point(
        self,
        alpha: np.ndarray,
        x0: np.ndarray | None = None,
        options: NewtonOptions = NewtonOptions(),
    ) -> tuple[np.ndarray, NewtonReport]:
        """q[alpha] (eq. 19) by Newton, started at x0 (a warm start) or at the mean.

        The stopping rule is options.tol on |gradient|, but no tighter than 1e-7 times
        `gradient_scale` (a fixed absolute bound stalls on large meshes)."""
        alpha = check_alpha(alpha, self.J)
        options = dataclasses.replace(options, tol=max(options.tol, 1e-7 * self.gradient_scale))
        shapes, w = self.terms(alpha)
        objective = ElasticAverageObjective(
            self.energy, undeformed=list(zip(w, shapes, strict=True))
        )
        start = self.mean if x0 is None else np.asarray(x0, dtype=np.float64)
        return minimize_single_shape(self.energy, objective, start, options)

    def tangents(self, beta: np.ndarray, q: np.ndarray) -> np.ndarray:
        """dq/dbeta (J, m, 3) at q = q[alpha(beta)], by the adjoint system (gauge: 6 dofs of q
        held). At beta_j = 0 the average of the one-sided derivatives."""
        beta = np.asarray(beta, dtype=np.float64)
        J, energy = self.J, self.energy
        shapes, w = self.terms(alpha_from_coordinates(beta))
        H = energy.pattern.to_csr(hessian22_sum_blocks(energy, shapes, q, w))
        fixed = gauge_dofs(q)
        system = ReducedSystem(H, fixed, None, shared=True)
        try:
            factor = system.solver.factorize(system.matrix(H, 0.0))
        except FactorizationError as exc:
            raise SolverError(
                "polyhedron derivative: sum_k alpha_k W_,22[p_k, q] is not positive definite "
                "(q is not a strict minimiser of its weighted energy)"
            ) from exc
        # W_,2[p, q] of the mean and the corners on the sides of beta that are used (both at 0):
        # J + 1 or all 2J + 1 in one batch, two sizes to compile
        plus, minus = J + np.arange(J), J - 1 - np.arange(J)
        sides = np.where(beta > 0, plus, minus) if np.all(beta != 0) else np.r_[minus, plus]
        g = grad2_batch(energy, np.concatenate([self.mean[None], self.corners[sides]]), q)
        grads = dict(zip(sides.tolist(), g[1:], strict=True))
        R = np.empty((J, q.size))
        for j in range(J):
            up = grads[plus[j]] - g[0] if beta[j] >= 0 else 0.0
            down = g[0] - grads[minus[j]] if beta[j] <= 0 else 0.0
            R[j] = (up if beta[j] > 0 else down if beta[j] < 0 else 0.5 * (up + down)).ravel()
        R[:, fixed] = 0.0
        T = -factor.solve(R.T).T
        T[:, fixed] = 0.0
        return T.reshape((J,) + q.shape)
