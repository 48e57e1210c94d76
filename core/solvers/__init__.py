"""Newton's method modulo rigid motions (a trust region on the exact Hessian), the rigid gauge,
sparse SPD factorisations and Anderson acceleration.
"""

from .anderson import (
    Anderson,
)
from .gauge import (
    far_apart_vertices,
    rigid_fields,
    stacked_gauge_dofs,
)
from .linear_solvers import (
    BACKEND_PREFERENCE,
    SPDSolver,
    available_backends,
    default_backend,
    factorize_spd,
)
from .newton import (
    NewtonOptions,
    NewtonReport,
    ReducedSystem,
    newton_minimize,
)

__all__ = [
    "Anderson",
    "BACKEND_PREFERENCE",
    "NewtonOptions",
    "NewtonReport",
    "ReducedSystem",
    "SPDSolver",
    "available_backends",
    "default_backend",
    "factorize_spd",
    "far_apart_vertices",
    "newton_minimize",
    "rigid_fields",
    "stacked_gauge_dofs",
]
