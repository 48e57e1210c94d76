"""Multiresolution: groupwise decimation of a set of corresponding meshes to one coarse
connectivity, and prolongation of coarse shapes back to the input resolution.
"""

from .decimation import (
    Decimation,
    decimate_groupwise,
)
from .prolongation import (
    Prolongation,
    relax_fine,
)

__all__ = [
    "Decimation",
    "Prolongation",
    "decimate_groupwise",
    "relax_fine",
]
