"""Files in and out: meshes, marker layouts and recordings, and atomic, size-checked writes
and reads.
"""

from .marker_io import (
    MarkerFrames,
    load_marker_frames,
)
from .markers import (
    MarkerLayout,
    match_labels,
)
from .mesh_io import (
    DEFAULT_MAX_DECOMPRESSED_BYTES,
    Mesh,
    load_mesh,
    load_mesh_set,
    mesh_from_arrays,
    save_mesh,
)
from .safe_files import (
    fsync_directory,
    is_storage_full,
    read_npy,
    storage_full_error,
    write_atomically,
)

__all__ = [
    "DEFAULT_MAX_DECOMPRESSED_BYTES",
    "MarkerFrames",
    "MarkerLayout",
    "Mesh",
    "fsync_directory",
    "is_storage_full",
    "load_marker_frames",
    "load_mesh",
    "load_mesh_set",
    "match_labels",
    "mesh_from_arrays",
    "read_npy",
    "save_mesh",
    "storage_full_error",
    "write_atomically",
]
