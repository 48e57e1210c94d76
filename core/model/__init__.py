"""PGA shape models: building one, the model and its file format, the Riemannian polyhedron
of its weights, and the model space that caches what using a model needs.
"""

from .build import (
    BuildOptions,
    MultiresolutionMean,
    build_model,
    multiresolution_mean,
    principal_geodesic_point,
)
from .build_report import (
    BuildReport,
)
from .model import (
    FORMAT_VERSION,
    ShapeModel,
    truncated,
)
from .model_file import (
    earlier_model_digest,
    load_model,
    model_digest,
    read_model_metadata,
    save_model,
)
from .model_space import (
    ModelSpace,
)
from .polyhedron import (
    Polyhedron,
    alpha_from_coordinates,
    check_alpha,
    corner_order,
)

__all__ = [
    "BuildOptions",
    "BuildReport",
    "FORMAT_VERSION",
    "ModelSpace",
    "MultiresolutionMean",
    "Polyhedron",
    "ShapeModel",
    "alpha_from_coordinates",
    "build_model",
    "check_alpha",
    "corner_order",
    "earlier_model_digest",
    "load_model",
    "model_digest",
    "multiresolution_mean",
    "principal_geodesic_point",
    "read_model_metadata",
    "save_model",
    "truncated",
]
