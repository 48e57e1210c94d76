"""The guards of the groupwise decimation, one by one (`collapse_guards.py`), on small meshes built
in memory: each refuses the collapse it exists for, counts it under its name, and lets an
ordinary collapse through."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import grid_faces
from shellpga.core import Topology
from shellpga.core.multiresolution.collapse_guards import GUARDS, CollapseGuards
from shellpga.core.multiresolution.collapse_state import CollapseState

N = 5  # a 5 x 5 vertex grid; vertex 12 is the centre, 0 a corner, 2 on the lower edge


def grid(n: int = N, shapes: int = 2) -> tuple[np.ndarray, Topology]:
    """A flat n x n grid in the unit square, as `shapes` copies (n, M, 3)."""
    x, y = np.meshgrid(np.linspace(0.0, 1.0, n), np.linspace(0.0, 1.0, n), indexing="ij")
    flat = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    faces = grid_faces(n)
    return np.stack([flat] * shapes), Topology.from_faces(faces, n * n)


def guards_on(X, topology, crease_cos=None) -> CollapseGuards:
    return CollapseGuards(CollapseState(X, topology), 0.2, 0.3, crease_cos, True)


def refused_by(guards: CollapseGuards, u: int, v: int) -> str | None:
    before = dict(guards.rejections)
    ok, _, _ = guards.admissible(u, v)
    grew = [g for g in GUARDS if guards.rejections[g] > before[g]]
    assert len(grew) == (0 if ok else 1), grew
    return None if ok else grew[0]


def an_edge(topology: Topology, u: int) -> int:
    """A neighbour of u across an interior edge."""
    for a, b in topology.edges.tolist():
        if u in (a, b):
            w = b if a == u else a
            if w not in topology.boundary_edges:
                return w
    raise AssertionError(u)


def test_an_interior_collapse_on_a_flat_grid_passes_every_guard():
    X, top = grid()
    guards = guards_on(X, top)
    assert refused_by(guards, 12, 13) is None  # the centre onto its neighbour


def test_a_boundary_vertex_moves_only_along_its_boundary():
    X, top = grid()
    guards = guards_on(X, top)
    assert refused_by(guards, 2, 7) == "boundary"  # lower edge, inward
    assert refused_by(guards, 2, 3) is None  # along the edge


def test_a_tetrahedron_refuses_by_valence():
    X = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]], dtype=np.float64)
    top = Topology.from_faces(np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]), 4)
    assert refused_by(guards_on(X, top), 0, 1) == "valence"


def test_the_link_condition():
    """A triangular bipyramid: two equator vertices share the other equator vertex as a
    neighbour without a face on the three, so collapsing them would pinch the surface."""
    N, S, a, b, c = 0, 1, 2, 3, 4
    ring = [[np.cos(t), np.sin(t), 0.0] for t in (0.0, 2.1, 4.2)]
    X = np.array([[[0, 0, 1], [0, 0, -1], *ring]], dtype=np.float64)
    faces = [[a, b, N], [b, c, N], [c, a, N], [b, a, S], [c, b, S], [a, c, S]]
    top = Topology.from_faces(np.array(faces), 5)
    assert refused_by(guards_on(X, top), a, b) == "link"


def test_a_collapse_that_crushes_a_face_is_refused_by_area():
    X, top = grid()
    guards = guards_on(X, top)
    state = guards.state
    shared, moved = state.faces_at(12, 13)
    f = moved[0]
    a, b = (w for w in state.F[f].tolist() if w != 12)
    state.Xt[13] = 0.5 * (state.Xt[a] + state.Xt[b])  # v on the line through the other corners
    assert refused_by(guards, 12, 13) == "area"


def test_a_collapse_that_turns_a_face_over_is_refused_by_flip():
    X, top = grid()
    guards = guards_on(X, top)
    state = guards.state
    # move the target vertex past the centre's far side: faces at 12 turn over when 12 -> 13
    state.Xt[13] = state.Xt[12] + 1.5 * (state.Xt[11] - state.Xt[12])
    assert refused_by(guards, 12, 13) == "flip"


def test_the_surface_guard_compares_with_the_input_normals():
    X, top = grid()
    guards = guards_on(X, top)
    guards.state.VN[:] = -guards.state.VN  # the input surface faced the other way
    assert refused_by(guards, 12, 13) == "surface"


def test_a_collapse_that_makes_a_sliver_is_refused_by_quality():
    X, top = grid()
    guards = guards_on(X, top)
    guards.min_quality = 0.99  # every rewritten face is worse than that, and than the old ones
    assert refused_by(guards, 12, 13) == "quality"


@pytest.mark.parametrize("where", ["bent", "flat"])
def test_the_crease_guard_refuses_a_new_crease(where):
    """The second shape bends by 20 degrees at the grid's second and third columns: collapsing a
    vertex of the third onto the fourth puts both bends on one hinge, 40 degrees, past the 30
    degree limit: refused. On the flat grid the same collapse passes."""
    X, top = grid()
    if where == "bent":
        x = X[1, :, 0]
        slope1, slope2 = np.tan(np.radians(20.0)), np.tan(np.radians(40.0))
        X[1, :, 2] = np.where(
            x <= 0.5, np.maximum(x - 0.25, 0.0) * slope1, 0.25 * slope1 + (x - 0.5) * slope2
        )
    unguarded = guards_on(X, top)
    unguarded.min_quality = 0.0
    assert refused_by(unguarded, 12, 17) is None  # every other guard lets it through
    guards = guards_on(X, top, crease_cos=np.cos(np.radians(30.0)))
    guards.min_quality = 0.0
    assert refused_by(guards, 12, 17) == ("crease" if where == "bent" else None)
