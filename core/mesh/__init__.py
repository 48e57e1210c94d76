"""Triangle meshes of one connectivity: topology, areas and masses, rigid motions, face
orientation, and the demo shapes the project makes itself.
"""

from .demo_shapes import (
    DEMO_GRID,
    DEMO_TUBES,
    demo_tubes,
    tube_faces,
    tube_vertices,
)
from .orientation import (
    face_normals,
    keeps_orientation,
    turned_faces,
)
from .rigid import (
    align_rigidly,
    random_rigid_motion,
    rigid_alignment,
    rigid_constraint_matrix,
)
from .topology import (
    Topology,
    check_vertices,
    face_areas,
    lumped_masses,
)

__all__ = [
    "DEMO_GRID",
    "DEMO_TUBES",
    "Topology",
    "align_rigidly",
    "check_vertices",
    "demo_tubes",
    "face_areas",
    "face_normals",
    "keeps_orientation",
    "lumped_masses",
    "random_rigid_motion",
    "rigid_alignment",
    "rigid_constraint_matrix",
    "tube_faces",
    "tube_vertices",
    "turned_faces",
]
