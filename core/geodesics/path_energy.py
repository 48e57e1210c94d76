r"""Discrete path energy E[s_0, ..., s_K] = K sum_k W[s_{k-1}, s_k] (paper eq. 7), and its derivatives
in the inner shapes, as a Newton `Objective` with the end shapes fixed.

The Hessian is block tridiagonal in the free shapes: diagonal K (W_,22[s_{k-1}, s_k] +
W_,11[s_k, s_{k+1}]), off-diagonal K W_,12[s_k, s_{k+1}] and its transpose. It is assembled as one
BSR matrix by a gather from the per-pair Hessian blocks, with a pattern built once per (topology, K).
"""

from __future__ import annotations

import weakref

import numpy as np
import scipy.sparse as sp

from ..energy.deformation_energy import DeformationEnergy
from ..energy.sparsity import BlockPattern
from ..mesh.orientation import keeps_orientation


def path_energy(energy: DeformationEnergy, nodes: np.ndarray) -> float:
    """E = K sum_{k=1}^K W[s_{k-1}, s_k] for nodes (K+1, M, 3)."""
    nodes = np.asarray(nodes, dtype=np.float64)
    K = nodes.shape[0] - 1
    return float(K * np.sum(energy.energy_batch(nodes[:-1], nodes[1:])))


def euler_lagrange_residual(energy: DeformationEnergy, nodes: np.ndarray) -> np.ndarray:
    """W_,2[s_{k-1}, s_k] + W_,1[s_k, s_{k+1}] for every inner node k (paper eq. 23): (K-1, M, 3)."""
    nodes = np.asarray(nodes, dtype=np.float64)
    K = nodes.shape[0] - 1
    return np.stack(
        [
            energy.grad2(nodes[k - 1], nodes[k]) + energy.grad1(nodes[k], nodes[k + 1])
            for k in range(1, K)
        ]
    )


class TridiagonalLayout:
    """BSR pattern of a block-tridiagonal matrix with `n_free` x `n_free` shape blocks on one pattern."""

    def __init__(self, pattern: BlockPattern, n_free: int):
        M, P = pattern.n_rows, pattern.n_blocks
        rows, cols = [], []
        sources = []  # index into the stack [diag_0..diag_{n-1}, upper_0..upper_{n-2}, lower_0..]
        n = n_free
        for i in range(n):
            parts = []
            if i > 0:
                parts.append((i - 1, 2 * n - 1 + (i - 1)))  # lower (i, i-1) = upper_{i-1}^T
            parts.append((i, i))
            if i < n - 1:
                parts.append((i + 1, n + i))
            for j, slot in parts:
                rows.append(i * M + pattern.rows)
                cols.append(j * M + pattern.cols)
                sources.append(slot * P + np.arange(P))
        rows, cols, sources = map(np.concatenate, (rows, cols, sources))
        perm = np.lexsort((cols, rows))
        self.pattern = BlockPattern(n * M, n * M, rows[perm], cols[perm])
        self.gather = sources[perm]
        self.n_free = n
        self._transpose = pattern.transpose_permutation

    def assemble(self, diag, upper) -> sp.bsr_matrix:
        """BSR matrix from diagonal blocks (n, P, 3, 3) and upper blocks (n-1, P, 3, 3)."""
        diag = np.asarray(diag)
        P = diag.shape[1]
        upper = np.asarray(upper).reshape(-1, P, 3, 3)
        stack = [diag.reshape(-1, 3, 3)]
        if self.n_free > 1:
            lower = np.swapaxes(upper[:, self._transpose], 2, 3)
            stack += [upper.reshape(-1, 3, 3), lower.reshape(-1, 3, 3)]
        data = np.concatenate(stack)[self.gather]
        return self.pattern.to_bsr(data)


_layouts: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def tridiagonal_layout(pattern: BlockPattern, n_free: int) -> TridiagonalLayout:
    """Layout per (shape pattern, number of free shapes), built once and kept with the pattern."""
    per_pattern = _layouts.setdefault(pattern, {})
    if n_free not in per_pattern:
        per_pattern[n_free] = TridiagonalLayout(pattern, n_free)
    return per_pattern[n_free]


class PathObjective:
    """E[s_0, x_1, ..., x_{K-1}, s_K] as a function of the flat vector of inner shapes."""

    def __init__(self, energy: DeformationEnergy, start: np.ndarray, end: np.ndarray, K: int):
        self.energy, self.K = energy, int(K)
        self.start = np.asarray(start, dtype=np.float64)
        self.end = np.asarray(end, dtype=np.float64)
        self.shape = (self.K - 1,) + self.start.shape

    def nodes(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate([self.start[None], x.reshape(self.shape), self.end[None]])

    def value(self, x: np.ndarray) -> float:
        return path_energy(self.energy, self.nodes(x))

    def gradient(self, x: np.ndarray) -> np.ndarray:
        return self.K * euler_lagrange_residual(self.energy, self.nodes(x)).ravel()

    def admissible(self, x: np.ndarray, x_new: np.ndarray) -> bool:
        """Whether the step x -> x_new turns no face of an inner shape over (`orientation`)."""
        return keeps_orientation(x, x_new, self.shape, self.energy.topology.faces)

    def hessian(self, x: np.ndarray) -> sp.spmatrix:
        nodes, K = self.nodes(x), self.K
        diag, upper = [], []
        h22_prev = self.energy.hessian_blocks(nodes[0], nodes[1], ("22",))[0]
        for k in range(1, K):
            last = k == K - 1
            which = ("11",) if last else ("11", "12", "22")
            blocks = self.energy.hessian_blocks(nodes[k], nodes[k + 1], which)
            diag.append(K * (h22_prev + blocks[0]))
            if not last:
                upper.append(K * blocks[1])
                h22_prev = blocks[2]
        layout = tridiagonal_layout(self.energy.pattern, K - 1)
        return layout.assemble(np.stack(diag), np.stack(upper) if upper else np.zeros((0,)))
