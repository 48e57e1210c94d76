"""Multiresolution: groupwise decimation of a set of corresponding meshes to one coarse
connectivity, prolongation of coarse shapes back to the input resolution, and geodesics solved
coarse to fine.
"""

from .coarse_to_fine import (
    COARSE_TO_FINE_MAX_ITER,
    MultiresolutionGeodesic,
    multiresolution_geodesic,
)
from .decimation import (
    Decimation,
    decimate_groupwise,
)
from .prolongation import (
    Prolongation,
    relax_fine,
)

__all__ = [
    "COARSE_TO_FINE_MAX_ITER",
    "Decimation",
    "MultiresolutionGeodesic",
    "Prolongation",
    "decimate_groupwise",
    "multiresolution_geodesic",
    "relax_fine",
]
