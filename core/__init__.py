"""shellpga.core: discrete shells, their energy, the discrete geodesic calculus, and PGA models.

Pure numerics (numpy, scipy, JAX, trimesh); usable from a notebook with no server.
"""

from . import jax_config  # noqa: F401  (x64 and the compilation cache, before any kernel)
from .build import (
    BuildOptions,
    MultiresolutionMean,
    build_model,
    multiresolution_mean,
    principal_geodesic_point,
)
from .decimation import Decimation, decimate_groupwise
from .deformation_energy import DeformationEnergy
from .editing import Edit, edit
from .elastic_average import ElasticAverageObjective, elastic_average
from .errors import (
    ConvergenceError,
    DegenerateFaceError,
    EmptyMeshError,
    FactorizationError,
    IsolatedVertexError,
    MarkerError,
    MarkerFileError,
    MeshError,
    MeshFormatError,
    MeshTooLargeError,
    ModelFileError,
    ModelVersionError,
    NonFiniteError,
    NonManifoldError,
    ParameterError,
    SequenceError,
    SequenceFileError,
    SequenceVersionError,
    ShellPGAError,
    SolverError,
    StorageFullError,
    TopologyMismatchError,
)
from .executor import Executor, LocalExecutor
from .fitting import FitOptions, Fitter, FrameFit, fit_markers, reconstruct_frame
from .frechet_mean import Spider, frechet_mean
from .geodesic import (
    Geodesic,
    discrete_exp,
    discrete_log,
    geodesic,
    initial_path,
    interpolate,
    reflect,
)
from .initial_paths import linear_blend, nric_blend, rotation_blend
from .marker_io import MarkerFrames, load_marker_frames
from .markers import MarkerLayout, match_labels
from .mesh_io import Mesh, load_mesh, load_mesh_set, mesh_from_arrays, save_mesh
from .model import FORMAT_VERSION, ShapeModel
from .model_file import load_model, model_digest, read_model_metadata, save_model
from .model_space import ModelSpace
from .newton import NewtonOptions, NewtonReport, newton_minimize
from .path_energy import PathObjective, euler_lagrange_residual, path_energy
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
from .polyhedron import Polyhedron
from .projection import Projection, ProjectionOptions, apply_rigid, project, reconstruct
from .prolongation import Prolongation, relax_fine
from .rigid import align_rigidly, rigid_alignment, rigid_constraint_matrix
from .sequence import FittedSequence, FrameRecord, load_sequence, save_sequence
from .shell_energy import ShellEnergy, reference_length
from .shooting import shoot_backward, shoot_forward
from .topology import Topology, check_vertices, face_areas, lumped_masses

__all__ = [
    "ConvergenceError",
    "DeformationEnergy",
    "DegenerateFaceError",
    "ElasticAverageObjective",
    "EmptyMeshError",
    "FactorizationError",
    "Geodesic",
    "IsolatedVertexError",
    "Mesh",
    "MeshError",
    "MeshFormatError",
    "MeshTooLargeError",
    "NewtonOptions",
    "NewtonReport",
    "NonFiniteError",
    "NonManifoldError",
    "ParameterError",
    "PathObjective",
    "ShellEnergy",
    "reference_length",
    "ShellPGAError",
    "SolverError",
    "StorageFullError",
    "Topology",
    "TopologyMismatchError",
    "align_rigidly",
    "check_vertices",
    "discrete_exp",
    "discrete_log",
    "elastic_average",
    "euler_lagrange_residual",
    "Executor",
    "LocalExecutor",
    "Spider",
    "frechet_mean",
    "face_areas",
    "geodesic",
    "initial_path",
    "interpolate",
    "linear_blend",
    "load_mesh",
    "load_mesh_set",
    "lumped_masses",
    "mesh_from_arrays",
    "newton_minimize",
    "nric_blend",
    "path_energy",
    "ApproximateReflections",
    "PrincipalVariations",
    "MODE_METRICS",
    "Spectrum",
    "centred_gram",
    "energy_gram_matrix",
    "gram_matrix",
    "principal_variations",
    "spectrum",
    "vertex_gram_matrix",
    "reflect",
    "rigid_alignment",
    "rigid_constraint_matrix",
    "rotation_blend",
    "save_mesh",
    "shoot_backward",
    "shoot_forward",
    "BuildOptions",
    "Decimation",
    "FORMAT_VERSION",
    "ModelFileError",
    "ModelVersionError",
    "MultiresolutionMean",
    "Prolongation",
    "ShapeModel",
    "build_model",
    "decimate_groupwise",
    "load_model",
    "model_digest",
    "multiresolution_mean",
    "principal_geodesic_point",
    "read_model_metadata",
    "relax_fine",
    "save_model",
    "Edit",
    "FitOptions",
    "Fitter",
    "FrameFit",
    "ModelSpace",
    "Polyhedron",
    "Projection",
    "ProjectionOptions",
    "edit",
    "fit_markers",
    "project",
    "reconstruct",
    "FittedSequence",
    "FrameRecord",
    "MarkerError",
    "MarkerFileError",
    "MarkerFrames",
    "MarkerLayout",
    "SequenceError",
    "SequenceFileError",
    "SequenceVersionError",
    "load_marker_frames",
    "load_sequence",
    "match_labels",
    "save_sequence",
    "apply_rigid",
    "reconstruct_frame",
]
