"""Meshes on the client side: `Mesh` (numpy arrays, optionally a trimesh object) and the bodies
that carry shapes to the server (mesh files as they are, arrays as an .npz)."""

from __future__ import annotations

import io
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

#: Mesh formats the server can send (`?format=`); json is decoded into arrays by the client.
MESH_FORMATS = ("ply", "obj", "off", "stl", "glb", "json")


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh: vertices (M, 3) float64 and faces (F, 3) int64, in the model's vertex
    order."""

    vertices: np.ndarray
    faces: np.ndarray = field(compare=False)

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> Mesh:
        v = np.asarray(body["vertices"], dtype=np.float64).reshape(-1, 3)
        f = np.asarray(body["faces"], dtype=np.int64).reshape(-1, 3)
        return cls(v, f)

    def to_trimesh(self):
        """The mesh as a `trimesh.Trimesh` (vertex order kept); needs the `trimesh` extra."""
        try:
            import trimesh
        except ImportError:  # pragma: no cover - depends on the environment
            raise ImportError(
                "to_trimesh needs trimesh: pip install 'shellpga-client[trimesh]'"
            ) from None
        return trimesh.Trimesh(self.vertices, self.faces, process=False)


def to_trimesh_if(mesh: Mesh, as_trimesh: bool):
    """`mesh`, or its trimesh object when `as_trimesh`."""
    return mesh.to_trimesh() if as_trimesh else mesh


PathLike = str | os.PathLike


def file_part(path: PathLike, field_name: str) -> tuple[str, tuple[str, bytes, str]]:
    """A multipart part for `path`: (field, (file name, bytes, content type)); the server reads
    the format from the file name."""
    p = Path(path)
    return field_name, (p.name, p.read_bytes(), "application/octet-stream")


def arrays_npz(vertices, faces) -> bytes:
    """The .npz upload of a dataset given as arrays: vertices (n, M, 3), faces (F, 3)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 3 or v.shape[-1] != 3:
        raise ValueError(f"vertices must be (n, M, 3), got shape {v.shape}")
    if f.ndim != 2 or f.shape[-1] != 3:
        raise ValueError(f"faces must be (F, 3), got shape {f.shape}")
    buf = io.BytesIO()
    np.savez(buf, vertices=v, faces=f)
    return buf.getvalue()


def vertices_json(vertices) -> list:
    """(M, 3) vertices as nested lists for a JSON body (ValueError for another shape)."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[-1] != 3:
        raise ValueError(f"vertices must be (M, 3), got shape {v.shape}")
    return v.tolist()
