"""Playback of fitted sequences: the derivative of a frame's mesh in its model coordinates, and
the keyframed decode against the frame-by-frame reconstruction, on conftest's tube model."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from conftest import tube_family
from shellpga.core import (
    FitOptions,
    Fitter,
    MarkerLayout,
    ParameterError,
    PlaybackPlan,
    ProjectionOptions,
    SequenceError,
    play_frames,
)
from shellpga.core.model.polyhedron import alpha_from_coordinates
from shellpga.core.solvers.newton import NewtonOptions
from shellpga.core.use.fitting import reconstruct_frame
from shellpga.core.use.projection import rescale_path
from shellpga.core.use.projection_derivatives import linearised_alignment, rescaling_tangents

TIGHT = ProjectionOptions(tol=1e-14, newton=NewtonOptions(tol=1e-12, max_iter=100))


@pytest.mark.parametrize(
    "t, step",
    [(1.0, 1), (1.7, 1), (2.0, 2), (3.0, 0.03), (6.0, 0.05)],
    ids=["t=1", "fractional shooting", "h=1", "eq. 24 point then shooting", "shooting"],
)
def test_rescaling_scale_tangent_matches_finite_differences(tube_space, t, step):
    poly, energy = tube_space.coarse_polyhedron, tube_space.coarse_energy
    mean, faces = poly.mean, energy.topology.faces
    beta = np.array([0.3, -0.2])
    q, _ = poly.point(alpha_from_coordinates(beta))
    if isinstance(step, int):  # that many steps, h = t / steps, N kept along t +- eps
        step = t * np.sqrt(energy.energy(mean, q)) / step * 1.01
    nodes = rescale_path(energy, mean, q, t, step, TIGHT)
    Tq = poly.tangents(beta, q)
    dP = rescaling_tangents(energy, mean, q, t, nodes, Tq, scale=True)
    assert dP.shape == (3,) + q.shape
    # the q directions are those without the scale
    np.testing.assert_allclose(dP[:2], rescaling_tangents(energy, mean, q, t, nodes, Tq))
    if t == 1.0:
        assert not dP[2].any()  # t = 1 is the end of the range: no scale direction
        return
    eps = 1e-4  # the solves' tolerance over eps stays far below the tolerance
    ends = [rescale_path(energy, mean, q, t + s * eps, step, TIGHT) for s in (1.0, -1.0)]
    assert all(len(e) == len(nodes) for e in ends)  # the same number of steps
    fd = linearised_alignment(
        ((ends[0][-1] - ends[1][-1]) / (2 * eps))[None], nodes[-1], mean, faces
    )
    np.testing.assert_allclose(dP[2], fd[0], atol=1e-6 * np.abs(fd).max())


@pytest.fixture(scope="module")
def tube_sequence(tube_space):
    """Eight frames of a bending tube fitted from 20 markers (smooth motion, as a recording)."""
    shapes = tube_family(*[(0.5 + 0.06 * k, 0.1 + 0.02 * k) for k in range(8)])[1]
    rng = np.random.default_rng(3)
    layout = MarkerLayout.from_vertex_ids(rng.choice(tube_space.model.vertices, 20, replace=False))
    frames = np.stack([layout.positions(s) for s in shapes])
    return Fitter(tube_space, layout, FitOptions(gamma=1.0, max_rounds=6)).fit_frames(frames)


def _size(space):
    return float(np.linalg.norm(np.ptp(space.model.mean, axis=0)))


@pytest.mark.parametrize("level", ["coarse", "full"])
def test_played_frames_are_the_reconstructions_or_say_how_far(tube_space, tube_sequence, level):
    size = _size(tube_space)
    tolerance = 1e-3
    plan = PlaybackPlan(tube_space, tube_sequence, tolerance)
    played = list(plan.play(level=level))
    assert [f.frame for f in played] == list(range(tube_sequence.frames))
    assert played[0].exact and played[-1].exact and not all(f.exact for f in played)
    for f in played:
        one = reconstruct_frame(tube_space, tube_sequence, f.frame, level=level)
        miss = float(np.linalg.norm(f.vertices - one, axis=1).max()) / size
        if f.exact:
            assert f.error == 0.0 and miss < 1e-6
        else:
            assert 0.0 < f.error <= tolerance and miss <= f.error  # the stated error holds
    # a replay of a covered range solves nothing and gives the same frames
    keys = dict(plan.keys)
    again = list(plan.play(2, 6, level))
    assert plan.keys == keys and [f.frame for f in again] == [2, 3, 4, 5]
    for f, g in zip(again, played[2:6], strict=True):
        np.testing.assert_array_equal(f.vertices, g.vertices)
        assert f.exact == g.exact and f.error == g.error


def test_tolerance_zero_plays_every_frame_exactly(tube_space, tube_sequence):
    size = _size(tube_space)
    played = list(play_frames(tube_space, tube_sequence, 1, 4, level="coarse", tolerance=0.0))
    assert [f.frame for f in played] == [1, 2, 3] and all(f.exact for f in played)
    for f in played:
        one = reconstruct_frame(tube_space, tube_sequence, f.frame, level="coarse")
        assert np.abs(f.vertices - one).max() < 1e-6 * size


def test_playback_rejects_bad_ranges_and_options(tube_space, tube_sequence):
    plan = PlaybackPlan(tube_space, tube_sequence)
    F = tube_sequence.frames
    for start, stop in [(0, F + 1), (3, 3), (4, 2), (-1, 2)]:
        with pytest.raises(ParameterError, match="out of range"):
            plan.play(start, stop)
    with pytest.raises(ParameterError, match="level"):
        plan.play(level="medium")
    for bad in (-1.0, float("nan")):
        with pytest.raises(ParameterError, match="tolerance"):
            PlaybackPlan(tube_space, tube_sequence, bad)
    other = copy.copy(tube_sequence)
    other.model_id = "0" * 64
    with pytest.raises(SequenceError, match="not"):
        PlaybackPlan(tube_space, other)
