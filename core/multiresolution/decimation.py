r"""Groupwise decimation: one coarse connectivity for a whole set of corresponding meshes.

All n shapes of a model share one face array, so they are decimated together (paper section 8):
every vertex v carries, per shape s, the Garland-Heckbert quadric

    Q_v^s = sum_{f at v} area_s(f) * p_f^s (p_f^s)^T,   p_f^s = (n_f^s, -n_f^s . x_f^s)  (unit normal)

(plus plane quadrics perpendicular to boundary edges, which pin the boundary curve), and the
half-edge collapse u -> v (u disappears, v keeps its position in every shape) costs

    cost(u -> v) = sum_s  h_v^s^T (Q_u^s + Q_v^s) h_v^s,   h_v^s = (x_v^s, 1),

the quadric error summed over the whole set. The same collapses are applied to every shape, so the
coarse vertices are a subset `kept` of the input vertices, identical for all shapes: correspondence
survives, and restriction to the coarse mesh is plain indexing.

A collapse is refused when it would break the mesh or hurt the elasticity solver run on it later:
the link condition fails (non-manifold result), a vertex next to the edge would drop below valence 3,
a boundary vertex would leave the boundary (boundary vertices only collapse along boundary edges),
or, in ANY shape, a changed face turns by more than `acos(min_normal_cos)` (against itself before
the collapse and against the input vertex normals at its corners), loses (almost) all its
area, or gets a quality 4 sqrt(3) A / sum l^2 below `min_quality` and below that of the worst face
it replaces.

Crease guard (`max_dihedral_degrees`, off by default). The bending term of the shell energy is a
function of the signed dihedral angle (atan2), with its branch cut at +-pi: a hinge folded to
near pi in some shape, or folded opposite ways in two shapes, puts Newton next to a jump of the
energy. A hinge is a crease when, in some shape, the angle between its two face normals exceeds
the limit, or when its signed angle spreads over more than a half-turn across the shapes. A
collapse is refused when a hinge of the faces it rewrites is a crease made by it, or worse than
every crease among the hinges of the faces it replaces (compared shape by shape): the decimation
makes no crease and sharpens none; one the input has may stay (but see crease removal).

Crease removal (`remove_creases`, default on). The creases the input has are removed first:
collapses of a vertex at a crease go before all others, checked by the topology and area guards
and by the crease guard against the input's own bounds only (in every shape no hinge sharper than
the input's sharpest there, no spread wider than the input's widest): undoing a fold turns and
reshapes faces, which the flip, surface and quality guards would refuse, and may pass through a
sharper state in a shape that was smooth there. Captured skin folds through itself at joints
(hinges beyond 150 degrees, or spreading over more than a half-turn); a set without creases is
decimated in the guarded quadric order alone.

Why the guard is off by default: it lets some means of folded sets converge, but it keeps faces
at folds the later stages still trip over, and on sets without creases its coarse meshes made
the coupled mean Newton stage many times slower (docs/design.md and BENCHMARKS.md have the
figures).
"""

from __future__ import annotations

import heapq
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..errors import MeshError, ParameterError
from ..mesh.topology import Topology

#: Weight of the boundary-edge planes relative to the face planes (GH97 use a large penalty).
BOUNDARY_WEIGHT = 10.0


@dataclass(frozen=True, eq=False)
class Decimation:
    """Result of `decimate_groupwise`: coarse vertex c is input vertex `kept[c]` in every shape.

    kept          (m,) int64, ascending
    faces         (Fc, 3) int64 coarse faces on coarse vertex ids, oriented like the input
    fine_vertices M, the input vertex count
    fine_faces    (F, 3) int64 input faces
    collapses     number of half-edge collapses done (= M - m)
    max_cost      largest summed quadric error of a performed collapse
    target        the requested vertex count; `reached` says whether m <= target
    rejections    how many candidate collapses each guard refused (statistics)
    """

    kept: np.ndarray
    faces: np.ndarray
    fine_vertices: int
    fine_faces: np.ndarray
    collapses: int = 0
    max_cost: float = 0.0
    target: int = 0
    rejections: dict = field(default_factory=dict)

    @property
    def n_vertices(self) -> int:
        return int(self.kept.shape[0])

    @property
    def reached(self) -> bool:
        return self.n_vertices <= self.target

    @property
    def removed(self) -> np.ndarray:
        """(M - m,) ascending input ids of the vertices the decimation removed."""
        mask = np.ones(self.fine_vertices, dtype=bool)
        mask[self.kept] = False
        return np.flatnonzero(mask)

    def topology(self) -> Topology:
        """The coarse connectivity as a validated `Topology`."""
        return Topology.from_faces(self.faces, self.n_vertices)

    def restrict(self, shapes: np.ndarray) -> np.ndarray:
        """Fine shapes (..., M, 3) -> coarse shapes (..., m, 3): the kept vertices, unmoved."""
        shapes = np.asarray(shapes, dtype=np.float64)
        if shapes.ndim < 2 or shapes.shape[-2:] != (self.fine_vertices, 3):
            raise MeshError(
                f"restrict: expected shapes (..., {self.fine_vertices}, 3), got {shapes.shape}"
            )
        return shapes[..., self.kept, :]

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for the model file (inverse: `from_arrays`)."""
        return {
            "kept": self.kept,
            "faces": self.faces,
            "fine_vertices": np.asarray(self.fine_vertices, dtype=np.int64),
            "fine_faces": self.fine_faces,
            "collapses": np.asarray(self.collapses, dtype=np.int64),
            "max_cost": np.asarray(self.max_cost, dtype=np.float64),
            "target": np.asarray(self.target, dtype=np.int64),
        }

    @classmethod
    def from_arrays(cls, arrays) -> Decimation:
        """Rebuild from `to_arrays` output; checks the indices are consistent."""
        try:
            kept = np.asarray(arrays["kept"], dtype=np.int64)
            faces = np.asarray(arrays["faces"], dtype=np.int64)
            fine_vertices = int(arrays["fine_vertices"])
            fine_faces = np.asarray(arrays["fine_faces"], dtype=np.int64)
        except KeyError as exc:
            raise MeshError(f"decimation arrays lack {exc}") from exc
        if kept.ndim != 1 or np.any(np.diff(kept) <= 0) or kept.size == 0:
            raise MeshError("decimation: kept must be a non-empty ascending array of vertex ids")
        if kept[0] < 0 or kept[-1] >= fine_vertices:
            raise MeshError(f"decimation: kept ids must lie in [0, {fine_vertices})")
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= kept.size:
            raise MeshError("decimation: coarse faces must index the kept vertices")
        for arr in (kept, faces, fine_faces):
            arr.setflags(write=False)
        return cls(
            kept,
            faces,
            fine_vertices,
            fine_faces,
            int(arrays.get("collapses", fine_vertices - kept.size)),
            float(arrays.get("max_cost", 0.0)),
            int(arrays.get("target", kept.size)),
        )


def _identity(faces: np.ndarray, m: int, target: int) -> Decimation:
    kept = np.arange(m, dtype=np.int64)
    faces = np.array(faces, dtype=np.int64)
    for arr in (kept, faces):
        arr.setflags(write=False)
    return Decimation(kept, faces, m, faces, 0, 0.0, target, {})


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


def decimate_groupwise(
    shapes,
    faces,
    target_vertices: int = 1000,
    progress: Callable[[int, int], None] | None = None,
    *,
    min_normal_cos: float = 0.2,
    min_quality: float = 0.3,
    max_dihedral_degrees: float | None = None,
    remove_creases: bool = True,
) -> Decimation:
    """Decimate n corresponding meshes (n, M, 3) on one face array (F, 3) to `target_vertices`.

    Half-edge collapses u -> v by increasing summed quadric error sum_s (Q_u^s + Q_v^s)(x_v^s)
    (Garland-Heckbert, area-weighted, summed over the set; heap with lazy invalidation), the same
    collapses for every shape. target >= M returns the identity; a target that no admissible
    collapse sequence reaches stops at the smallest count reached, with a warning, and
    `result.reached` False. `progress(done, total)` is called as collapses proceed.

    min_normal_cos, min_quality: the flip/surface and quality guards (module docstring).
    max_dihedral_degrees: the crease guard's limit in (0, 180), in degrees between the face
        normals (180 minus the interior angle); None (the default) turns the guard and the
        crease removal off.
        By induction, every shape's sharpest coarse hinge stays below max(limit, that shape's
        sharpest input hinge).
    remove_creases: collapse the vertices at input creases first (module docstring); rejection
        counts go to `result.rejections["crease"]`.
    """
    X = np.asarray(shapes, dtype=np.float64)
    if X.ndim == 2:
        X = X[None]
    if X.ndim != 3 or X.shape[2] != 3 or X.shape[0] < 1:
        raise MeshError(f"shapes must be an (n, M, 3) array, got shape {np.shape(shapes)}")
    if not np.all(np.isfinite(X)):
        raise MeshError("shapes contain NaN or inf")
    M = X.shape[1]
    topology = Topology.from_faces(faces, M)
    if isinstance(target_vertices, bool) or int(target_vertices) != target_vertices:
        raise ParameterError(f"target_vertices must be an integer, got {target_vertices!r}")
    target = int(target_vertices)
    if target < 4:
        raise ParameterError(f"target_vertices must be >= 4, got {target}")
    if not (-1.0 < min_normal_cos < 1.0):
        raise ParameterError(f"min_normal_cos must lie in (-1, 1), got {min_normal_cos}")
    if not (0.0 <= min_quality < 1.0):
        raise ParameterError(f"min_quality must lie in [0, 1), got {min_quality}")
    if max_dihedral_degrees is not None and not (0.0 < max_dihedral_degrees < 180.0):
        raise ParameterError(
            f"max_dihedral_degrees must lie in (0, 180) or be None, got {max_dihedral_degrees}"
        )
    # cos of the largest angle between the normals of two faces at a hinge (None: no guard)
    crease_cos = None if max_dihedral_degrees is None else np.cos(np.radians(max_dihedral_degrees))
    if target >= M:
        return _identity(topology.faces, M, target)

    F = np.array(topology.faces, dtype=np.int64)
    Xt = np.ascontiguousarray(X.transpose(1, 0, 2))  # (M, n, 3): a vertex's positions together
    Q = _initial_quadrics(Xt, F, topology.boundary_edges)
    diag2 = float(np.max(np.sum(np.ptp(X, axis=1) ** 2, axis=-1)))
    area_eps = 1e-12 * diag2
    VN = _vertex_normals(Xt, F)

    face_alive = np.ones(F.shape[0], dtype=bool)
    vfaces: list[set[int]] = [set() for _ in range(M)]
    for f, (a, b, c) in enumerate(F.tolist()):
        vfaces[a].add(f)
        vfaces[b].add(f)
        vfaces[c].add(f)
    # Directed edge (a, b) -> the face holding it (a manifold oriented mesh has at most one):
    # the crease guard finds the face across an edge here.
    half = {(a, b): f for f, row in enumerate(F.tolist()) for a, b in _directed(row)}
    alive = np.ones(M, dtype=bool)
    on_boundary = np.zeros(M, dtype=bool)
    bnb: dict[int, set[int]] = {}  # boundary neighbours of each boundary vertex
    for a, b in topology.boundary_edges.tolist():
        on_boundary[a] = on_boundary[b] = True
        bnb.setdefault(a, set()).add(b)
        bnb.setdefault(b, set()).add(a)
    stamp = np.zeros(M, dtype=np.int64)
    rejections = {
        "link": 0,
        "valence": 0,
        "boundary": 0,
        "flip": 0,
        "surface": 0,
        "area": 0,
        "quality": 0,
        "crease": 0,
    }

    def neighbours(a: int) -> set[int]:
        out: set[int] = set()
        for f in vfaces[a]:
            out.update(F[f].tolist())
        out.discard(a)
        return out

    def costs(U: np.ndarray, V: np.ndarray) -> np.ndarray:
        h = np.concatenate([Xt[V], np.ones(Xt[V].shape[:-1] + (1,))], axis=-1)  # (K, n, 4)
        return np.einsum("kni,knij,knj->k", h, Q[U] + Q[V], h)

    def push(pairs) -> None:
        if not pairs:
            return
        U = np.fromiter((p[0] for p in pairs), dtype=np.int64, count=len(pairs))
        V = np.fromiter((p[1] for p in pairs), dtype=np.int64, count=len(pairs))
        c = costs(U, V)
        su, sv, tier = stamp[U], stamp[V], np.where(at_crease[U], 0, 1)
        for k in range(len(pairs)):
            heapq.heappush(
                heap, (int(tier[k]), float(c[k]), int(U[k]), int(V[k]), int(su[k]), int(sv[k]))
            )

    def admissible(u: int, v: int) -> tuple[bool, list[int], list[int]]:
        """Whether u -> v may collapse; returns the faces it removes and those it rewrites."""
        shared, moved = [], []
        for f in vfaces[u]:
            (shared if v in F[f] else moved).append(f)
        if not shared:
            return False, shared, moved
        boundary_edge = on_boundary[u] and v in bnb.get(u, ())
        if on_boundary[u] and not boundary_edge:
            rejections["boundary"] += 1
            return False, shared, moved
        if on_boundary[u] and on_boundary[v] and not boundary_edge:
            rejections["boundary"] += 1
            return False, shared, moved
        if not on_boundary[u] and on_boundary[v] and len(shared) != 2:
            rejections["boundary"] += 1
            return False, shared, moved
        opposite = set()
        for f in shared:
            opposite.update(F[f].tolist())
        opposite -= {u, v}
        nu, nv = neighbours(u), neighbours(v)
        if (nu & nv) != opposite:
            rejections["link"] += 1
            return False, shared, moved
        if len(nu | nv) - 2 < 3 or any(
            len(vfaces[w]) - 1 < (2 if on_boundary[w] else 3) for w in opposite
        ):
            rejections["valence"] += 1
            return False, shared, moved
        if on_boundary[u] and len(bnb[u] | bnb[v]) - 2 < 2:
            rejections["boundary"] += 1  # the boundary loop would shrink below a triangle
            return False, shared, moved
        if not moved:
            return True, shared, moved
        old = F[moved]  # (k, 3)
        new = np.where(old == u, v, old)
        p_old = Xt[old].transpose(2, 0, 1, 3)  # (n, k, 3, 3)
        p_new = Xt[new].transpose(2, 0, 1, 3)
        n_old, a_old, q_old = _quality(p_old)
        n_new, a_new, q_new = _quality(p_new)
        if np.any(a_new <= area_eps):
            rejections["area"] += 1
            return False, shared, moved
        # u at a crease (see `creases`), with `remove_creases`: undoing a fold turns and
        # reshapes faces, so the flip, surface and quality guards are waived; the area guard
        # holds, and the crease guard against the input's own bounds: in every shape no hinge
        # sharper than the input's sharpest there, no spread wider than the input's widest.
        if remove_creases and at_crease[u]:
            if is_crease(region(shared + moved)):
                refuse, sharp = creases(shared, moved, new, n_new, a_new, input_bound)
                if refuse:
                    rejections["crease"] += 1
                    return False, shared, moved
                made_sharp.update(sharp)
                return True, shared, moved
        cosines = np.sum(n_old * n_new, axis=-1) / (4.0 * a_old * a_new)
        if np.any(cosines < min_normal_cos):
            rejections["flip"] += 1
            return False, shared, moved
        # Against the input surface too: steps that each turn a face a little must not add up
        # to a flip. The corners are input vertices, whose input normals are at hand.
        corner = VN[new].transpose(2, 0, 1, 3)  # (n, k, 3, 3)
        surface = np.sum(n_new[:, :, None, :] * corner, axis=-1) / (2.0 * a_new[..., None])
        if np.any(surface < min_normal_cos):
            rejections["surface"] += 1
            return False, shared, moved
        worst_old = np.min(q_old, axis=1, keepdims=True)
        if np.any(q_new < np.minimum(min_quality, worst_old)):
            rejections["quality"] += 1
            return False, shared, moved
        if crease_cos is not None:
            refuse, sharp = creases(shared, moved, new, n_new, a_new)
            if refuse:
                rejections["crease"] += 1
                return False, shared, moved
            made_sharp.update(sharp)
        return True, shared, moved

    def star_hinges(star: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """The hinges on the edges of the faces `star` (current mesh): face pairs (h, 2), the
        first face holding the edge as a -> b, and those edges (h, 2)."""
        in_star = set(star)
        pairs, edges = [], []
        for f in star:
            row = F[f].tolist()
            for a, b in _directed(row):
                g = half.get((b, a))
                if g is not None and (g not in in_star or g > f):
                    pairs.append((f, g))
                    edges.append((a, b))
        return (
            np.array(pairs, dtype=np.int64).reshape(-1, 2),
            np.array(edges, dtype=np.int64).reshape(-1, 2),
        )

    def unit_normals(rows: np.ndarray) -> np.ndarray:
        """(n, k, 3) unit normals of the faces `rows` (k, 3) in every shape."""
        nrm, area, _ = _quality(Xt[rows].transpose(2, 0, 1, 3))
        return nrm / np.maximum(2.0 * area, 1e-300)[..., None]

    def hinge_state(nf, ng, edges) -> tuple[np.ndarray, float]:
        """Summary of hinges with unit face normals nf, ng (n, h, 3), nf's face holding the edge
        `edges` (h, 2) as a -> b: (per shape the least cosine of the angle between the normals
        (n,), the largest spread over the shapes of a hinge's signed dihedral angle)."""
        cos = np.sum(nf * ng, axis=-1)
        e = (Xt[edges[:, 1]] - Xt[edges[:, 0]]).transpose(1, 0, 2)  # (n, h, 3)
        sin = np.sum(_cross(nf, ng) * e, axis=-1) / np.maximum(np.linalg.norm(e, axis=-1), 1e-300)
        theta = np.arctan2(sin, cos)
        return np.min(cos, axis=1), float(np.max(np.ptp(theta, axis=0)))

    def region(star: list[int]) -> tuple[np.ndarray, float]:
        """`hinge_state` of the hinges on the edges of the faces `star`; no hinge: no crease."""
        pairs, edges = star_hinges(star)
        if not pairs.size:
            return np.ones(X.shape[0]), 0.0
        ids, inv = np.unique(pairs, return_inverse=True)
        un = unit_normals(F[ids])
        inv = inv.reshape(pairs.shape)
        return hinge_state(un[:, inv[:, 0]], un[:, inv[:, 1]], edges)

    def is_crease(state) -> bool:
        return bool(np.any(state[0] < crease_cos)) or state[1] > np.pi

    def creases(shared, moved, new, n_new, a_new, before=None) -> tuple[bool, set[int]]:
        """The crease guard for the collapse u -> v that removes the faces `shared` and rewrites
        `moved` (rows `new`, normals*2A `n_new`, areas `a_new` in every shape). Returns (refuse,
        the vertices of the hinges that are creases after it). `before`: the `hinge_state` to
        compare with (default: that of the faces at u, as below).

        A hinge is a crease when, in some shape, the angle between the normals of its two faces
        exceeds `max_dihedral_degrees`, or when its signed dihedral angle spreads over more
        than a half-turn across the shapes (two shapes fold it opposite ways by more than 180
        degrees together: the bending term, a function of the signed angle, then has its
        branch cut between them). After: the hinges on the edges of the rewritten faces;
        before: those on the edges of all faces at u. Refused when, in some shape s, the least
        cosine after is below the limit's and below the least cosine before, or when the
        largest spread after exceeds a half-turn and the largest before: a new crease, or a
        crease made worse. A crease the input already has may stay, move or be smoothed away.
        """
        new_rows = new.tolist()
        local = {}
        for k, row in enumerate(new_rows):
            for a, b in _directed(row):
                local[(a, b)] = k
        gone = set(shared) | set(moved)
        ia, ib_local, ib_face, edges = [], [], [], []
        for k, row in enumerate(new_rows):
            for a, b in _directed(row):
                j = local.get((b, a))
                if j is not None:
                    if j > k:
                        ia.append(k), ib_local.append(j), ib_face.append(-1), edges.append((a, b))
                    continue
                g = half.get((b, a))
                if g is None or g in gone:
                    continue  # a boundary edge
                ia.append(k), ib_local.append(-1), ib_face.append(g), edges.append((a, b))
        if not ia:
            return False, set()
        ia, ib_local, ib_face = np.array(ia), np.array(ib_local), np.array(ib_face)
        nn = n_new / (2.0 * a_new[..., None])  # (n, k, 3) unit normals of the rewritten faces
        other = np.empty((nn.shape[0], ia.size, 3))
        is_local = ib_local >= 0
        other[:, is_local] = nn[:, ib_local[is_local]]
        if not np.all(is_local):
            other[:, ~is_local] = unit_normals(F[ib_face[~is_local]])
        after = hinge_state(nn[:, ia], other, np.array(edges, dtype=np.int64))
        if not is_crease(after):
            return False, set()
        if before is None:
            before = region(list(gone))
        c_new, r_new = after
        c_old, r_old = before
        if np.any((c_new < crease_cos) & (c_new < c_old)) or (r_new > np.pi and r_new > r_old):
            return True, set()
        # Accepted with a crease among its hinges: their vertices are at a crease now.
        sharp = set()
        for k in set(ia.tolist()) | {int(j) for j in ib_local[is_local]}:
            sharp.update(new_rows[k])
        for g in ib_face[~is_local].tolist():
            sharp.update(F[g].tolist())
        return False, sharp

    # Vertices at an input crease (a hinge beyond the limit in some shape): with `remove_creases`
    # their collapses come before all others (tier 0), so the creases the input has are
    # smoothed away where the guards allow it.
    at_crease = np.zeros(M, dtype=bool)
    made_sharp: set[int] = set()
    input_bound = None  # the input's hinge_state: the bound of the removal collapses
    if crease_cos is not None and remove_creases and topology.hinges.size:
        nrm = unit_normals(F)  # (n, F, 3)
        hf, hinges = topology.hinge_faces, topology.hinges
        nf, ng = nrm[:, hf[:, 0]], nrm[:, hf[:, 1]]  # face 0 holds the edge i -> j
        cos = np.sum(nf * ng, axis=-1)
        e = (Xt[hinges[:, 1]] - Xt[hinges[:, 0]]).transpose(1, 0, 2)
        theta = np.arctan2(np.sum(_cross(nf, ng) * e, axis=-1) / np.linalg.norm(e, axis=-1), cos)
        crease = np.any(cos < crease_cos, axis=0) | (np.ptp(theta, axis=0) > np.pi)
        input_bound = (np.min(cos, axis=1), float(np.max(np.ptp(theta, axis=0))))
        at_crease[hinges[crease].ravel()] = True
    edges = topology.edges
    heap: list = []
    c0 = costs(np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])
    E = edges.shape[0]
    tier0 = np.where(at_crease[np.r_[edges[:, 0], edges[:, 1]]], 0, 1).tolist()
    heap = [
        (tier0[k], float(c0[k]), int(a), int(b), 0, 0)
        for k, (a, b) in enumerate(
            zip(
                np.r_[edges[:, 0], edges[:, 1]].tolist(),
                np.r_[edges[:, 1], edges[:, 0]].tolist(),
                strict=True,
            )
        )
    ]
    assert len(heap) == 2 * E
    heapq.heapify(heap)

    rejected_at: dict[int, set[tuple[int, int]]] = {}  # refused pairs, by both endpoints
    n_alive, done, total, max_cost = M, 0, M - target, 0.0
    while n_alive > target and heap:
        tier, cost, u, v, su, sv = heapq.heappop(heap)
        if not (alive[u] and alive[v]) or stamp[u] != su or stamp[v] != sv:
            continue
        if tier == 0 and not (at_crease[u] and is_crease(region(list(vfaces[u])))):
            at_crease[u] = False  # its crease is gone: back to the quadric order
            heapq.heappush(heap, (1, cost, u, v, su, sv))
            continue
        made_sharp.clear()
        ok, shared, moved = admissible(u, v)
        if not ok:
            rejected_at.setdefault(u, set()).add((u, v))
            rejected_at.setdefault(v, set()).add((u, v))
            continue
        # Collapse u -> v: drop the faces on the edge, rewrite u's other faces to v.
        for f in shared:
            face_alive[f] = False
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
        alive[u] = False
        Q[v] += Q[u]
        if on_boundary[u]:
            (w,) = bnb.pop(u) - {v}
            bnb[v].discard(u)
            bnb[v].add(w)
            bnb[w].discard(u)
            bnb[w].add(v)
        n_alive -= 1
        done += 1
        max_cost = max(max_cost, cost)
        # Only costs with v in them changed (Q_v did): those entries go stale. Elsewhere the
        # heap entries stay valid (admissibility is checked when popped); what may have become
        # admissible are the refused pairs at a vertex whose faces changed.
        ring = neighbours(v)
        stamp[v] += 1
        pairs = {(v, w) for w in ring} | {(w, v) for w in ring}
        if remove_creases:
            for w in made_sharp:  # a crease moved here: these vertices go first now
                if alive[w] and not at_crease[w]:
                    at_crease[w] = True
                    pairs.update((w, x) for x in neighbours(w))
        for a in ring | {v, u}:
            for pair in rejected_at.pop(a, ()):
                if alive[pair[0]] and alive[pair[1]]:
                    pairs.add(pair)
        push(list(pairs))
        if progress is not None and (done % 256 == 0 or n_alive <= target):
            progress(done, total)

    if n_alive > target:
        warnings.warn(
            f"decimate_groupwise: stopped at {n_alive} vertices, no admissible collapse left to "
            f"reach the target {target}",
            RuntimeWarning,
            stacklevel=2,
        )
        if progress is not None:
            progress(done, total)
    kept = np.flatnonzero(alive).astype(np.int64)
    index = np.full(M, -1, dtype=np.int64)
    index[kept] = np.arange(kept.size)
    coarse = index[F[face_alive]]
    if np.any(coarse < 0):  # an internal invariant: a live face on a removed vertex
        raise MeshError("decimation produced a face on a removed vertex (internal error)")
    Topology.from_faces(coarse, kept.size)  # manifold, oriented, no isolated vertex
    fine = np.array(topology.faces, dtype=np.int64)
    for arr in (kept, coarse, fine):
        arr.setflags(write=False)
    return Decimation(kept, coarse, M, fine, done, float(max_cost), target, rejections)
