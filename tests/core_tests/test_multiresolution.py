"""Multiresolution: groupwise decimation (one `kept` for all shapes) and prolongation back.

Tolerances on the cactus are measured figures with a margin (see the comments); errors are vertex
distances relative to the bounding-box diagonal of the shape they reproduce.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_data, tube_family
from shellpga.core import NewtonOptions, ShellEnergy, Topology, load_mesh_set
from shellpga.core.errors import ConvergenceError, MeshError, ParameterError
from shellpga.core.mesh.rigid import rigid_alignment
from shellpga.core.multiresolution.collapse_state import _quality
from shellpga.core.multiresolution.decimation import (
    SMALL_FACE_AREA,
    Decimation,
    decimate_groupwise,
)
from shellpga.core.multiresolution.prolongation import (
    Prolongation,
    closest_points,
    relax_fine,
    vertex_normals,
)


def relative_errors(x, s):
    """(max, RMS) of |x_i - s_i| / bbox diagonal of s."""
    e = np.linalg.norm(x - s, axis=-1) / np.linalg.norm(np.ptp(s, axis=0))
    return float(e.max()), float(np.sqrt(np.mean(e**2)))


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@pytest.fixture(scope="module")
def cactus():
    folder = require_data("goast/cactus")
    shapes, topology = load_mesh_set([folder / f"cactus{i}.ply" for i in range(15)])
    return shapes, topology, decimate_groupwise(shapes, topology.faces, 1000)


@pytest.fixture(scope="module")
def cactus_prolongation(cactus):
    shapes, _, dec = cactus
    return Prolongation.fit(dec, shapes)


# --- decimation -----------------------------------------------------------------------------------


def test_cactus_reaches_target_with_one_kept_set(cactus):
    shapes, topology, dec = cactus
    assert dec.n_vertices == 1000 and dec.reached
    assert dec.collapses == shapes.shape[1] - 1000
    assert np.all(np.diff(dec.kept) > 0) and dec.kept[-1] < shapes.shape[1]
    coarse_topology = dec.topology()  # manifold, oriented, no isolated vertex
    assert coarse_topology.is_closed  # the input is closed: so is the coarse mesh
    # Euler characteristic survives (genus 0): V - E + F = 2.
    assert dec.n_vertices - coarse_topology.edges.shape[0] + coarse_topology.n_faces == 2
    coarse = dec.restrict(shapes)
    assert coarse.shape == (15, 1000, 3)
    np.testing.assert_array_equal(coarse[4], shapes[4][dec.kept])
    assert np.array_equal(dec.fine_faces, topology.faces)


def test_cactus_coarse_faces_flip_nowhere_and_are_well_shaped(cactus):
    shapes, topology, dec = cactus
    coarse = dec.restrict(shapes)
    fine_quality = _quality(shapes[:, topology.faces])[2].min()
    input_faces = set(map(tuple, np.sort(topology.faces, axis=1).tolist()))
    made = np.sort(dec.kept[dec.faces], axis=1).tolist()
    is_input = np.array([tuple(f) in input_faces for f in made])
    assert 0 < is_input.sum() < dec.faces.shape[0]
    for s in range(shapes.shape[0]):
        tri = coarse[s][dec.faces]
        normal, area, quality = _quality(tri)
        diag = np.linalg.norm(np.ptp(shapes[s], axis=0))
        assert area.min() > 1e-7 * diag**2  # measured 6.5e-6 (diag 0.97)
        # Measured minimum 0.126 (the input has slivers down to 1.3e-5): guard set at 0.3 or the
        # worst face a collapse replaced.
        assert quality.min() > 0.1 and quality.min() > fine_quality
        assert np.mean(quality) > 0.5
        # Normal of each coarse face against the fine surface near its centroid, and against the
        # fine vertex normals at its corners (they are input vertices): measured >= 0.84 / 0.53.
        face, _, dist = closest_points(tri.mean(axis=1), shapes[s], topology.faces)
        fine_tri = shapes[s][topology.faces[face]]
        fine_normal = unit(
            np.cross(fine_tri[:, 1] - fine_tri[:, 0], fine_tri[:, 2] - fine_tri[:, 0])
        )
        assert np.min(np.sum(unit(normal) * fine_normal, axis=1)) > 0.6
        # Corner test on the faces the decimation made: pose 8's input is itself folded at
        # vertex 2204 (input faces there oppose their corner normals, cos -0.96), and the input
        # faces the decimation left alone keep that.
        corners = vertex_normals(shapes[s], topology.faces)[dec.kept][dec.faces]
        cos = np.einsum("fi,fki->fk", unit(normal), corners)
        assert np.min(cos[~is_input]) > 0.2
        assert dist.max() < 0.006 * diag  # measured 0.0034


def test_cactus_decimation_is_deterministic_and_round_trips(cactus):
    shapes, topology, dec = cactus
    again = Decimation.from_arrays(dec.to_arrays())
    np.testing.assert_array_equal(again.kept, dec.kept)
    np.testing.assert_array_equal(again.faces, dec.faces)
    assert again.fine_vertices == dec.fine_vertices and again.collapses == dec.collapses
    with pytest.raises(MeshError):
        Decimation.from_arrays({**dec.to_arrays(), "kept": dec.kept[::-1]})


def test_rigid_motions_of_single_shapes_do_not_change_the_decimation():
    _, shapes = tube_family((0.0, 0.0), (1.0, 0.5), (1.5, -0.5))
    faces = tube_family((0.0, 0.0))[0].topology.faces
    dec = decimate_groupwise(shapes, faces, 80)
    rng = np.random.default_rng(3)
    moved = shapes.copy()
    for s in range(3):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        moved[s] = shapes[s] @ q.T + rng.normal(size=3)
    again = decimate_groupwise(moved, faces, 80)
    np.testing.assert_array_equal(again.kept, dec.kept)
    np.testing.assert_array_equal(again.faces, dec.faces)


def dihedral_degrees(shapes, topology):
    """(n, H) angle between the normals of the two faces at every hinge, in degrees."""
    p = shapes[:, topology.faces]
    normal = unit(np.cross(p[:, :, 1] - p[:, :, 0], p[:, :, 2] - p[:, :, 0]))
    hf = topology.hinge_faces
    cos = np.sum(normal[:, hf[:, 0]] * normal[:, hf[:, 1]], axis=-1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def kinked_tube_family():
    """Three smooth tubes (fine dihedral angles <= 32 degrees) and a fourth, the straight tube
    folded by 100 degrees at its 8th ring: a crease of 178 degrees in the input itself."""
    energy, shapes = tube_family((0.0, 0.0), (1.0, 0.5), (1.5, -0.5))
    x = shapes[0].copy()
    n_around = 12
    ring = 7
    pivot = x[ring * n_around : (ring + 1) * n_around].mean(axis=0)
    c, s = np.cos(np.radians(100.0)), np.sin(np.radians(100.0))
    rotation = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
    tail = slice((ring + 1) * n_around, None)
    x[tail] = (x[tail] - pivot) @ rotation.T + pivot
    return energy, np.concatenate([shapes, x[None]])


@pytest.mark.parametrize("remove", [True, False])
def test_crease_guard_bounds_every_dihedral_angle_in_every_shape(remove):
    """No collapse makes a hinge sharper than the limit in a shape unless the faces it replaces
    were already that sharp there (and a crease removal stays within the input's own bounds):
    by induction, the coarse maximum in every shape stays below max(limit, the input's maximum
    in that shape). The input crease of the folded tube (178 degrees) does not stop the
    decimation; with the removal it is mostly undone (measured: 143.7 degrees). Without the
    guard the limit is broken (measured: 61-77 degrees in the smooth tubes, 178.6 in the folded
    one, at 50 vertices)."""
    energy, shapes = kinked_tube_family()
    topology, limit, target = energy.topology, 60.0, 50
    fine = dihedral_degrees(shapes, topology).max(axis=1)
    assert np.all(fine[:3] < 33.0) and fine[3] > 170.0
    bound = np.maximum(limit, fine) + 1e-9
    dec = decimate_groupwise(
        shapes, topology.faces, target, max_dihedral_degrees=limit, remove_creases=remove
    )
    assert dec.reached and dec.n_vertices == target and dec.rejections["crease"] > 0
    coarse = dec.restrict(shapes)
    np.testing.assert_array_equal(coarse, shapes[:, dec.kept])  # one kept set: correspondence
    sharpest = dihedral_degrees(coarse, dec.topology()).max(axis=1)
    assert np.all(sharpest <= bound)
    if remove:
        assert sharpest[3] < 170.0
    for s in range(shapes.shape[0]):
        assert _quality(coarse[s][dec.faces])[1].min() > 1e-6
    free = decimate_groupwise(shapes, topology.faces, target, max_dihedral_degrees=None)
    assert free.rejections["crease"] == 0
    assert np.any(dihedral_degrees(free.restrict(shapes), free.topology()).max(axis=1) > bound)


def test_crease_guard_on_the_cactus(cactus):
    """The cactus input's sharpest hinge is 146 degrees (pose 8): with the guard at 150 the
    coarse meshes stay below it in every pose; without it (the default) two coarse hinges of
    pose 8 reach 168 degrees."""
    shapes, topology, free = cactus
    assert dihedral_degrees(shapes, topology).max() < 150.0
    assert dihedral_degrees(free.restrict(shapes), free.topology()).max() > 150.0
    dec = decimate_groupwise(shapes, topology.faces, 1000, max_dihedral_degrees=150.0)
    assert dihedral_degrees(dec.restrict(shapes), dec.topology()).max() < 150.0


@pytest.mark.parametrize("limit", [0.0, 180.0, -10.0, 200.0])
def test_crease_limits_outside_the_open_interval_are_refused(limit):
    energy, shapes = tube_family((0.0, 0.0))
    with pytest.raises(ParameterError):
        decimate_groupwise(shapes, energy.topology.faces, 50, max_dihedral_degrees=limit)


def test_open_tube_keeps_its_boundary():
    energy, shapes = tube_family((0.0, 0.0), (1.2, 0.6), (2.0, -0.4))
    topology = energy.topology
    M = shapes.shape[1]
    dec = decimate_groupwise(shapes, topology.faces, 60)
    assert dec.n_vertices == 60
    coarse = dec.topology()
    fine_boundary = np.zeros(M, dtype=bool)
    fine_boundary[topology.boundary_edges.ravel()] = True
    coarse_boundary = dec.kept[np.unique(coarse.boundary_edges)]
    # Boundary vertices stay on the boundary and interior ones inside; both end loops survive.
    assert fine_boundary[coarse_boundary].all()
    interior = np.setdiff1d(np.arange(dec.n_vertices), coarse.boundary_edges.ravel())
    assert not fine_boundary[dec.kept[interior]].any()
    assert len(coarse_boundary) >= 6
    ends = np.unique(np.round(shapes[0][coarse_boundary, 0], 6))
    assert ends.size == 2  # the straight tube's boundary lies in its two end planes x = 0 and 4
    # Every coarse boundary edge joins two vertices of the same input loop.
    loop = (np.arange(M) // 12)[dec.kept]
    assert np.all(loop[coarse.boundary_edges[:, 0]] == loop[coarse.boundary_edges[:, 1]])
    for s in range(3):
        assert _quality(dec.restrict(shapes[s])[dec.faces])[1].min() > 1e-6


def test_target_at_or_above_vertex_count_is_the_identity():
    energy, shapes = tube_family((0.0, 0.0), (1.0, 0.2))
    M = shapes.shape[1]
    for target in (M, M + 10):
        dec = decimate_groupwise(shapes, energy.topology.faces, target)
        np.testing.assert_array_equal(dec.kept, np.arange(M))
        np.testing.assert_array_equal(dec.faces, energy.topology.faces)
        assert dec.collapses == 0 and dec.reached
        np.testing.assert_array_equal(dec.restrict(shapes), shapes)
        x = Prolongation.fit(dec, shapes)(shapes[1])
        np.testing.assert_array_equal(x, shapes[1])


@pytest.mark.parametrize("target", [3, 0, -5, 2.5, True, "100"])
def test_nonsense_targets_are_refused(target):
    energy, shapes = tube_family((0.0, 0.0))
    with pytest.raises((ParameterError, TypeError, ValueError)) as info:
        decimate_groupwise(shapes, energy.topology.faces, target)
    if not isinstance(target, str):
        assert info.type is ParameterError


def test_bad_shapes_are_refused():
    energy, shapes = tube_family((0.0, 0.0))
    with pytest.raises(MeshError):
        decimate_groupwise(shapes[:, :-1], energy.topology.faces, 50)
    bad = shapes.copy()
    bad[0, 3, 1] = np.nan
    with pytest.raises(MeshError):
        decimate_groupwise(bad, energy.topology.faces, 50)


def test_unreachable_target_stops_cleanly_with_a_warning():
    """An open tube keeps both boundary loops, each at least a triangle: 6 vertices at least."""
    energy, shapes = tube_family((0.0, 0.0), (0.8, 0.3))
    with pytest.warns(RuntimeWarning, match="stopped at"):
        dec = decimate_groupwise(shapes, energy.topology.faces, 4)
    assert not dec.reached and dec.n_vertices >= 6
    assert dec.topology().boundary_edges.shape[0] >= 6
    assert _quality(dec.restrict(shapes)[:, dec.faces])[1].min() > 1e-6


def test_small_faces_are_collapsed_on_a_captured_animal():
    """Two Sumner lion poses at 1,000 vertices: the quadric order leaves faces far below the
    median area in both shapes (the elastic solves crush them, docs/design.md); the small-face
    pass collapses them all, and without it they stay."""
    root = require_data("sumner-lion-poses")
    shapes, topology = load_mesh_set([root / "reference.obj.gz", root / "1.obj.gz"])

    def smallest(dec):
        _, area, _ = _quality(dec.restrict(shapes)[:, dec.faces])
        return np.max(area / np.median(area, axis=1, keepdims=True), axis=0).min()

    dec = decimate_groupwise(shapes, topology.faces, 1000)
    assert dec.small_faces > 0 and smallest(dec) >= SMALL_FACE_AREA
    assert dec.collapses == shapes.shape[1] - dec.n_vertices
    Topology.from_faces(dec.faces, dec.n_vertices)
    without = decimate_groupwise(shapes, topology.faces, 1000, min_face_area=0.0)
    assert without.small_faces == 0 and smallest(without) < 0.1 * SMALL_FACE_AREA
    assert without.n_vertices == 1000 and dec.n_vertices < 1000


@pytest.mark.parametrize("fraction", [-0.1, 1.0, float("nan")])
def test_nonsense_small_face_fractions_are_refused(fraction):
    energy, shapes = tube_family((0.0, 0.0))
    with pytest.raises(ParameterError, match="min_face_area"):
        decimate_groupwise(shapes, energy.topology.faces, 50, min_face_area=fraction)


def test_closed_mesh_goes_down_to_a_tetrahedron():
    from conftest import random_closed_mesh

    vertices, topology = random_closed_mesh(seed=2)  # 42 vertices
    dec = decimate_groupwise(vertices[None], topology.faces, 4)
    assert dec.reached and dec.n_vertices == 4 and dec.faces.shape[0] == 4
    Topology.from_faces(dec.faces, 4)


def test_progress_is_reported():
    energy, shapes = tube_family((0.0, 0.0), (1.0, 0.2))
    calls = []
    dec = decimate_groupwise(
        shapes, energy.topology.faces, 50, progress=lambda d, t: calls.append((d, t))
    )
    assert calls and calls[-1] == (dec.collapses, shapes.shape[1] - 50)


# --- prolongation ---------------------------------------------------------------------------------


def test_detail_prolongation_reproduces_the_training_shapes(cactus, cactus_prolongation):
    shapes, _, dec = cactus
    fine = cactus_prolongation(dec.restrict(shapes))  # batched (15, m, 3) -> (15, M, 3)
    assert fine.shape == shapes.shape
    np.testing.assert_array_equal(fine[:, dec.kept], shapes[:, dec.kept])
    errors = np.array([relative_errors(fine[s], shapes[s]) for s in range(15)])
    # Measured: max 0.0080 (pose 8), RMS at most 4.2e-4 (mean 2e-4).
    assert errors[:, 0].max() < 0.012
    assert errors[:, 1].max() < 6e-4
    assert errors[:, 1].mean() < 3e-4
    single = cactus_prolongation(dec.restrict(shapes[8]))
    np.testing.assert_allclose(single, fine[8], rtol=0, atol=1e-14)


def test_detail_prolongation_leave_one_out(cactus):
    shapes, _, dec = cactus
    for held in (0, 3):
        others = [s for s in range(15) if s != held]
        prolong = Prolongation.fit(dec, shapes[others])
        err_max, err_rms = relative_errors(prolong(dec.restrict(shapes[held])), shapes[held])
        # Measured: pose 3 max 0.0032, RMS 2.9e-4 (pose 0: 6e-4, 7e-5).
        assert err_max < 0.005 and err_rms < 4.5e-4


def test_detail_prolongation_is_rigid_motion_equivariant(cactus, cactus_prolongation):
    shapes, _, dec = cactus
    q, _ = np.linalg.qr(np.random.default_rng(5).normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    coarse = dec.restrict(shapes[2])
    moved = cactus_prolongation(coarse @ q.T + np.array([0.3, -1.0, 2.0]))
    expected = cactus_prolongation(coarse) @ q.T + np.array([0.3, -1.0, 2.0])
    np.testing.assert_allclose(moved, expected, rtol=0, atol=1e-12)


def test_prolongation_round_trips_and_rejects_bad_input(cactus, cactus_prolongation):
    shapes, _, dec = cactus
    again = Prolongation.from_arrays(cactus_prolongation.to_arrays(), dec)
    coarse = dec.restrict(shapes[1])
    np.testing.assert_array_equal(again(coarse), cactus_prolongation(coarse))
    with pytest.raises(MeshError):
        cactus_prolongation(coarse[:-1])
    with pytest.raises(MeshError):
        Prolongation.from_arrays({"face": again.face, "bary": again.bary}, dec)
    with pytest.raises(MeshError):
        Prolongation.fit(dec, shapes[:, :-1])


def test_relaxation_recovers_a_shape_from_its_own_reference():
    """Kept vertices at s, reference s: the unique minimiser of W[s, .] (W >= 0, = 0 at s only up
    to rigid motions, which the pins remove) is s itself, from a perturbed start."""
    energy, shapes = tube_family((1.0, 0.4), (0.0, 0.0))
    dec = decimate_groupwise(shapes, energy.topology.faces, 80)
    start = Prolongation.fit(dec, shapes[1:])(dec.restrict(shapes[0]))
    assert relative_errors(start, shapes[0])[0] > 1e-3
    x = relax_fine(energy, shapes[0], start, dec.kept, NewtonOptions(tol=1e-10))
    np.testing.assert_array_equal(x[dec.kept], shapes[0][dec.kept])
    assert relative_errors(x, shapes[0])[0] < 1e-7


def test_relaxation_rejects_bad_input():
    energy, shapes = tube_family((0.0, 0.0))
    with pytest.raises(MeshError):
        relax_fine(energy, shapes[0][:-1], shapes[0], np.arange(5))
    with pytest.raises(ParameterError):
        relax_fine(energy, shapes[0], shapes[0], np.array([0, 1]))


@pytest.mark.slow
def test_relaxation_on_the_cactus_from_the_detail_prolongation(cactus, cactus_prolongation):
    """(b) started from (a), reference = the nearest other pose: converges, keeps the pins, lowers
    W[ref, .] and stays close to the truth (measured for pose 3, ref pose 1: max 0.0043, RMS 3.9e-4
    against (a)'s 0.0030, 2.7e-4, so (a) alone is the default)."""
    shapes, topology, dec = cactus
    energy = ShellEnergy(topology)
    coarse = dec.restrict(shapes)
    target = 3
    rms = [
        np.inf
        if s == target
        else np.sqrt(np.mean((_aligned(coarse[s], coarse[target]) - coarse[target]) ** 2))
        for s in range(15)
    ]
    ref = int(np.argmin(rms))
    start = cactus_prolongation(coarse[target])
    x, report = relax_fine(energy, shapes[ref], start, dec.kept, return_report=True)
    assert report.converged
    np.testing.assert_array_equal(x[dec.kept], coarse[target])
    assert energy.energy(shapes[ref], x) <= energy.energy(shapes[ref], start)
    err_max, err_rms = relative_errors(x, shapes[target])
    assert err_max < 0.007 and err_rms < 6e-4


@pytest.mark.slow
def test_relaxation_from_a_naive_start_fails_to_converge(cactus):
    """The nearest pose rigidly aligned to the pins, pins snapped: Newton does not get there (measured:
    |grad| 15 after 300 steps), which is why (b) is only offered as a refinement of (a)."""
    shapes, topology, dec = cactus
    energy = ShellEnergy(topology)
    coarse = dec.restrict(shapes[3])
    R, b = rigid_alignment(shapes[1][dec.kept], coarse)
    start = shapes[1] @ R.T + b
    start[dec.kept] = coarse
    with pytest.raises(ConvergenceError):
        relax_fine(energy, shapes[1], start, dec.kept, NewtonOptions(max_iter=30))


def _aligned(source, target):
    R, b = rigid_alignment(source, target)
    return source @ R.T + b
