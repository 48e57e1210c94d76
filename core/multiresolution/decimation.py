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

The mesh being rewritten is a `CollapseState` (`collapse_state.py`); whether a collapse may happen
is decided guard by guard by `CollapseGuards` (`collapse_guards.py`); `decimate_groupwise` keeps
the heap of candidate collapses and applies them.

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

Small-face removal (`min_face_area`, default 5 %). The quadric order keeps faces where the
input has fine detail, and the guards keep some next to folds; on captured animal poses the
coarse mesh then has faces a few hundredths of a percent of the median area or less, in every
shape. Such a face resists being crushed only by its membrane energy, which scales with its area,
while the bending terms on its hinges do not shrink with it (|e|^2 / area stays of order one), so
where the shapes bend a region opposite ways the elastic solves crush it and Newton creeps. After
the quadric order, faces below the fraction of the median face area in every shape are collapsed,
smallest first, each by the cheapest collapse of one of its edges that passes the topology, area,
flip and crease guards (the surface and quality guards are waived: next to a face that small the
input normals say little). The coarse mesh may then have fewer vertices than the target.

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
from .collapse_guards import CollapseGuards
from .collapse_state import CollapseState, _quality

#: Faces below this fraction of the median face area in every shape are collapsed at the end.
SMALL_FACE_AREA = 0.05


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
    small_faces   how many of the collapses removed small faces (`min_face_area`)
    """

    kept: np.ndarray
    faces: np.ndarray
    fine_vertices: int
    fine_faces: np.ndarray
    collapses: int = 0
    max_cost: float = 0.0
    target: int = 0
    rejections: dict = field(default_factory=dict)
    small_faces: int = 0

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


def _remove_small_faces(state: CollapseState, guards: CollapseGuards, fraction: float) -> int:
    """Collapse faces whose area is below `fraction` of the median in every shape, smallest
    first, each by the cheapest admissible collapse of one of its edges (`CollapseGuards.flip`),
    until none is left or none can go; returns the number of collapses."""
    guards.removing_small = True
    removed = 0
    try:
        while True:
            live = np.flatnonzero(state.face_alive)
            _, area, _ = _quality(state.Xt[state.F[live]].transpose(2, 0, 1, 3))  # (n, k)
            median = np.median(area, axis=1)
            relative = np.max(area / median[:, None], axis=0)
            small = live[np.argsort(relative)][: np.count_nonzero(relative < fraction)]
            before = removed
            for f in small.tolist():
                if not state.face_alive[f]:
                    continue
                _, a_f, _ = _quality(state.Xt[state.F[f]].transpose(1, 0, 2))
                if np.max(a_f / median) >= fraction:
                    continue  # grown by an earlier collapse of this pass
                row = state.F[f].tolist()
                U = np.array([row[0], row[1], row[1], row[2], row[2], row[0]], dtype=np.int64)
                V = np.array([row[1], row[0], row[2], row[1], row[0], row[2]], dtype=np.int64)
                for k in np.argsort(state.costs(U, V)).tolist():
                    u, v = int(U[k]), int(V[k])
                    ok, shared, moved = guards.admissible(u, v)
                    if ok:
                        state.collapse(u, v, shared, moved)
                        removed += 1
                        break
            if removed == before:
                return removed
    finally:
        guards.removing_small = False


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
    min_face_area: float = SMALL_FACE_AREA,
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
    min_face_area: after the quadric order, faces whose area is below this fraction of the
        coarse mesh's median face area in every shape are collapsed (small-face removal, module
        docstring; 0 turns it off). The result may then have fewer vertices than the target.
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
    if not (0.0 <= min_face_area < 1.0):
        raise ParameterError(f"min_face_area must lie in [0, 1), got {min_face_area}")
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

    state = CollapseState(X, topology)
    guards = CollapseGuards(state, min_normal_cos, min_quality, crease_cos, remove_creases)
    guards.mark_input_creases(topology)
    at_crease, alive, stamp = guards.at_crease, state.alive, state.stamp

    def push(pairs) -> None:
        if not pairs:
            return
        U = np.fromiter((p[0] for p in pairs), dtype=np.int64, count=len(pairs))
        V = np.fromiter((p[1] for p in pairs), dtype=np.int64, count=len(pairs))
        c = state.costs(U, V)
        su, sv, tier = stamp[U], stamp[V], np.where(at_crease[U], 0, 1)
        for k in range(len(pairs)):
            heapq.heappush(
                heap, (int(tier[k]), float(c[k]), int(U[k]), int(V[k]), int(su[k]), int(sv[k]))
            )

    # Collapses by (tier, cost): tier 0 the vertices at a crease (with `remove_creases`), then
    # the quadric order; an entry is stale when a stamp moved on since it was pushed.
    edges = topology.edges
    U0, V0 = np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]]
    c0 = state.costs(U0, V0)
    tier0 = np.where(at_crease[U0], 0, 1).tolist()
    heap = [
        (tier0[k], float(c0[k]), int(a), int(b), 0, 0)
        for k, (a, b) in enumerate(zip(U0.tolist(), V0.tolist(), strict=True))
    ]
    heapq.heapify(heap)

    rejected_at: dict[int, set[tuple[int, int]]] = {}  # refused pairs, by both endpoints
    n_alive, done, total, max_cost = M, 0, M - target, 0.0
    while n_alive > target and heap:
        tier, cost, u, v, su, sv = heapq.heappop(heap)
        if not (alive[u] and alive[v]) or stamp[u] != su or stamp[v] != sv:
            continue
        if tier == 0 and not (
            at_crease[u] and guards.is_crease(state.region(list(state.vfaces[u])))
        ):
            at_crease[u] = False  # its crease is gone: back to the quadric order
            heapq.heappush(heap, (1, cost, u, v, su, sv))
            continue
        guards.made_sharp.clear()
        ok, shared, moved = guards.admissible(u, v)
        if not ok:
            rejected_at.setdefault(u, set()).add((u, v))
            rejected_at.setdefault(v, set()).add((u, v))
            continue
        state.collapse(u, v, shared, moved)
        n_alive -= 1
        done += 1
        max_cost = max(max_cost, cost)
        # Only costs with v in them changed (Q_v did): those entries go stale. Elsewhere the
        # heap entries stay valid (admissibility is checked when popped); what may have become
        # admissible are the refused pairs at a vertex whose faces changed.
        ring = state.neighbours(v)
        stamp[v] += 1
        pairs = {(v, w) for w in ring} | {(w, v) for w in ring}
        if remove_creases:
            for w in guards.made_sharp:  # a crease moved here: these vertices go first now
                if alive[w] and not at_crease[w]:
                    at_crease[w] = True
                    pairs.update((w, x) for x in state.neighbours(w))
        for a in ring | {v, u}:
            for pair in rejected_at.pop(a, ()):
                if alive[pair[0]] and alive[pair[1]]:
                    pairs.add(pair)
        push(list(pairs))
        if progress is not None and (done % 256 == 0 or n_alive <= target):
            progress(done, total)

    small = _remove_small_faces(state, guards, min_face_area) if min_face_area > 0 else 0
    n_alive -= small
    done += small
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
    coarse = index[state.F[state.face_alive]]
    if np.any(coarse < 0):  # an internal invariant: a live face on a removed vertex
        raise MeshError("decimation produced a face on a removed vertex (internal error)")
    Topology.from_faces(coarse, kept.size)  # manifold, oriented, no isolated vertex
    fine = np.array(topology.faces, dtype=np.int64)
    for arr in (kept, coarse, fine):
        arr.setflags(write=False)
    return Decimation(
        kept, coarse, M, fine, done, float(max_cost), target, guards.rejections, small
    )
