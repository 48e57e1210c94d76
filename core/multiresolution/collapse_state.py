"""The mesh under groupwise decimation: one connectivity shared by every shape, rewritten by
half-edge collapses u -> v, with what the collapses' order and guards read (summed quadrics,
faces at each vertex, directed edges, boundary loops, per-shape positions and normals)."""

from __future__ import annotations

import numpy as np

from ..mesh.topology import Topology

#: Weight of the boundary-edge planes relative to the face planes (GH97 use a large penalty).
BOUNDARY_WEIGHT = 10.0


def _quality(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangles p (..., 3, 3) -> (normal*2A (..., 3), area (...), quality 4 sqrt3 A / sum l^2)."""
    e0 = p[..., 1, :] - p[..., 0, :]
    e1 = p[..., 2, :] - p[..., 1, :]
    e2 = p[..., 0, :] - p[..., 2, :]
    n = _cross(e0, -e2)
    area = 0.5 * np.sqrt(np.sum(n * n, axis=-1))
    lsq = np.sum(e0 * e0 + e1 * e1 + e2 * e2, axis=-1)
    return n, area, 4.0 * np.sqrt(3.0) * area / np.maximum(lsq, 1e-300)


def _directed(row: list[int]) -> tuple[tuple[int, int], ...]:
    """The directed edges (a, b), (b, c), (c, a) of the face row (a, b, c)."""
    a, b, c = row
    return (a, b), (b, c), (c, a)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (np.cross costs more in axis bookkeeping on these small arrays)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _initial_quadrics(X: np.ndarray, faces: np.ndarray, boundary_edges: np.ndarray) -> np.ndarray:
    """Summed-area plane quadrics per vertex and shape, (M, n, 4, 4); X is (M, n, 3)."""
    M, n, _ = X.shape
    p = X[faces]  # (F, 3, n, 3)
    cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])  # (F, n, 3)
    dbl = np.linalg.norm(cross, axis=-1)
    unit = cross / np.maximum(dbl, 1e-300)[..., None]
    plane = np.concatenate([unit, -np.einsum("fsi,fsi->fs", unit, p[:, 0])[..., None]], -1)
    Kf = 0.5 * dbl[..., None, None] * plane[..., :, None] * plane[..., None, :]  # (F, n, 4, 4)
    Q = np.zeros((M, n, 4, 4))
    for k in range(3):
        np.add.at(Q, faces[:, k], Kf)
    if boundary_edges.size:
        # The plane through a boundary edge, perpendicular to its face: keeps the boundary curve.
        a, b = boundary_edges[:, 0], boundary_edges[:, 1]
        xa, xb = X[a], X[b]
        face_of = _boundary_face_normals(X, faces, boundary_edges)
        d = xb - xa
        m = np.cross(d, face_of)
        mn = np.linalg.norm(m, axis=-1)
        m = m / np.maximum(mn, 1e-300)[..., None]
        plane = np.concatenate([m, -np.einsum("esi,esi->es", m, xa)[..., None]], -1)
        w = BOUNDARY_WEIGHT * np.einsum("esi,esi->es", d, d)
        Kb = w[..., None, None] * plane[..., :, None] * plane[..., None, :]
        np.add.at(Q, a, Kb)
        np.add.at(Q, b, Kb)
    return Q


def _vertex_normals(X: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (M, n, 3) of X (M, n, 3)."""
    p = X[faces]
    cross = _cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    out = np.zeros(X.shape)
    for k in range(3):
        np.add.at(out, faces[:, k], cross)
    return out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-300)


def _boundary_face_normals(X, faces, boundary_edges):
    """Unit normal (E_b, n, 3) of the face each boundary edge belongs to."""
    M = X.shape[0]
    a = faces.ravel()
    b = np.roll(faces, -1, axis=1).ravel()
    key = a * M + b
    order = np.argsort(key)
    pos = np.searchsorted(key[order], boundary_edges[:, 0] * M + boundary_edges[:, 1])
    f = order[pos] // 3
    p = X[faces[f]]  # (E_b, 3, n, 3)
    c = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    return c / np.maximum(np.linalg.norm(c, axis=-1), 1e-300)[..., None]


class CollapseState:
    """The current coarse mesh of n shapes X (n, M, 3) on `topology` while collapses rewrite it.

    F: the face rows (F, 3), rewritten in place; face_alive, alive: live faces and vertices;
    vfaces[a]: the live faces at vertex a; half[(a, b)]: the face holding the directed edge
    a -> b; on_boundary, bnb: boundary vertices and their boundary neighbours; Q: summed plane
    quadrics (M, n, 4, 4); stamp: bumped when a vertex's quadric changes (heap entries of its
    pairs go stale); Xt (M, n, 3): positions, a vertex's shapes together; VN: input vertex
    normals; area_eps: the smallest area a face may keep.
    """

    def __init__(self, X: np.ndarray, topology: Topology):
        self.n_shapes, self.M = X.shape[0], X.shape[1]
        M = self.M
        self.F = np.array(topology.faces, dtype=np.int64)
        F = self.F
        self.Xt = np.ascontiguousarray(X.transpose(1, 0, 2))
        self.Q = _initial_quadrics(self.Xt, F, topology.boundary_edges)
        diag2 = float(np.max(np.sum(np.ptp(X, axis=1) ** 2, axis=-1)))
        self.area_eps = 1e-12 * diag2
        self.VN = _vertex_normals(self.Xt, F)
        self.face_alive = np.ones(F.shape[0], dtype=bool)
        self.vfaces: list[set[int]] = [set() for _ in range(M)]
        for f, (a, b, c) in enumerate(F.tolist()):
            self.vfaces[a].add(f)
            self.vfaces[b].add(f)
            self.vfaces[c].add(f)
        # A manifold oriented mesh has at most one face per directed edge.
        self.half = {(a, b): f for f, row in enumerate(F.tolist()) for a, b in _directed(row)}
        self.alive = np.ones(M, dtype=bool)
        self.on_boundary = np.zeros(M, dtype=bool)
        self.bnb: dict[int, set[int]] = {}
        for a, b in topology.boundary_edges.tolist():
            self.on_boundary[a] = self.on_boundary[b] = True
            self.bnb.setdefault(a, set()).add(b)
            self.bnb.setdefault(b, set()).add(a)
        self.stamp = np.zeros(M, dtype=np.int64)

    def neighbours(self, a: int) -> set[int]:
        out: set[int] = set()
        for f in self.vfaces[a]:
            out.update(self.F[f].tolist())
        out.discard(a)
        return out

    def costs(self, U: np.ndarray, V: np.ndarray) -> np.ndarray:
        """The summed quadric errors sum_s (Q_u^s + Q_v^s)(x_v^s) of the collapses U -> V."""
        Xt = self.Xt
        h = np.concatenate([Xt[V], np.ones(Xt[V].shape[:-1] + (1,))], axis=-1)  # (K, n, 4)
        return np.einsum("kni,knij,knj->k", h, self.Q[U] + self.Q[V], h)

    def faces_at(self, u: int, v: int) -> tuple[list[int], list[int]]:
        """The faces at u the collapse u -> v removes (on the edge) and those it rewrites."""
        shared, moved = [], []
        for f in self.vfaces[u]:
            (shared if v in self.F[f] else moved).append(f)
        return shared, moved

    def unit_normals(self, rows: np.ndarray) -> np.ndarray:
        """(n, k, 3) unit normals of the faces `rows` (k, 3) in every shape."""
        nrm, area, _ = _quality(self.Xt[rows].transpose(2, 0, 1, 3))
        return nrm / np.maximum(2.0 * area, 1e-300)[..., None]

    def star_hinges(self, star: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """The hinges on the edges of the faces `star`: face pairs (h, 2), the first face holding
        the edge as a -> b, and those edges (h, 2)."""
        in_star = set(star)
        pairs, edges = [], []
        for f in star:
            row = self.F[f].tolist()
            for a, b in _directed(row):
                g = self.half.get((b, a))
                if g is not None and (g not in in_star or g > f):
                    pairs.append((f, g))
                    edges.append((a, b))
        return (
            np.array(pairs, dtype=np.int64).reshape(-1, 2),
            np.array(edges, dtype=np.int64).reshape(-1, 2),
        )

    def hinge_state(self, nf, ng, edges) -> tuple[np.ndarray, float]:
        """Summary of hinges with unit face normals nf, ng (n, h, 3), nf's face holding the edge
        `edges` (h, 2) as a -> b: (per shape the least cosine of the angle between the normals
        (n,), the largest spread over the shapes of a hinge's signed dihedral angle)."""
        Xt = self.Xt
        cos = np.sum(nf * ng, axis=-1)
        e = (Xt[edges[:, 1]] - Xt[edges[:, 0]]).transpose(1, 0, 2)  # (n, h, 3)
        sin = np.sum(_cross(nf, ng) * e, axis=-1) / np.maximum(np.linalg.norm(e, axis=-1), 1e-300)
        theta = np.arctan2(sin, cos)
        return np.min(cos, axis=1), float(np.max(np.ptp(theta, axis=0)))

    def region(self, star: list[int]) -> tuple[np.ndarray, float]:
        """`hinge_state` of the hinges on the edges of the faces `star`; no hinge: no crease."""
        pairs, edges = self.star_hinges(star)
        if not pairs.size:
            return np.ones(self.n_shapes), 0.0
        ids, inv = np.unique(pairs, return_inverse=True)
        un = self.unit_normals(self.F[ids])
        inv = inv.reshape(pairs.shape)
        return self.hinge_state(un[:, inv[:, 0]], un[:, inv[:, 1]], edges)

    def collapse(self, u: int, v: int, shared: list[int], moved: list[int]) -> None:
        """Collapse u -> v: drop the faces on the edge, rewrite u's other faces to v, sum the
        quadrics, close the boundary loop."""
        F, half, vfaces = self.F, self.half, self.vfaces
        for f in shared:
            self.face_alive[f] = False
            row = F[f].tolist()
            for w in row:
                vfaces[w].discard(f)
            for a, b in _directed(row):
                del half[(a, b)]
        for f in moved:
            row = F[f]
            before = row.tolist()
            for a, b in _directed(before):
                if half.get((a, b)) == f:
                    del half[(a, b)]
            row[row == u] = v
            after = row.tolist()
            for a, b in _directed(after):
                half[(a, b)] = f
            vfaces[v].add(f)
        vfaces[u].clear()
        self.alive[u] = False
        self.Q[v] += self.Q[u]
        if self.on_boundary[u]:
            bnb = self.bnb
            (w,) = bnb.pop(u) - {v}
            bnb[v].discard(u)
            bnb[v].add(w)
            bnb[w].discard(u)
            bnb[w].add(v)
