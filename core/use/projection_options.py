"""The options of a projection: the scale rule, the local projection's Gauss-Newton, the
rescaling's steps and what the local projection minimises."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError
from ..solvers.newton import NewtonOptions
from .closeness import METRICS


@dataclass(frozen=True)
class ProjectionOptions:
    """kappa: scale factor of eq. 17 (see the module docstring); max_iter, tol: Gauss-Newton on
    beta, stopped when the predicted decrease falls below tol * W[s_loc, q]; max_step: longest
    rescaling step in units of the model's scale max_k dist(mean, p_k); scale_reductions: most
    reductions of rho; metric: what the local projection minimises and the mean check compares,
    'energy' (W, the paper's) or 'vertex' (the mass-weighted squared vertex distance after rigid
    alignment, `closeness.py`); newton: the inner solves (polyhedron points, scaling)."""

    kappa: float = 1.0
    max_iter: int = 50
    tol: float = 1e-8
    max_step: float = 1.0
    scale_reductions: int = 8
    metric: str = "energy"
    newton: NewtonOptions = NewtonOptions(tol=1e-9, max_iter=100)

    def __post_init__(self):
        if self.metric not in METRICS:
            raise ParameterError(f"metric must be one of {METRICS}, got {self.metric!r}")
        for name in ("kappa", "tol", "max_step"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ParameterError(f"{name} must be a positive number, got {value}")
        if self.kappa > 1:
            raise ParameterError(f"kappa must lie in (0, 1], got {self.kappa}")
        if int(self.max_iter) != self.max_iter or self.max_iter < 1:
            raise ParameterError(f"max_iter must be a positive integer, got {self.max_iter}")
        if int(self.scale_reductions) != self.scale_reductions or self.scale_reductions < 0:
            raise ParameterError(
                f"scale_reductions must be a non-negative integer, got {self.scale_reductions}"
            )
