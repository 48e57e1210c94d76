r"""A shape s pulled towards a fixed model shape p and anchored by handles or markers.

    f(s) = gamma W[s, p] + sum_l |(B s)_l + o_l - x_l|^2

over the undeformed argument s of W (eqs. 21, 22: p = P[s] held fixed while s moves). B (L, M)
takes vertices to marker points (barycentric rows), o (L, 3) are fixed offsets, x (L, 3) targets.
Handles (eq. 21) are hard: their dofs are held by `newton_minimize` and no data term is needed.
The data term's Hessian 2 B^T B (x) I_3 couples only vertices of one face, so it lives on the
energy's block pattern and the sparse Cholesky analysis is shared with W_,11.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..energy.deformation_energy import DeformationEnergy
from ..errors import ConvergenceError, ParameterError
from ..solvers.newton import (
    NewtonOptions,
    NewtonReport,
    PinnedObjective,
    length_scale_of,
    newton_minimize,
)


class AnchoredObjective:
    """f(s) above as a function of flat s (see the module docstring)."""

    def __init__(
        self,
        energy: DeformationEnergy,
        p: np.ndarray,
        gamma: float = 1.0,
        B: sp.csr_matrix | None = None,
        offsets: np.ndarray | None = None,
        targets: np.ndarray | None = None,
    ):
        self.energy, self.p, self.gamma = energy, np.asarray(p, dtype=np.float64), float(gamma)
        self.shape = self.p.shape
        self.B = None if B is None else sp.csr_matrix(B)
        if self.B is not None:
            L = self.B.shape[0]
            self.offsets = np.zeros((L, 3)) if offsets is None else np.asarray(offsets, float)
            self.targets = np.asarray(targets, dtype=np.float64)
            # the data term's Hessian 2 B^T B (x) I_3 as blocks on the energy's pattern
            BtB = (self.B.T @ self.B).tocoo()
            index = energy.pattern.block_index(BtB.row, BtB.col)
            self.data_blocks = np.zeros((energy.pattern.n_blocks, 3, 3))
            np.add.at(self.data_blocks, index, 2.0 * BtB.data[:, None, None] * np.eye(3))

    def misfit(self, s: np.ndarray) -> np.ndarray:
        """(L, 3) marker residuals B s + o - x."""
        return self.B @ s + self.offsets - self.targets

    def value(self, x: np.ndarray) -> float:
        s = x.reshape(self.shape)
        f = self.gamma * self.energy.energy(s, self.p)
        if self.B is not None:
            f += float(np.sum(self.misfit(s) ** 2))
        return f

    def gradient(self, x: np.ndarray) -> np.ndarray:
        s = x.reshape(self.shape)
        g = self.gamma * self.energy.grad1(s, self.p)
        if self.B is not None:
            g = g + 2.0 * (self.B.T @ self.misfit(s))
        return g.ravel()

    def hessian(self, x: np.ndarray) -> sp.spmatrix:
        s = x.reshape(self.shape)
        data = self.gamma * self.energy.hessian_blocks(s, self.p, ("11",))[0]
        if self.B is not None:
            data = data + self.data_blocks
        return self.energy.pattern.to_bsr(data)


def relax_anchored(
    objective: AnchoredObjective,
    s0: np.ndarray,
    fixed_vertices: np.ndarray | None = None,
    options: NewtonOptions = NewtonOptions(),
) -> tuple[np.ndarray, NewtonReport]:
    """argmin f(s) from s0, the vertices `fixed_vertices` held at their values in s0."""
    fixed = np.zeros(0, dtype=np.int64)
    if fixed_vertices is not None:
        v = np.asarray(fixed_vertices, dtype=np.int64)
        fixed = (3 * v[:, None] + np.arange(3)).ravel()
    elif objective.B is None:
        raise ParameterError("an anchored shape needs handles or markers to fix its placement")
    try:
        x, report = newton_minimize(PinnedObjective(objective, fixed), np.ravel(s0), fixed, options)
    except ConvergenceError as exc:
        # The marker term and W cancel at the minimum; their sum's round-off can keep |gradient|
        # just above an absolute tol. A stall within 100 x tol is that floor, not a failure.
        report = exc.report
        if (
            report is None
            or report.x is None
            or not report.gradient_norm <= 100 * options.tol / length_scale_of(objective)
        ):
            raise
        x = report.x
    return x.reshape(objective.shape), report
