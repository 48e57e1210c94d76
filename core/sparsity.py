"""Block sparsity patterns of Hessians: 3x3 blocks on vertex pairs, computed once per topology.

Every Hessian block of an energy on one topology (W_,11, W_,22, W_,12, W_,21) lives on the same block
pattern: the vertex pairs that share an element. Values are scattered straight into BSR data arrays,
so no sorting or duplicate summation happens per assembly.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True, eq=False)
class BlockPattern:
    """Block-sparse (BSR, 3x3 blocks) pattern on `n_rows` x `n_cols` vertices.

    rows, cols (P,) are the block coordinates in row-major sorted order; `indptr`/`indices` are the
    matching BSR index arrays.
    """

    n_rows: int
    n_cols: int
    rows: np.ndarray
    cols: np.ndarray

    @classmethod
    def from_pairs(cls, pairs: np.ndarray, n_rows: int, n_cols: int | None = None) -> BlockPattern:
        n_cols = n_rows if n_cols is None else n_cols
        keys = np.unique(pairs[:, 0].astype(np.int64) * n_cols + pairs[:, 1])
        return cls(n_rows, n_cols, keys // n_cols, keys % n_cols)

    @property
    def n_blocks(self) -> int:
        return int(self.rows.size)

    @cached_property
    def indptr(self) -> np.ndarray:
        return np.searchsorted(self.rows, np.arange(self.n_rows + 1)).astype(np.int64)

    def block_index(self, r: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Position of the blocks (r, c) in this pattern; every pair must be present."""
        keys = self.rows * self.n_cols + self.cols
        want = np.asarray(r, dtype=np.int64) * self.n_cols + np.asarray(c, dtype=np.int64)
        pos = np.searchsorted(keys, want)
        if np.any(pos >= keys.size) or np.any(keys[np.minimum(pos, keys.size - 1)] != want):
            raise KeyError("block outside the sparsity pattern")
        return pos

    @cached_property
    def transpose_permutation(self) -> np.ndarray:
        """perm with transpose(A).data[b] = A.data[perm[b]].T, for a symmetric pattern."""
        return self.block_index(self.cols, self.rows)

    def to_bsr(self, data: np.ndarray) -> sp.bsr_matrix:
        """BSR matrix (3 n_rows, 3 n_cols) from block values `data` (P, 3, 3)."""
        return sp.bsr_matrix(
            (np.asarray(data), self.cols, self.indptr),
            shape=(3 * self.n_rows, 3 * self.n_cols),
        )

    def to_csr(self, data: np.ndarray) -> sp.csr_matrix:
        return self.to_bsr(data).tocsr()

    def transpose_data(self, data: np.ndarray) -> np.ndarray:
        """Block values of the transposed matrix on the same (symmetric) pattern."""
        return np.swapaxes(np.asarray(data)[self.transpose_permutation], 1, 2)


def element_block_indices(pattern: BlockPattern, elements: np.ndarray) -> np.ndarray:
    """For elements (n, k) of vertex ids: (n, k, k) positions of their (p, q) vertex blocks."""
    k = elements.shape[1]
    r = np.repeat(elements, k, axis=1)
    c = np.tile(elements, (1, k))
    return pattern.block_index(r.ravel(), c.ravel()).reshape(elements.shape[0], k, k)
