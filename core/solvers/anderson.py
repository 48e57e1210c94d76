r"""Anderson acceleration of a fixed-point iteration x <- G(x).

Editing and marker fitting alternate between a shape s and its projection P[s]; as a plain
fixed-point iteration that converges linearly and slowly (each round takes s only part of the
way). Anderson's method (type II, depth m) takes the
combination of the last m + 1 iterates whose residuals f = G(x) - x cancel best:

    gamma = argmin |f_k - dF gamma|,    x_{k+1} = G(x_k) - dG gamma,

with dF, dG the differences of consecutive residuals and images (Walker & Ni 2011). With depth 0
it is the plain iteration.
"""

from __future__ import annotations

import numpy as np


class Anderson:
    """x_{k+1} from (x_k, G(x_k)) and the last `depth` pairs before them."""

    def __init__(self, depth: int = 3):
        self.depth = int(depth)
        self._x: list[np.ndarray] = []
        self._g: list[np.ndarray] = []

    def reset(self) -> None:
        self._x.clear()
        self._g.clear()

    def step(self, x: np.ndarray, gx: np.ndarray) -> np.ndarray:
        shape = np.shape(gx)
        self._x.append(np.ravel(x).astype(np.float64))
        self._g.append(np.ravel(gx).astype(np.float64))
        if len(self._x) > self.depth + 1:
            self._x.pop(0)
            self._g.pop(0)
        if len(self._x) < 2 or self.depth == 0:
            return np.array(gx, dtype=np.float64)
        F = np.stack([g - x for x, g in zip(self._x, self._g, strict=True)], axis=1)
        G = np.stack(self._g, axis=1)
        dF, dG = np.diff(F, axis=1), np.diff(G, axis=1)
        gamma, *_ = np.linalg.lstsq(dF, F[:, -1], rcond=None)
        return (G[:, -1] - dG @ gamma).reshape(shape)
