"""Mesh connectivity: edges, hinges (interior edges with their two opposite vertices), boundary.

One `Topology` is shared by every shape of a model; it is built and validated once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..errors import (
    DegenerateFaceError,
    EmptyMeshError,
    IsolatedVertexError,
    MeshError,
    NonFiniteError,
    NonManifoldError,
    TopologyMismatchError,
)


@dataclass(frozen=True, eq=False)
class Topology:
    """Connectivity of a triangle mesh with `n_vertices` vertices and faces `faces` (F, 3).

    Attributes (all int64):
      edges          (E, 2)  unique undirected edges, i < j
      hinges         (H, 4)  interior edges as (i, j, k, l): face (i, j, k) and face (j, i, l), so the
                             edge runs i -> j in the first face and j -> i in the second
      hinge_faces    (H, 2)  the two face indices of each hinge
      boundary_edges (B, 2)  edges with one face, oriented as in that face
    """

    faces: np.ndarray
    n_vertices: int
    edges: np.ndarray = field(repr=False)
    hinges: np.ndarray = field(repr=False)
    hinge_faces: np.ndarray = field(repr=False)
    boundary_edges: np.ndarray = field(repr=False)

    @classmethod
    def from_faces(cls, faces, n_vertices: int) -> Topology:
        """Build and check the connectivity; raises a `MeshError` subclass naming the problem."""
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise MeshError(
                f"faces must be an (F, 3) array of vertex indices, got shape {faces.shape}"
            )
        if faces.shape[0] < 1:
            raise EmptyMeshError("mesh has no faces")
        if not np.issubdtype(faces.dtype, np.integer):
            if not np.all(np.isfinite(faces)) or np.any(faces != np.round(faces)):
                raise MeshError("faces must hold integer vertex indices")
        faces = faces.astype(np.int64)
        n_vertices = int(n_vertices)
        if faces.min() < 0 or faces.max() >= n_vertices:
            raise MeshError(
                f"face indices must lie in [0, {n_vertices}), found {faces.min()}..{faces.max()}"
            )
        repeated = (
            (faces[:, 0] == faces[:, 1])
            | (faces[:, 1] == faces[:, 2])
            | (faces[:, 0] == faces[:, 2])
        )
        if repeated.any():
            bad = np.flatnonzero(repeated)
            raise DegenerateFaceError(
                f"{bad.size} face(s) repeat a vertex (first: face {bad[0]} = {faces[bad[0]].tolist()})"
            )
        used = np.zeros(n_vertices, dtype=bool)
        used[faces.ravel()] = True
        if not used.all():
            lonely = np.flatnonzero(~used)
            raise IsolatedVertexError(
                f"{lonely.size} vertex/vertices belong to no face (first: {lonely[0]})"
            )

        # Directed half-edges (a -> b) of face f, opposite vertex c.
        a = faces.ravel()
        b = np.roll(faces, -1, axis=1).ravel()
        c = np.roll(faces, -2, axis=1).ravel()
        face_of = np.repeat(np.arange(faces.shape[0]), 3)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        key = lo * n_vertices + hi
        order = np.argsort(key, kind="stable")
        key_sorted = key[order]
        starts = np.flatnonzero(np.r_[True, key_sorted[1:] != key_sorted[:-1]])
        counts = np.diff(np.r_[starts, key_sorted.size])
        if counts.max() > 2:
            e = order[starts[np.argmax(counts)]]
            raise NonManifoldError(
                f"{int((counts > 2).sum())} non-manifold edge(s) shared by more than two faces "
                f"(first: edge ({lo[e]}, {hi[e]}) in {counts.max()} faces)"
            )
        edges = np.stack([lo[order[starts]], hi[order[starts]]], axis=1)

        inner = starts[counts == 2]
        h0, h1 = order[inner], order[inner + 1]
        same_direction = a[h0] == a[h1]
        if same_direction.any():
            e = h0[np.argmax(same_direction)]
            raise NonManifoldError(
                f"{int(same_direction.sum())} edge(s) where the two faces disagree on orientation "
                f"(first: edge ({a[e]}, {b[e]})); orient the faces consistently"
            )
        hinges = np.stack([a[h0], b[h0], c[h0], c[h1]], axis=1)
        hinge_faces = np.stack([face_of[h0], face_of[h1]], axis=1)
        outer = order[starts[counts == 1]]
        boundary_edges = np.stack([a[outer], b[outer]], axis=1)
        for arr in (faces, edges, hinges, hinge_faces, boundary_edges):
            arr.setflags(write=False)
        return cls(faces, n_vertices, edges, hinges, hinge_faces, boundary_edges)

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def is_closed(self) -> bool:
        return self.boundary_edges.shape[0] == 0

    @cached_property
    def vertex_pairs(self) -> np.ndarray:
        """(P, 2) sorted unique (row, col) vertex pairs coupled by some element, diagonal included.

        Faces couple their 3 vertices, hinges their 4: this is the block pattern of every Hessian.
        """
        n = self.n_vertices
        blocks = [np.stack([np.arange(n), np.arange(n)], axis=1)]
        for elements in (self.faces, self.hinges):
            r = np.repeat(elements, elements.shape[1], axis=1).ravel()
            c = np.tile(elements, (1, elements.shape[1])).ravel()
            blocks.append(np.stack([r, c], axis=1))
        pairs = np.concatenate(blocks)
        keys = np.unique(pairs[:, 0] * n + pairs[:, 1])
        return np.stack([keys // n, keys % n], axis=1)

    def same_as(self, other: Topology) -> bool:
        return self.n_vertices == other.n_vertices and np.array_equal(self.faces, other.faces)


def check_vertices(vertices, topology: Topology, *, name: str = "shape") -> np.ndarray:
    """Return `vertices` as a float64 (M, 3) array; raise if the shape, finiteness or areas are off."""
    x = np.asarray(vertices, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise MeshError(f"{name}: vertices must be an (M, 3) array, got shape {x.shape}")
    if x.shape[0] != topology.n_vertices:
        raise TopologyMismatchError(
            f"{name}: has {x.shape[0]} vertices, the topology has {topology.n_vertices}"
        )
    if not np.all(np.isfinite(x)):
        bad = np.flatnonzero(~np.all(np.isfinite(x), axis=1))
        raise NonFiniteError(f"{name}: {bad.size} vertex/vertices are NaN or inf (first: {bad[0]})")
    areas = face_areas(x, topology.faces)
    scale = np.ptp(x, axis=0).max() if x.size else 0.0
    tiny = (1e-14 * scale) ** 2 if scale > 0 else np.inf
    degenerate = ~(areas > tiny)
    if degenerate.any():
        f = np.flatnonzero(degenerate)
        raise DegenerateFaceError(
            f"{name}: {f.size} face(s) have zero area (first: face {f[0]}, "
            f"vertices {topology.faces[f[0]].tolist()})"
        )
    return x


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area of every face, (F,)."""
    p = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


def lumped_masses(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Lumped vertex masses m_i = (1/3) sum of the areas of the faces at i, (M,)."""
    m = np.zeros(vertices.shape[0])
    np.add.at(m, faces.ravel(), np.repeat(face_areas(vertices, faces) / 3.0, 3))
    return m
