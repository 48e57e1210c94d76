r"""Prolongation: coarse shapes (m, 3) on a `Decimation` back to the input resolution (M, 3).

Two ways, used together by default (detail encoding, then optionally the elastic relaxation):

(a) `Prolongation`, a local-frame detail encoding in the spirit of Fröhlich & Botsch 2011. Every
    removed fine vertex i is attached to a point of the coarse surface: the closest point of the
    fine reference on the coarse reference, a face f_i = (c0, c1, c2) with barycentric weights b_i.
    On a coarse shape C with area-weighted vertex normals n_c it has the base point and frame

        p_i = sum_k b_ik C[c_k],   N_i = normalize(sum_k b_ik n_ck),
        T_i = normalize((I - N_i N_i^T)(C[c1] - C[c0])),   B_i = N_i x T_i,

    and the detail d_i = (T_i, B_i, N_i)^T (x_i - p_i). The frame turns with the coarse surface, so
    the details are invariant under rigid motions; d_i is averaged over the n training shapes
    (each encoded against its own restriction), and prolongation is x_i = p_i + (T_i B_i N_i) d_i.
    Kept vertices are copied.

(b) `relax_fine`, an elastic relaxation: x* = argmin_x W[s_ref, x] over the removed vertices with
    the kept vertices held at the coarse positions (they also fix the rigid motions, so no gauge).
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..energy.deformation_energy import DeformationEnergy
from ..errors import MeshError, ParameterError
from ..geodesics.elastic_average import ElasticAverageObjective
from ..solvers.newton import NewtonOptions, PinnedObjective, newton_minimize
from .decimation import Decimation

#: Coarse faces (nearest by centroid) searched for each fine vertex's closest point.
_CANDIDATES = 24


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, (..., m, 3) for vertices (..., m, 3)."""
    p = vertices[..., faces, :]  # (..., F, 3, 3)
    cross = np.cross(p[..., 1, :] - p[..., 0, :], p[..., 2, :] - p[..., 0, :])
    n = np.zeros(vertices.shape)
    for k in range(3):
        np.add.at(n, (..., faces[:, k], slice(None)), cross)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)


def closest_points(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray):
    """Closest point of every point (P, 3) on the triangle mesh (vertices, faces).

    Returns (face ids (P,), barycentric weights (P, 3), distances (P,)). Candidates are the
    `_CANDIDATES` faces with the nearest centroids; exact point-triangle distances among them.
    """
    tri = vertices[faces]
    k = min(_CANDIDATES, faces.shape[0])
    _, cand = cKDTree(tri.mean(axis=1)).query(points, k=k)
    cand = cand.reshape(points.shape[0], k)
    rep = np.repeat(points, k, axis=0)
    q = trimesh.triangles.closest_point(tri[cand.ravel()], rep)
    dist = np.linalg.norm(q - rep, axis=1).reshape(-1, k)
    best = np.argmin(dist, axis=1)
    rows = np.arange(points.shape[0])
    face = cand[rows, best]
    qbest = q.reshape(-1, k, 3)[rows, best]
    bary = trimesh.triangles.points_to_barycentric(tri[face], qbest)
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    return face.astype(np.int64), bary, dist[rows, best]


def _frames(coarse: np.ndarray, faces: np.ndarray, face: np.ndarray, bary: np.ndarray):
    """Base points p (..., R, 3) and frames (..., R, 3, 3) with rows (T, B, N), see module doc."""
    normals = vertex_normals(coarse, faces)
    corners = faces[face]  # (R, 3)
    p = np.einsum("rk,...rki->...ri", bary, coarse[..., corners, :])
    N = np.einsum("rk,...rki->...ri", bary, normals[..., corners, :])
    N /= np.maximum(np.linalg.norm(N, axis=-1, keepdims=True), 1e-300)
    e = coarse[..., corners[:, 1], :] - coarse[..., corners[:, 0], :]
    T = e - np.sum(e * N, axis=-1, keepdims=True) * N
    T /= np.maximum(np.linalg.norm(T, axis=-1, keepdims=True), 1e-300)
    B = np.cross(N, T)
    return p, np.stack([T, B, N], axis=-2)


class Prolongation:
    """Detail encoding (a): coarse (..., m, 3) -> fine (..., M, 3); see the module docstring.

    Attributes: `decimation`; `face` (R,) and `bary` (R, 3), the coarse attachment of each removed
    vertex `decimation.removed`; `details` (R, 3), the mean local-frame offsets.
    """

    def __init__(self, decimation: Decimation, face, bary, details):
        self.decimation = decimation
        self.face = np.asarray(face, dtype=np.int64)
        self.bary = np.asarray(bary, dtype=np.float64)
        self.details = np.asarray(details, dtype=np.float64)
        self.removed = decimation.removed
        R, m = self.removed.size, decimation.n_vertices
        if self.face.shape != (R,) or self.bary.shape != (R, 3) or self.details.shape != (R, 3):
            raise MeshError(
                f"prolongation: expected face ({R},), bary ({R}, 3), details ({R}, 3); got "
                f"{self.face.shape}, {self.bary.shape}, {self.details.shape}"
            )
        if R and (self.face.min() < 0 or self.face.max() >= decimation.faces.shape[0]):
            raise MeshError("prolongation: attachment face ids out of range of the coarse faces")
        del m

    @classmethod
    def fit(
        cls, decimation: Decimation, fine_shapes: np.ndarray, reference: int = 0
    ) -> Prolongation:
        """Attach the removed vertices of `fine_shapes[reference]` to its coarse surface (closest
        point), then average d_i^s = F_i(C_s)^T (x_i^s - p_i(C_s)) over the shapes s, C_s being
        shape s restricted to the kept vertices."""
        S = np.asarray(fine_shapes, dtype=np.float64)
        if S.ndim == 2:
            S = S[None]
        if S.ndim != 3 or S.shape[1:] != (decimation.fine_vertices, 3) or S.shape[0] < 1:
            raise MeshError(
                f"fit: expected fine shapes (n, {decimation.fine_vertices}, 3), got {S.shape}"
            )
        if not np.all(np.isfinite(S)):
            raise MeshError("fit: shapes contain NaN or inf")
        if not (0 <= int(reference) < S.shape[0]):
            raise ParameterError(f"reference must index one of the {S.shape[0]} shapes")
        removed = decimation.removed
        C = decimation.restrict(S)
        if removed.size == 0:
            empty = np.zeros((0, 3))
            return cls(decimation, np.zeros(0, dtype=np.int64), empty, empty)
        face, bary, _ = closest_points(S[reference, removed], C[reference], decimation.faces)
        p, frame = _frames(C, decimation.faces, face, bary)  # (n, R, 3), (n, R, 3, 3)
        d = np.einsum("nrij,nrj->nri", frame, S[:, removed] - p)
        return cls(decimation, face, bary, d.mean(axis=0))

    def __call__(self, coarse: np.ndarray) -> np.ndarray:
        """x_kept = coarse, x_removed = p(C) + F(C) d: (m, 3) -> (M, 3), (k, m, 3) -> (k, M, 3)."""
        C = np.asarray(coarse, dtype=np.float64)
        dec = self.decimation
        if C.ndim < 2 or C.shape[-2:] != (dec.n_vertices, 3):
            raise MeshError(
                f"prolong: expected coarse shapes (..., {dec.n_vertices}, 3), got {C.shape}"
            )
        if not np.all(np.isfinite(C)):
            raise MeshError("prolong: coarse shape contains NaN or inf")
        out = np.empty(C.shape[:-2] + (dec.fine_vertices, 3))
        out[..., dec.kept, :] = C
        if self.removed.size:
            p, frame = _frames(C, dec.faces, self.face, self.bary)
            out[..., self.removed, :] = p + np.einsum("...rji,rj->...ri", frame, self.details)
        return out

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for the model file (the decimation is stored separately)."""
        return {"face": self.face, "bary": self.bary, "details": self.details}

    @classmethod
    def from_arrays(cls, arrays, decimation: Decimation) -> Prolongation:
        try:
            return cls(decimation, arrays["face"], arrays["bary"], arrays["details"])
        except KeyError as exc:
            raise MeshError(f"prolongation arrays lack {exc}") from exc


def kept_dofs(kept: np.ndarray) -> np.ndarray:
    """Flat dof indices (3 per vertex) of the vertices `kept`, for `newton_minimize`."""
    kept = np.asarray(kept, dtype=np.int64)
    return (3 * kept[:, None] + np.arange(3)).ravel()


def relax_fine(
    energy: DeformationEnergy,
    reference: np.ndarray,
    start: np.ndarray,
    kept: np.ndarray,
    options: NewtonOptions = NewtonOptions(),
    *,
    return_report: bool = False,
):
    """(b): argmin_x W[reference, x] over the vertices not in `kept`, x[kept] = start[kept].

    `reference` is one shape (M, 3), or weighted shapes [(a_i, s_i), ...] for
    argmin_x sum_i a_i W[s_i, x] (the mean relaxed as an elastic average of the inputs).

    `energy` lives on the fine topology; `start` (M, 3) is typically the detail prolongation (a)
    of a coarse shape, whose kept vertices are the coarse positions. The fixed vertices remove the
    rigid motions, so Newton needs no gauge. Raises `ConvergenceError` when Newton fails.
    """
    if isinstance(reference, (list, tuple)):
        undeformed = [(float(a), np.asarray(r, dtype=np.float64)) for a, r in reference]
    else:
        undeformed = [(1.0, np.asarray(reference, dtype=np.float64))]
    x0 = np.asarray(start, dtype=np.float64)
    M = energy.topology.n_vertices
    shapes = {r.shape for _, r in undeformed} | {x0.shape}
    if shapes != {(M, 3)}:
        raise MeshError(f"relax_fine: references and start must be ({M}, 3), got {sorted(shapes)}")
    kept = np.asarray(kept, dtype=np.int64)
    if kept.size < 3 or kept.min() < 0 or kept.max() >= M:
        raise ParameterError(f"relax_fine: need at least 3 kept vertex ids in [0, {M})")
    fixed = kept_dofs(kept)
    objective = PinnedObjective(ElasticAverageObjective(energy, undeformed=undeformed), fixed)
    x, report = newton_minimize(objective, x0.ravel(), fixed, options)
    x = x.reshape(M, 3)
    return (x, report) if return_report else x
