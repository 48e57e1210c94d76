"""Starting paths: the blend in rotation-invariant coordinates (`nric_blend`)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_data
from shellpga.core.errors import ParameterError
from shellpga.core.geodesics.initial_paths import (
    INITIAL_PATHS,
    _dihedral_angles,
    _edge_lengths,
    _wrap,
    linear_blend,
    nric_blend,
)
from shellpga.core.mesh.demo_shapes import tube_faces, tube_vertices
from shellpga.core.mesh.rigid import align_rigidly, random_rigid_motion
from shellpga.core.mesh.topology import Topology

N_AROUND, N_ALONG = 12, 16


@pytest.fixture(scope="module")
def tubes():
    """A straight tube and a bent, twisted one on the same connectivity, and their Topology."""
    faces = tube_faces(N_AROUND, N_ALONG)
    a = tube_vertices(N_AROUND, N_ALONG, bend=0.0, twist=0.0)
    b = tube_vertices(N_AROUND, N_ALONG, bend=np.pi / 2, twist=np.pi / 4)
    return a, b, Topology.from_faces(faces, a.shape[0])


def _rigid_distance(x, y, faces):
    """max |align(x onto y) - y| relative to the size of y."""
    return np.abs(align_rigidly(x, y, faces) - y).max() / np.ptp(y, axis=0).max()


def test_registered():
    assert INITIAL_PATHS["nric"] is nric_blend


def test_reproduces_the_end_shapes(tubes):
    a, b, topo = tubes
    out = nric_blend(a, b, [0.0, 1.0], topo.faces)
    assert out.shape == (2,) + a.shape
    assert _rigid_distance(out[0], a, topo.faces) < 1e-8
    assert _rigid_distance(out[1], b, topo.faces) < 1e-8
    # t = 0 is a itself (the path starts in a's frame).
    np.testing.assert_allclose(out[0], a, atol=1e-8)


def test_intermediate_shape_matches_targets(tubes):
    a, b, topo = tubes
    edges, hinges = np.asarray(topo.edges), np.asarray(topo.hinges)
    t = 0.5
    x = nric_blend(a, b, [t], topo.faces)[0]
    assert np.all(np.isfinite(x))
    length = (1 - t) * _edge_lengths(a, edges) + t * _edge_lengths(b, edges)
    theta_a = _dihedral_angles(a, hinges)
    theta = theta_a + t * _wrap(_dihedral_angles(b, hinges) - theta_a)
    length_error = np.abs(_edge_lengths(x, edges) / length - 1)
    angle_error = np.abs(_wrap(_dihedral_angles(x, hinges) - theta))
    assert length_error.max() < 1e-2 and length_error.mean() < 1e-3
    assert angle_error.max() < 5e-3 and angle_error.mean() < 1.5e-3
    # the vertex blend is far off both (it shortens the bent side)
    y = linear_blend(a, b, [t], topo.faces)[0]
    assert angle_error.mean() < 0.2 * np.abs(_wrap(_dihedral_angles(y, hinges) - theta)).mean()
    assert length_error.mean() < 0.1 * np.abs(_edge_lengths(y, edges) / length - 1).mean()


def test_rigid_motion_invariance(tubes):
    a, b, topo = tubes
    ts = [0.25, 0.5, 0.75]
    ref = nric_blend(a, b, ts, topo.faces)
    rng = np.random.default_rng(3)
    R, shift = random_rigid_motion(rng, scale=2.0)
    moved_b = nric_blend(a, b @ R.T + shift, ts, topo.faces)
    R2, shift2 = random_rigid_motion(rng, scale=2.0)
    moved_a = nric_blend(a @ R2.T + shift2, b, ts, topo.faces)
    for k in range(len(ts)):
        assert _rigid_distance(moved_b[k], ref[k], topo.faces) < 1e-6
        assert _rigid_distance(moved_a[k], ref[k], topo.faces) < 1e-6
        # moving a moves the whole path with it
        np.testing.assert_allclose(moved_a[k], ref[k] @ R2.T + shift2, atol=1e-6)


def test_bad_parameters(tubes):
    a, b, topo = tubes
    with pytest.raises(ParameterError):
        nric_blend(a, b, [0.5], topo.faces, bending_weight=-1.0)
    with pytest.raises(ParameterError):
        nric_blend(a, b, [0.5], topo.faces, area_weight=np.nan)


@pytest.mark.slow
def test_cactus_nric_path_energy_below_the_linear_blend():
    from shellpga.core import ShellEnergy, initial_path, load_mesh_set, path_energy

    folder = require_data("goast/cactus")
    shapes, topo = load_mesh_set([folder / "cactus2.ply", folder / "cactus8.ply"])
    energy = ShellEnergy(topo)
    a, b = shapes
    rotation = path_energy(energy, initial_path(energy, a, b, 4, "rotation"))
    nric_path = initial_path(energy, a, b, 4, "nric")
    assert np.all(np.isfinite(nric_path))
    nric = path_energy(energy, nric_path)
    # With the bending change wrapped (the shorter way round) the rotation blend is no longer
    # charged ~2 pi at the hinges it folds across the branch cut: path energies 0.239 (linear),
    # 0.162 (rotation), 0.187 (NRIC); unwrapped they were 0.777, 0.679, 0.187.
    linear = path_energy(energy, initial_path(energy, a, b, 4, "linear"))
    assert nric < 0.8 * linear and nric < 1.25 * rotation, (nric, rotation, linear)
