"""Whether a half-edge collapse u -> v of the groupwise decimation is admissible, guard by guard.

Each guard refuses a collapse for one reason and counts it under that name (`rejections`):
- topology: `boundary` (a boundary vertex moves only along its boundary edge, an interior edge
  does not join two boundary vertices, the boundary loop keeps three vertices), `link` (the link
  condition: u and v share exactly the neighbours across the faces on the edge), `valence`
  (no vertex left with fewer than three faces, two on the boundary);
- geometry, in every shape: `area` (no rewritten face loses almost all its area), `flip` (none
  turns by more than acos(min_normal_cos) against itself), `surface` (nor against the input
  vertex normals at its corners), `quality` (none below min_quality and below the worst face it
  replaces);
- `crease`: no new or sharper crease (the module docstring of `decimation.py`).
At a vertex of an input crease being removed, the flip, surface and quality guards are waived
and the crease guard holds against the input's own bounds.
"""

from __future__ import annotations

import numpy as np

from .collapse_state import CollapseState, _cross, _directed, _quality

GUARDS = ("link", "valence", "boundary", "flip", "surface", "area", "quality", "crease")


class CollapseGuards:
    """The guards of one decimation: its state, their limits (crease_cos None: no crease
    guard), the vertices at a crease (`at_crease`, collapsed first with `remove_creases`) and the
    input's own hinge state (`input_bound`, the bound of those collapses)."""

    def __init__(
        self,
        state: CollapseState,
        min_normal_cos: float,
        min_quality: float,
        crease_cos: float | None,
        remove_creases: bool,
    ):
        self.state = state
        self.min_normal_cos, self.min_quality = min_normal_cos, min_quality
        self.crease_cos, self.remove_creases = crease_cos, remove_creases
        self.rejections = dict.fromkeys(GUARDS, 0)
        self.at_crease = np.zeros(state.M, dtype=bool)
        self.made_sharp: set[int] = set()  # vertices at a crease after the last admitted collapse
        self.removing_small = False  # the pass that removes small faces (`flip`)
        self.input_bound = None

    def refuse(self, guard: str) -> bool:
        self.rejections[guard] += 1
        return False

    def is_crease(self, hinge_state) -> bool:
        return bool(np.any(hinge_state[0] < self.crease_cos)) or hinge_state[1] > np.pi

    def topology(self, u: int, v: int, shared: list[int]) -> bool:
        """The boundary, link and valence guards."""
        st = self.state
        on_boundary, bnb, vfaces = st.on_boundary, st.bnb, st.vfaces
        boundary_edge = on_boundary[u] and v in bnb.get(u, ())
        if on_boundary[u] and not boundary_edge:
            return self.refuse("boundary")
        if on_boundary[u] and on_boundary[v] and not boundary_edge:
            return self.refuse("boundary")
        if not on_boundary[u] and on_boundary[v] and len(shared) != 2:
            return self.refuse("boundary")
        opposite = set()
        for f in shared:
            opposite.update(st.F[f].tolist())
        opposite -= {u, v}
        nu, nv = st.neighbours(u), st.neighbours(v)
        if (nu & nv) != opposite:
            return self.refuse("link")
        if len(nu | nv) - 2 < 3 or any(
            len(vfaces[w]) - 1 < (2 if on_boundary[w] else 3) for w in opposite
        ):
            return self.refuse("valence")
        if on_boundary[u] and len(bnb[u] | bnb[v]) - 2 < 2:
            return self.refuse("boundary")  # the boundary loop would shrink below a triangle
        return True

    def geometry(self, old, new, n_old, a_old, q_old, n_new, a_new, q_new) -> bool:
        """The flip, surface and quality guards on the rewritten faces (rows old -> new)."""
        if not self.flip(n_old, a_old, n_new, a_new):
            return False
        # Against the input surface too: steps that each turn a face a little must not add up
        # to a flip. The corners are input vertices, whose input normals are at hand.
        corner = self.state.VN[new].transpose(2, 0, 1, 3)  # (n, k, 3, 3)
        surface = np.sum(n_new[:, :, None, :] * corner, axis=-1) / (2.0 * a_new[..., None])
        if np.any(surface < self.min_normal_cos):
            return self.refuse("surface")
        worst_old = np.min(q_old, axis=1, keepdims=True)
        if np.any(q_new < np.minimum(self.min_quality, worst_old)):
            return self.refuse("quality")
        return True

    def admissible(self, u: int, v: int) -> tuple[bool, list[int], list[int]]:
        """Whether u -> v may collapse; returns the faces it removes and those it rewrites."""
        st = self.state
        shared, moved = st.faces_at(u, v)
        if not shared or not self.topology(u, v, shared):
            return False, shared, moved
        if not moved:
            return True, shared, moved
        old = st.F[moved]  # (k, 3)
        new = np.where(old == u, v, old)
        n_old, a_old, q_old = _quality(st.Xt[old].transpose(2, 0, 1, 3))  # (n, k, ...)
        n_new, a_new, q_new = _quality(st.Xt[new].transpose(2, 0, 1, 3))
        if np.any(a_new <= st.area_eps):
            return self.refuse("area"), shared, moved
        if self.removing_small:
            # removing a small face: the surface and quality guards are waived (`flip`)
            ok = self.flip(n_old, a_old, n_new, a_new) and self.crease(
                shared, moved, new, n_new, a_new
            )
            return ok, shared, moved
        # u at a crease, with `remove_creases`: undoing a fold turns and reshapes faces, so the
        # flip, surface and quality guards are waived; the area guard holds, and the crease
        # guard against the input's own bounds.
        if self.remove_creases and self.at_crease[u]:
            if self.is_crease(st.region(shared + moved)):
                refuse, sharp = self.creases(shared, moved, new, n_new, a_new, self.input_bound)
                if refuse:
                    return self.refuse("crease"), shared, moved
                self.made_sharp.update(sharp)
                return True, shared, moved
        if not self.geometry(old, new, n_old, a_old, q_old, n_new, a_new, q_new):
            return False, shared, moved
        return self.crease(shared, moved, new, n_new, a_new), shared, moved

    def flip(self, n_old, a_old, n_new, a_new) -> bool:
        """The flip guard: no rewritten face turns by more than acos(min_normal_cos) against
        itself. The only geometric guard besides the area's while `removing_small`: next to a
        face much smaller than its neighbours the input vertex normals (the surface guard) say
        little, and the face removed is the worst for the elastic solves (quality guard)."""
        cosines = np.sum(n_old * n_new, axis=-1) / (4.0 * a_old * a_new)
        return bool(np.all(cosines >= self.min_normal_cos)) or self.refuse("flip")

    def crease(self, shared, moved, new, n_new, a_new) -> bool:
        """The crease guard where it is on (`creases`), noting the vertices left at a crease."""
        if self.crease_cos is None:
            return True
        refuse, sharp = self.creases(shared, moved, new, n_new, a_new)
        if refuse:
            return self.refuse("crease")
        self.made_sharp.update(sharp)
        return True

    def creases(self, shared, moved, new, n_new, a_new, before=None) -> tuple[bool, set[int]]:
        """The crease guard for the collapse u -> v that removes the faces `shared` and rewrites
        `moved` (rows `new`, normals*2A `n_new`, areas `a_new` in every shape). Returns (refuse,
        the vertices of the hinges that are creases after it). `before`: the hinge state to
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
        st = self.state
        F, half = st.F, st.half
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
            other[:, ~is_local] = st.unit_normals(F[ib_face[~is_local]])
        after = st.hinge_state(nn[:, ia], other, np.array(edges, dtype=np.int64))
        if not self.is_crease(after):
            return False, set()
        if before is None:
            before = st.region(list(gone))
        c_new, r_new = after
        c_old, r_old = before
        crease_cos = self.crease_cos
        if np.any((c_new < crease_cos) & (c_new < c_old)) or (r_new > np.pi and r_new > r_old):
            return True, set()
        # Accepted with a crease among its hinges: their vertices are at a crease now.
        sharp = set()
        for k in set(ia.tolist()) | {int(j) for j in ib_local[is_local]}:
            sharp.update(new_rows[k])
        for g in ib_face[~is_local].tolist():
            sharp.update(F[g].tolist())
        return False, sharp

    def mark_input_creases(self, topology) -> None:
        """Vertices at an input crease (a hinge beyond the limit in some shape) go first
        (`remove_creases`), so the creases the input has are smoothed away where the guards allow
        it; the input's hinge state bounds those collapses."""
        st = self.state
        if self.crease_cos is None or not self.remove_creases or not topology.hinges.size:
            return
        nrm = st.unit_normals(st.F)  # (n, F, 3)
        hf, hinges = topology.hinge_faces, topology.hinges
        nf, ng = nrm[:, hf[:, 0]], nrm[:, hf[:, 1]]  # face 0 holds the edge i -> j
        cos = np.sum(nf * ng, axis=-1)
        Xt = st.Xt
        e = (Xt[hinges[:, 1]] - Xt[hinges[:, 0]]).transpose(1, 0, 2)
        theta = np.arctan2(np.sum(_cross(nf, ng) * e, axis=-1) / np.linalg.norm(e, axis=-1), cos)
        crease = np.any(cos < self.crease_cos, axis=0) | (np.ptp(theta, axis=0) > np.pi)
        self.input_bound = (np.min(cos, axis=1), float(np.max(np.ptp(theta, axis=0))))
        self.at_crease[hinges[crease].ravel()] = True
