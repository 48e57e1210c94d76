"""Statistics on shell space: the discrete Fréchet mean over a spider of geodesics, and
principal geodesic analysis (Gram matrix, spectrum, principal variations).
"""

from .frechet_mean import (
    frechet_mean,
)
from .pga import (
    MODE_METRICS,
    ApproximateReflections,
    PrincipalVariations,
    Spectrum,
    centred_gram,
    energy_gram_matrix,
    gram_matrix,
    principal_variations,
    spectrum,
    vertex_gram_matrix,
)
from .spider import (
    Spider,
)

__all__ = [
    "ApproximateReflections",
    "MODE_METRICS",
    "PrincipalVariations",
    "Spectrum",
    "Spider",
    "centred_gram",
    "energy_gram_matrix",
    "frechet_mean",
    "gram_matrix",
    "principal_variations",
    "spectrum",
    "vertex_gram_matrix",
]
