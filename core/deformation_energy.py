"""The interface the geodesic calculus and the statistics are written against.

Any W[s, t] >= 0 with W[s, s] = 0, invariant under rigid motions of either argument, and with
sparse second derivatives on a per-topology block pattern can drive shellpga; `ShellEnergy` is the
one the paper uses.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from .sparsity import BlockPattern
from .topology import Topology


class DeformationEnergy(Protocol):
    topology: Topology

    @property
    def pattern(self) -> BlockPattern:
        """Block pattern (3x3 blocks on vertex pairs) of every second derivative."""

    @property
    def params(self) -> dict: ...

    def energy(self, s: np.ndarray, t: np.ndarray) -> float:
        """W[s, t]; +inf (or nan) where t is degenerate."""

    def energy_batch(self, S: np.ndarray, T: np.ndarray) -> np.ndarray:
        """W[S_i, T_i] for stacks (n, M, 3)."""

    def grad1(self, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        """W_,1[s, t], (M, 3)."""

    def grad2(self, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        """W_,2[s, t], (M, 3)."""

    def hessian_blocks(self, s, t, which: tuple[str, ...] = ("11", "12", "22")) -> tuple:
        """Block values (P, 3, 3) on `pattern` of W_,11, W_,12 (rows s), W_,22, as requested."""
