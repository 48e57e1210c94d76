"""Reading and writing triangle meshes through trimesh, keeping vertex order (process=False).

Formats: PLY, OBJ, OFF, STL (and each of them gzipped, `.ply.gz` etc.). Coordinates are read at the
precision the file declares (a PLY `float` property is 32-bit, as GOAST/OpenMesh read it too: the
cactus test vectors depend on it) and computed with in float64 from then on.
"""

from __future__ import annotations

import gzip
import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from .errors import EmptyMeshError, MeshError, MeshFormatError, TopologyMismatchError
from .topology import Topology, check_vertices

MESH_FORMATS = ("ply", "obj", "off", "stl")


@dataclass(frozen=True)
class Mesh:
    """Vertices (M, 3) float64 and their checked topology."""

    vertices: np.ndarray
    topology: Topology

    @property
    def faces(self) -> np.ndarray:
        return self.topology.faces


def mesh_from_arrays(vertices, faces, *, name: str = "mesh") -> Mesh:
    """Build and validate a mesh from arrays; raises a `MeshError` subclass naming the problem."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshFormatError(f"{name}: vertices must be (M, 3), got shape {v.shape}")
    try:
        topology = Topology.from_faces(faces, v.shape[0])
    except MeshError as exc:
        raise type(exc)(f"{name}: {exc}") from exc
    return Mesh(check_vertices(v, topology, name=name), topology)


def _merge_duplicate_vertices(vertices: np.ndarray, faces: np.ndarray):
    """Weld exactly coincident vertices (STL stores a triangle soup), numbered by first use."""
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return vertices[first[order]], rank[inverse.ravel()][faces]


def _file_type(path: Path) -> tuple[str, bool]:
    suffixes = [s.lower().lstrip(".") for s in path.suffixes]
    gz = bool(suffixes) and suffixes[-1] == "gz"
    if gz:
        suffixes = suffixes[:-1]
    kind = suffixes[-1] if suffixes else ""
    if kind not in MESH_FORMATS:
        raise MeshFormatError(
            f"{path.name}: unknown mesh format '{kind or '(none)'}'; "
            f"use one of {', '.join(MESH_FORMATS)} (optionally .gz)"
        )
    return kind, gz


def load_mesh(source, file_type: str | None = None, *, name: str | None = None) -> Mesh:
    """Read one mesh from a path (or a binary file object with `file_type`), validated.

    `file_type` is e.g. "ply", "obj.gz"; for paths it is taken from the suffix.
    """
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        name = name or path.name
        kind, gz = _file_type(path if file_type is None else Path("x." + file_type))
        try:
            data = path.read_bytes()
        except OSError as exc:  # the full path tried: a relative one is not always obvious
            raise MeshFormatError(
                f"{name}: cannot read file ({exc.strerror}: {os.path.abspath(path)})"
            ) from exc
    else:
        if file_type is None:
            raise MeshFormatError("file_type is required when reading from a file object")
        name = name or "upload"
        kind, gz = _file_type(Path("x." + file_type))
        data = source.read()
    if gz:
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as exc:
            raise MeshFormatError(f"{name}: not a valid gzip file ({exc})") from exc
    try:
        loaded = trimesh.load(
            io.BytesIO(data), file_type=kind, process=False, maintain_order=True, force="mesh"
        )
    except (UnicodeDecodeError, ImportError) as exc:
        raise MeshFormatError(f"{name}: cannot parse as {kind.upper()} (not a text file?)") from exc
    except Exception as exc:  # trimesh raises many types for malformed files
        raise MeshFormatError(f"{name}: cannot parse as {kind.upper()} ({exc})") from exc
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshFormatError(f"{name}: no triangle mesh found in the file")
    if loaded.faces is None or len(loaded.faces) == 0:
        raise EmptyMeshError(f"{name}: the file holds no faces")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64)
    if kind == "stl":
        vertices, faces = _merge_duplicate_vertices(vertices, faces)
    return mesh_from_arrays(vertices, faces, name=name)


def load_mesh_set(sources) -> tuple[np.ndarray, Topology]:
    """Read meshes that must share one connectivity: (n, M, 3) float64 and the common topology."""
    meshes = [load_mesh(s) for s in sources]
    if not meshes:
        raise MeshFormatError("no meshes given")
    first = meshes[0]
    for src, m in zip(sources[1:], meshes[1:], strict=True):
        if m.vertices.shape[0] != first.vertices.shape[0]:
            raise TopologyMismatchError(
                f"{Path(str(src)).name}: {m.vertices.shape[0]} vertices, "
                f"the first mesh has {first.vertices.shape[0]}"
            )
        if not m.topology.same_as(first.topology):
            raise TopologyMismatchError(
                f"{Path(str(src)).name}: face array differs from the first mesh's"
            )
    return np.stack([m.vertices for m in meshes]), first.topology


def _binary_ply_double(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """Binary little-endian PLY with float64 coordinates (trimesh writes float32 only)."""
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by shellpga\n"
        f"element vertex {vertices.shape[0]}\n"
        "property double x\nproperty double y\nproperty double z\n"
        f"element face {faces.shape[0]}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    face_rows = np.zeros(faces.shape[0], dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face_rows["n"], face_rows["v"] = 3, faces
    return header.encode() + vertices.astype("<f8").tobytes() + face_rows.tobytes()


def save_mesh(path, vertices, faces) -> None:
    """Write a mesh; the format follows the suffix (ply, obj, off, stl; .gz to compress).

    PLY is written as binary float64 (bit for bit), OBJ and OFF with 17 decimals (to ~1e-16); STL
    stores float32 triangle soup by definition.
    """
    path = Path(path)
    kind, gz = _file_type(path)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if kind == "ply":
        data = _binary_ply_double(vertices, faces)
    else:
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        data = mesh.export(file_type=kind, **({"digits": 17} if kind in ("obj", "off") else {}))
    if isinstance(data, str):
        data = data.encode()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(gzip.compress(data) if gz else data)
