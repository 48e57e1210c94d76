"""The discrete geodesic calculus: path energy, K-geodesics, exp and log by shooting, weighted
elastic averages, and starting paths.
"""

from .elastic_average import (
    ElasticAverageObjective,
    elastic_average,
    weighted_midpoint,
)
from .geodesic import (
    GEODESIC_MAX_ITER,
    Geodesic,
    discrete_exp,
    discrete_log,
    geodesic,
    initial_path,
    interpolate,
    reflect,
)
from .initial_paths import (
    INITIAL_PATHS,
    linear_blend,
    nric_blend,
    rotation_blend,
)
from .path_energy import (
    PathObjective,
    euler_lagrange_residual,
    path_energy,
)
from .shooting import (
    shoot_backward,
    shoot_forward,
)

__all__ = [
    "ElasticAverageObjective",
    "GEODESIC_MAX_ITER",
    "Geodesic",
    "INITIAL_PATHS",
    "PathObjective",
    "discrete_exp",
    "discrete_log",
    "elastic_average",
    "euler_lagrange_residual",
    "geodesic",
    "initial_path",
    "interpolate",
    "linear_blend",
    "nric_blend",
    "path_energy",
    "reflect",
    "rotation_blend",
    "shoot_backward",
    "shoot_forward",
    "weighted_midpoint",
]
