"""The interface the geodesic calculus and the statistics are written against.

Any W[s, t] >= 0 with W[s, s] = 0, invariant under rigid motions of either argument, and with
sparse second derivatives on a per-topology block pattern can drive shellpga; `ShellEnergy` is the
one the paper uses.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ..mesh.topology import Topology
from .sparsity import BlockPattern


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


# --- sums over many undeformed shapes sharing one deformed shape (elastic averages, the mean) ---
# An energy may provide batched versions (`ShellEnergy` does: one vertex chain rule for all i);
# any other falls back to summing single terms, so the statistics work with every energy.


def energy_sum(energy: DeformationEnergy, S, t, weights) -> float:
    """sum_i a_i W[S_i, t]."""
    if hasattr(energy, "energy_sum"):
        return energy.energy_sum(S, t, weights)
    T = np.broadcast_to(t, np.shape(S))
    return float(np.asarray(weights) @ energy.energy_batch(S, T))


def grad2_batch(energy: DeformationEnergy, S, t) -> np.ndarray:
    """W_,2[S_i, t] for every i, (n, M, 3)."""
    if hasattr(energy, "grad2_batch"):
        return energy.grad2_batch(S, t)
    return np.stack([energy.grad2(s, t) for s in S])


def grad2_sum(energy: DeformationEnergy, S, t, weights) -> np.ndarray:
    """sum_i a_i W_,2[S_i, t], (M, 3)."""
    if hasattr(energy, "grad2_sum"):
        return energy.grad2_sum(S, t, weights)
    return sum(a * energy.grad2(s, t) for a, s in zip(weights, S, strict=True) if a)


def hessian22_sum_blocks(energy: DeformationEnergy, S, t, weights) -> np.ndarray:
    """Block values (P, 3, 3) of sum_i a_i W_,22[S_i, t] on `energy.pattern`."""
    if hasattr(energy, "hessian22_sum_blocks"):
        return energy.hessian22_sum_blocks(S, t, weights)
    data = np.zeros((energy.pattern.n_blocks, 3, 3))
    for a, s in zip(weights, S, strict=True):
        if a:
            data += a * energy.hessian_blocks(s, t, ("22",))[0]
    return data
