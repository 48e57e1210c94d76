"""The linearised projection (derivatives of the rescaling and of the local projection) and the
tracked frames built on it, on conftest's tube model."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import HELD_OUT_TUBE, tube_family
from shellpga.core import (
    FitOptions,
    Fitter,
    MarkerLayout,
    ParameterError,
    ProjectionOptions,
    align_rigidly,
    project,
)
from shellpga.core.errors import ConvergenceError
from shellpga.core.geodesics.elastic_average import weighted_midpoint
from shellpga.core.model.polyhedron import alpha_from_coordinates, coordinates_from_alpha
from shellpga.core.solvers.newton import NewtonOptions
from shellpga.core.use.fitting import TRACKING_HEADROOM
from shellpga.core.use.projection import local_projection, rescale_path
from shellpga.core.use.projection_derivatives import (
    linearised_alignment,
    projection_jacobian,
    rescaling_tangents,
)

TIGHT = ProjectionOptions(tol=1e-14, newton=NewtonOptions(tol=1e-12, max_iter=100))


@pytest.mark.parametrize(
    "t, step",
    [(1.0, None), (1.7, None), (3.0, 0.03), (6.0, 0.05)],
    ids=["t=1", "one fractional shooting step", "eq. 24 point then shooting", "shooting"],
)
def test_rescaling_tangents_match_finite_differences(tube_space, t, step):
    poly, energy = tube_space.coarse_polyhedron, tube_space.coarse_energy
    mean, faces = poly.mean, energy.topology.faces
    step = tube_space.rescale_step(TIGHT) if step is None else step
    beta = np.array([0.3, -0.2])
    q, _ = poly.point(alpha_from_coordinates(beta))
    Tq = poly.tangents(beta, q)
    nodes = rescale_path(energy, mean, q, t, step)
    dP = rescaling_tangents(energy, mean, q, t, nodes, Tq)
    eps = 1e-5
    for j in range(2):
        ends = []
        for sign in (1.0, -1.0):
            qj, _ = poly.point(alpha_from_coordinates(beta + sign * eps * np.eye(2)[j]), q)
            ends.append(rescale_path(energy, mean, qj, t, step, warm=nodes)[-1])
        fd = linearised_alignment(((ends[0] - ends[1]) / (2 * eps))[None], nodes[-1], mean, faces)
        np.testing.assert_allclose(dP[j], fd[0], atol=1e-7 * np.abs(fd).max())


@pytest.mark.parametrize("pose", [HELD_OUT_TUBE, (1.6, 0.4)], ids=["rho = 1", "rho < 1"])
def test_projection_jacobian_matches_finite_differences(tube_space, pose):
    """d beta / d s at the projection's scale. Its Gauss-Newton curvature drops the term of
    W_,2 times d^2 q / d beta^2, a few per cent here: the tolerance."""
    poly, energy = tube_space.coarse_polyhedron, tube_space.coarse_energy
    s = tube_space.restrict(tube_family(pose)[1][0])
    proj = project(tube_space, s, TIGHT)
    assert (proj.rho == 1.0) == (pose == HELD_OUT_TUBE)
    Tq = poly.tangents(proj.beta, proj.local)
    Pi = projection_jacobian(energy, poly.mean, s, proj.scaled, proj.rho, proj.local, Tq)
    ds = np.random.default_rng(0).normal(size=s.shape) * 1e-2

    def beta_at(x):
        s_loc = (
            x
            if proj.rho == 1.0
            else weighted_midpoint(energy, poly.mean, x, proj.rho, TIGHT.newton, proj.scaled)
        )
        return local_projection(poly, s_loc, proj.beta, proj.local, TIGHT).beta

    eps = 1e-3
    fd = (beta_at(s + eps * ds) - beta_at(s - eps * ds)) / (2 * eps)
    np.testing.assert_allclose(Pi @ ds.ravel(), fd, rtol=0.0, atol=0.03 * np.abs(fd).max())


# --- tracked frames ----------------------------------------------------------------------------


def layout_of(space, L, seed=0):
    rng = np.random.default_rng(seed)
    return MarkerLayout.from_vertex_ids(rng.choice(space.model.vertices, L, replace=False))


#: The motion's frames 1-3 move the model shape by 0.10-0.31 % of its diagonal from frame 0,
#: frame 4 by 0.41 %: beyond this radius.
TRACK = FitOptions(gamma=1.0, tol=1e-9, max_rounds=60, tracking=True, tracking_radius=0.0035)


@pytest.fixture(scope="module")
def motion(tube_space):
    return tube_motion(tube_space)


def tube_motion(tube_space):
    """Markers (24) along a smooth bend of the held-out tube, 8 frames: (layout, (8, 24, 3))."""
    layout = layout_of(tube_space, 24)
    bend, twist = HELD_OUT_TUBE
    shapes = tube_family(*[(bend + 0.02 * k, twist - 0.01 * k) for k in range(8)])[1]
    return layout, np.stack([layout.positions(x) for x in shapes])


def test_tracked_frame_at_the_reference_is_the_exact_fit(tube_space, motion):
    layout, frames = motion
    fitter = Fitter(tube_space, layout, TRACK)
    exact = fitter.fit(frames[0])
    again = fitter.fit(frames[0])
    assert not exact.tracked and exact.rounds >= 1
    assert again.tracked and again.rounds == 0 and again.projection is None
    np.testing.assert_allclose(again.alpha, exact.alpha, atol=1e-12)
    np.testing.assert_allclose(again.mesh, exact.mesh, atol=1e-9)
    assert again.rho == exact.rho


def test_tracked_frames_follow_the_exact_fixed_point_to_first_order(tube_space, motion):
    """Markers x_0 + eps (x_1 - x_0): the tracked dbeta against the exact fit's, started from
    frame 0 (same scale). The difference is the Gauss-Newton curvature's (a few per cent of the
    step), and it shrinks with eps."""
    layout, frames = motion
    wide = FitOptions(gamma=1.0, tol=1e-9, max_rounds=60, tracking=True, tracking_radius=1.0)
    tight = FitOptions(gamma=1.0, tol=1e-11, max_rounds=200)
    misses = []
    for eps in (1.0, 0.5):
        x = frames[0] + eps * (frames[1] - frames[0])
        tracker, exact_fitter = Fitter(tube_space, layout, wide), Fitter(tube_space, layout, tight)
        ref, ref_exact = tracker.fit(frames[0]), exact_fitter.fit(frames[0])
        tracked, exact = tracker.fit(x), exact_fitter.fit(x)
        assert tracked.tracked and not exact.tracked and exact.rho == ref_exact.rho == ref.rho
        beta = coordinates_from_alpha(exact.alpha)
        step = beta - coordinates_from_alpha(ref_exact.alpha)
        miss = np.abs(coordinates_from_alpha(tracked.alpha) - beta)
        assert miss.max() < 0.1 * np.abs(step).max()
        misses.append(miss.max())
    assert misses[1] < 0.6 * misses[0]


def test_a_tracked_stream_matches_the_exact_stream(tube_space, motion):
    layout, frames = motion
    faces = tube_space.model.faces
    exact = Fitter(tube_space, layout, FitOptions(gamma=1.0, tol=1e-9, max_rounds=60))
    tracker = Fitter(tube_space, layout, TRACK)
    kinds = []
    for markers in frames:
        a, b = exact.fit(markers), tracker.fit(markers)
        kinds.append(b.tracked)
        if not b.tracked:  # a reference keeps room for tracked steps outwards
            assert np.abs(coordinates_from_alpha(b.alpha)).sum() <= TRACKING_HEADROOM + 1e-6
        size = float(np.linalg.norm(np.ptp(a.mesh, axis=0)))
        # the same shape (names may differ: a stream's scale rho depends on its history)
        assert rms_to(b.mesh, a.mesh, faces) < 1e-4 * size
        assert abs(b.marker_rms - a.marker_rms) < 0.02 * a.marker_rms
        np.testing.assert_allclose(
            np.sqrt(np.mean(np.sum((layout.positions(b.mesh) - markers) ** 2, 1))),
            b.marker_rms,
            rtol=1e-12,
        )
    assert not kinds[0] and all(kinds[1:4]) and not kinds[4]  # beyond the radius: exact
    assert sum(kinds) >= 4


def test_a_fit_failing_from_the_tracked_start_restarts_from_the_reference(
    tube_space, motion, monkeypatch
):
    """Frame 4 is beyond the radius: its exact fit starts at the rejected linear step. When that
    fit fails (injected here; seen on the cactus: a stalled local projection), the frame is fitted
    from the reference frame's fit instead; a failure from any other start is raised."""
    layout, frames = motion
    fitter = Fitter(tube_space, layout, TRACK)
    for x in frames[:4]:
        fitter.fit(x)
    real, starts = Fitter._alternate, []

    def fails_first(self, s, proj, current, relax):
        starts.append(current)
        if len(starts) == 1:
            raise ConvergenceError("local projection stalled (injected)")
        return real(self, s, proj, current, relax)

    monkeypatch.setattr(Fitter, "_alternate", fails_first)
    f = fitter.fit(frames[4])
    assert not f.tracked and starts[:2] == [False, True]
    cold = Fitter(tube_space, layout, FitOptions(gamma=1.0, tol=1e-9, max_rounds=60)).fit(frames[4])
    size = float(np.linalg.norm(np.ptp(cold.mesh, axis=0)))
    assert rms_to(f.mesh, cold.mesh, tube_space.model.faces) < 1e-4 * size
    starts.clear()
    with pytest.raises(ConvergenceError, match="injected"):
        Fitter(tube_space, layout, TRACK).fit(frames[0])  # a cold start: nothing to fall back to


def test_a_frame_with_gaps_is_tracked_on_its_present_markers(tube_space, motion):
    """Gaps (NaN markers): the linearisation with the present markers' rows only, the same
    shape as the exact fit of that frame; its marker set's system is kept for the next frame
    with the same gaps."""
    layout, frames = motion
    faces = tube_space.model.faces
    tracker = Fitter(tube_space, layout, TRACK)
    exact = Fitter(tube_space, layout, FitOptions(gamma=1.0, tol=1e-9, max_rounds=60))
    tracker.fit(frames[0]), exact.fit(frames[0])
    gap = frames[1].copy()
    gap[[3, 7, 11]] = np.nan
    t, e = tracker.fit(gap, allow_missing=True), exact.fit(gap, allow_missing=True)
    assert t.tracked and not e.tracked
    size = float(np.linalg.norm(np.ptp(e.mesh, axis=0)))
    assert rms_to(t.mesh, e.mesh, faces) < 1e-4 * size
    assert abs(t.marker_rms - e.marker_rms) < 0.02 * e.marker_rms
    present = np.isfinite(gap).all(axis=1)
    np.testing.assert_allclose(
        np.sqrt(np.mean(np.sum((layout.positions(t.mesh)[present] - gap[present]) ** 2, 1))),
        t.marker_rms,
        rtol=1e-12,
    )
    assert len(tracker._linear._systems) == 2  # all markers, and this frame's
    again = frames[2].copy()
    again[[3, 7, 11]] = np.nan
    assert tracker.fit(again, allow_missing=True).tracked
    assert len(tracker._linear._systems) == 2
    assert tracker.fit(frames[2]).tracked  # the reference is still frame 0
    # beyond the radius with gaps: fitted exactly, a reference all the same (its missing markers
    # where its fit puts them), which the next full frame is tracked on
    for x in frames[3:4]:
        exact.fit(x), tracker.fit(x)
    far = frames[4].copy()
    far[[3, 7, 11]] = np.nan
    assert not tracker.fit(far, allow_missing=True).tracked
    exact.fit(far, allow_missing=True)
    t, e = tracker.fit(frames[5]), exact.fit(frames[5])
    assert t.tracked
    assert rms_to(t.mesh, e.mesh, faces) < 1e-4 * size


def test_tracking_options_are_checked(tube_space, motion):
    layout, _ = motion
    with pytest.raises(ParameterError, match="tracking_radius"):
        FitOptions(tracking=True, tracking_radius=0.0)
    with pytest.raises(ParameterError, match="coarse"):
        Fitter(tube_space, layout, FitOptions(tracking=True, level="full"))
    vertex = ProjectionOptions(metric="vertex")
    with pytest.raises(ParameterError, match="energy metric"):
        FitOptions(tracking=True, projection=vertex)
    assert FitOptions(projection=vertex).projection.metric == "vertex"  # exact fits can use it


def rms_to(x, target, faces):
    return float(np.sqrt(np.mean(np.sum((align_rigidly(x, target, faces) - target) ** 2, 1))))
