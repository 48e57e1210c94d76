r"""What the local projection minimises between s_loc and a point q of the polyhedron.

energy (the paper's, eq. 18):  W[s_loc, q], gradient W_,2[s_loc, q], Hessian W_,22[s_loc, q].
vertex (an option):            V(q) = 1/2 sum_i m_i |q_i - (R s_i + b)|^2, s = s_loc, with (R, b)
                               the rigid motion of s that minimises it and m the mean's lumped
                               vertex masses (fixed, so that V is smooth in q).
V is the vertex distance a model is often scored by. W prices a limb's swing about its base at
the hinges there, while the swing moves every vertex of the limb, so the W-closest point can be far
in vertex terms. By the envelope theorem grad V = m (q - R s - b). Its Gauss-Newton Hessian is
M - M F (F^T M F)^{-1} F^T M, with M = diag(m) and F the rigid fields at q: the alignment removes
the rigid part of any change of q. With plain M, Gauss-Newton mostly stalls at its iteration cap,
because the tangents of q carry rigid components.
"""

from __future__ import annotations

import numpy as np

from ..mesh.rigid import rigid_alignment
from ..mesh.topology import lumped_masses
from ..solvers.gauge import rigid_fields

#: the measures `ProjectionOptions.metric` can name
METRICS = ("energy", "vertex")


class EnergyCloseness:
    """W[s_loc, q] with its gradient and Hessian in q."""

    def __init__(self, energy, s_loc: np.ndarray):
        self.energy, self.s_loc = energy, s_loc

    def value(self, q: np.ndarray) -> float:
        return float(self.energy.energy(self.s_loc, q))

    def derivatives(self, q: np.ndarray):
        """(W_,2[s_loc, q] flat (3m,), W_,22[s_loc, q] as CSR)."""
        e = self.energy
        hessian = e.pattern.to_csr(e.hessian_blocks(self.s_loc, q, ("22",))[0])
        return e.grad2(self.s_loc, q).ravel(), hessian


class RigidFreeMass:
    """The operator X -> M X - M F (F^T M F)^{-1} F^T M X (3m x 3m, applied, never formed)."""

    def __init__(self, m3: np.ndarray, fields: np.ndarray):
        self._m3, self._MF = m3, m3[:, None] * fields
        self._G = np.linalg.inv(fields.T @ self._MF)

    def __matmul__(self, X: np.ndarray) -> np.ndarray:
        MX = self._m3[:, None] * X if X.ndim == 2 else self._m3 * X
        return MX - self._MF @ (self._G @ (self._MF.T @ X))


class VertexCloseness:
    """V(q) (module docstring) with its gradient and Gauss-Newton Hessian in q; `distance(q)` is
    the mass-weighted RMS vertex distance sqrt(2 V / sum m)."""

    def __init__(self, energy, s_loc: np.ndarray, mean: np.ndarray):
        self.s_loc = s_loc
        self.masses = lumped_masses(mean, energy.topology.faces)
        self._m3 = np.repeat(self.masses, 3)

    def _residual(self, q: np.ndarray) -> np.ndarray:
        R, b = rigid_alignment(self.s_loc, q, self.masses)
        return (q - (self.s_loc @ R.T + b)).ravel()

    def value(self, q: np.ndarray) -> float:
        d = self._residual(q)
        return 0.5 * float(d @ (self._m3 * d))

    def distance(self, q: np.ndarray) -> float:
        return float(np.sqrt(2.0 * self.value(q) / self.masses.sum()))

    def derivatives(self, q: np.ndarray):
        """(m (q - R s - b) flat (3m,), the `RigidFreeMass` operator at q)."""
        return self._m3 * self._residual(q), RigidFreeMass(self._m3, rigid_fields(q))


def closeness(metric: str, energy, s_loc: np.ndarray, mean: np.ndarray):
    """The measure `metric` names ('energy' or 'vertex') between s_loc and points q."""
    return (
        VertexCloseness(energy, s_loc, mean)
        if metric == "vertex"
        else EnergyCloseness(energy, s_loc)
    )
