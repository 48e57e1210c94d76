"""Block sparsity patterns of Hessians: 3x3 blocks on vertex pairs, computed once per topology.

Every Hessian block of an energy on one topology (W_,11, W_,22, W_,12, W_,21) lives on the same block
pattern: the vertex pairs that share an element. Per-element values are summed into vertices and into
the pattern's blocks by sparse 0/1 matrices built once (`ElementScatter`), with no compiled code, so
a new topology costs no compilation.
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

    @cached_property
    def csr_structure(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(perm, indices, indptr) of the scalar CSR matrix: csr.data = data.ravel()[perm].

        Same matrix, entries and (sorted) order as `to_bsr(data).tocsr()`, explicit zeros kept.
        """
        per_row = np.diff(self.indptr)  # blocks in each block row
        p = np.arange(self.n_blocks)
        r = self.rows
        a = np.arange(3)[None, :, None]
        b = np.arange(3)[None, None, :]
        pos = (
            (9 * self.indptr[r])[:, None, None]
            + a * (3 * per_row[r])[:, None, None]
            + (3 * (p - self.indptr[r]))[:, None, None]
            + b
        )
        perm = np.empty(9 * self.n_blocks, dtype=np.int64)
        perm[pos.ravel()] = np.arange(9 * self.n_blocks)
        idx_dtype = np.int32 if 9 * self.n_blocks < 2**31 and 3 * self.n_cols < 2**31 else np.int64
        indices = (3 * self.cols[perm // 9] + perm % 3).astype(idx_dtype)
        indptr = np.r_[0, np.cumsum(np.repeat(3 * per_row, 3))].astype(idx_dtype)
        for arr in (perm, indices, indptr):
            arr.setflags(write=False)
        return perm, indices, indptr

    def csr_from_values(self, values: np.ndarray) -> sp.csr_matrix:
        """CSR matrix from values already in CSR data order (see `csr_structure`)."""
        _, indices, indptr = self.csr_structure
        m = sp.csr_matrix(
            (np.asarray(values), indices.copy(), indptr.copy()),
            shape=(3 * self.n_rows, 3 * self.n_cols),
        )
        m.has_sorted_indices = True
        return m

    def to_csr(self, data: np.ndarray) -> sp.csr_matrix:
        perm = self.csr_structure[0]
        return self.csr_from_values(np.asarray(data).reshape(-1)[perm])

    def transpose_data(self, data: np.ndarray) -> np.ndarray:
        """Block values of the transposed matrix on the same (symmetric) pattern."""
        return np.swapaxes(np.asarray(data)[self.transpose_permutation], 1, 2)


def element_block_indices(pattern: BlockPattern, elements: np.ndarray) -> np.ndarray:
    """For elements (n, k) of vertex ids: (n, k, k) positions of their (p, q) vertex blocks."""
    k = elements.shape[1]
    r = np.repeat(elements, k, axis=1)
    c = np.tile(elements, (1, k))
    return pattern.block_index(r.ravel(), c.ravel()).reshape(elements.shape[0], k, k)


class ElementScatter:
    """Sums of one kind's per-element values into vertices and Hessian blocks, for one topology.

    Built once per topology from its elements (N, k) and the chunks the Hessian kernels run on
    (`spans`: (start, stop, size), see `element_kernels`) as sparse 0/1 matrices, with no entry
    for a chunk's padding slots:
    * `vertex_sum(g)`: corner gradients g (3, k, N) (coordinate, corner, element) -> the (M, 3)
      vertex gradient;
    * `block_sum(outputs)`: a chunk's element blocks (size, 9 k^2) (vertex blocks (p, q)
      row-major, each 3x3 row-major) for every chunk -> the pattern's block values (P, 9).
    """

    def __init__(self, pattern: BlockPattern, elements: np.ndarray, spans):
        e = np.asarray(elements)
        n_elements, k = e.shape
        self.n_elements = n_elements
        # column (corner i, element n) -> vertex e[n, i]
        self._corner_sum = sp.csr_matrix(
            (np.ones(e.size), (e.T.ravel(), np.arange(e.size))), shape=(pattern.n_rows, e.size)
        )
        idx = element_block_indices(pattern, e).reshape(n_elements, k * k)
        # columns: the chunks' padded rows back to back; padding slots get no entry
        rows, cols, offset = [], [], 0
        for start, stop, size in spans:
            rows.append(idx[start:stop].ravel())
            cols.append(offset + np.arange((stop - start) * k * k))
            offset += size * k * k
        rows = np.concatenate(rows) if rows else np.zeros(0, dtype=np.intp)
        cols = np.concatenate(cols) if cols else np.zeros(0, dtype=np.intp)
        self._block_sum = sp.csr_matrix(
            (np.ones(rows.size), (rows, cols)), shape=(pattern.n_blocks, offset)
        )

    def vertex_sum(self, g: np.ndarray) -> np.ndarray:
        """(M, 3) sums over the corners of the corner gradients g (3, k, N)."""
        out = np.empty((self._corner_sum.shape[0], 3))
        for a in range(3):  # one matrix-vector product a coordinate: rows stay contiguous
            out[:, a] = self._corner_sum @ np.ascontiguousarray(g[a]).ravel()
        return out

    def vertex_sums(self, g: np.ndarray) -> np.ndarray:
        """(n, M, 3) for the corner gradients g (3, k, n N) of n shapes, shape after shape."""
        n = g.shape[2] // self.n_elements
        per_shape = g.reshape(3, g.shape[1], n, self.n_elements)
        return np.stack([self.vertex_sum(per_shape[:, :, i]) for i in range(n)])

    def block_sum(self, outputs: list) -> np.ndarray:
        """Pattern block values (P, 9) from every chunk's element blocks (size, 9 k^2)."""
        rows = [out.reshape(-1, 9) for out in outputs]
        return self._block_sum @ (rows[0] if len(rows) == 1 else np.concatenate(rows))
