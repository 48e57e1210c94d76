"""Projection onto a model's submanifold and reconstruction from (alpha, rho) (paper section 5),
on conftest's five-tube model (K = 2, J = 2, 192 input and 120 coarse vertices)."""

from __future__ import annotations

import dataclasses
import importlib

import numpy as np
import pytest
from conftest import HELD_OUT_TUBE, MODEL_TUBES, tube_family
from shellpga.core import (
    NonFiniteError,
    ParameterError,
    ProjectionOptions,
    TopologyMismatchError,
    project,
    reconstruct,
)
from shellpga.core.errors import SolverError
from shellpga.core.mesh.rigid import random_rigid_motion
from shellpga.core.model.polyhedron import (
    alpha_from_coordinates,
    check_alpha,
    coordinates_from_alpha,
)
from shellpga.core.solvers.gauge import rigid_fields
from shellpga.core.use import projection, rescaling
from shellpga.core.use.closeness import VertexCloseness
from shellpga.core.use.local_projection import local_projection, project_l1_ball

# the module, not the function of that name the package exports
local_module = importlib.import_module("shellpga.core.use.local_projection")


@pytest.fixture(scope="module")
def held_out():
    return tube_family(HELD_OUT_TUBE)[1][0]


def test_canonical_coordinates_round_trip():
    beta = np.array([0.3, -0.2, 0.0])
    alpha = alpha_from_coordinates(beta)
    # order (-J..-1, 1..J): p_-3, p_-2, p_-1, p_1, p_2, p_3
    np.testing.assert_array_equal(alpha, [0.0, 0.2, 0.0, 0.3, 0.0, 0.0])
    np.testing.assert_array_equal(coordinates_from_alpha(alpha), beta)
    with pytest.raises(ParameterError, match="sum to at most 1"):
        check_alpha([0.6, 0.6], 1)
    with pytest.raises(ParameterError, match=">= 0"):
        check_alpha([-0.1, 0.2], 1)
    with pytest.raises(ParameterError, match="2J = 4"):
        check_alpha([0.1, 0.2], 2)


def test_l1_ball_projection():
    rng = np.random.default_rng(1)
    for _ in range(20):
        v = rng.normal(size=5)
        p = project_l1_ball(v)
        assert np.abs(p).sum() <= 1 + 1e-12
        # optimality: no point of the ball is closer (random feasible points)
        for _ in range(20):
            w = rng.normal(size=5)
            w /= max(np.abs(w).sum(), 1.0)
            assert np.linalg.norm(v - p) <= np.linalg.norm(v - w) + 1e-12


def test_mean_projects_to_the_mean(tube_space):
    model = tube_space.model
    mean = tube_space.prolong(model.mean_coarse)
    p = project(tube_space, mean)
    np.testing.assert_array_equal(p.alpha, np.zeros(4))
    assert p.rho == 1.0
    np.testing.assert_allclose(p.mesh, mean, atol=1e-12)
    assert p.residual == pytest.approx(0.0, abs=1e-20)


def test_adjoint_gradient_matches_finite_differences(tube_space):
    """dW[s, q(beta)]/dbeta from the adjoint equations (27-28) against central differences."""
    poly, energy = tube_space.coarse_polyhedron, tube_space.coarse_energy
    s = tube_family(HELD_OUT_TUBE)[1][0][tube_space.model.kept]
    beta = np.array([0.25, -0.15])
    opts = ProjectionOptions().newton
    q, _ = poly.point(alpha_from_coordinates(beta), None, opts)
    T = poly.tangents(beta, q).reshape(2, -1)
    grad = T @ energy.grad2(s, q).ravel()
    h = 1e-5
    fd = np.zeros(2)
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        qp, _ = poly.point(alpha_from_coordinates(beta + e), q, opts)
        qm, _ = poly.point(alpha_from_coordinates(beta - e), q, opts)
        fd[j] = (energy.energy(s, qp) - energy.energy(s, qm)) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-5)
    # the tangents themselves: dq/dbeta up to a rigid motion (compare after alignment)
    qp, _ = poly.point(alpha_from_coordinates(beta + [h, 0]), q, opts)
    qm, _ = poly.point(alpha_from_coordinates(beta - [h, 0]), q, opts)
    from shellpga.core import align_rigidly

    faces = tube_space.model.coarse_faces
    dq = (align_rigidly(qp, q, faces) - align_rigidly(qm, q, faces)) / (2 * h)
    from shellpga.core.solvers.gauge import rigid_fields

    R = rigid_fields(q)
    resid = dq.ravel() - T[0]
    resid -= R @ np.linalg.lstsq(R, resid, rcond=None)[0]  # modulo infinitesimal rigid motions
    assert np.linalg.norm(resid) <= 1e-4 * np.linalg.norm(T[0])


@pytest.mark.parametrize("alpha", [[0.0, 0.3, 0.0, 0.2], [0.25, 0.0, 0.1, 0.0]])
def test_shape_made_on_the_model_projects_back(tube_space, alpha):
    """rho = 1 (a shape inside the scale the projection picks): alpha, rho and mesh recovered."""
    alpha = np.array(alpha)
    x = reconstruct(tube_space, alpha, 1.0, level="full")
    p = project(tube_space, x)
    assert p.rho == 1.0
    np.testing.assert_allclose(p.alpha, alpha, atol=2e-4)
    np.testing.assert_allclose(p.aligned_mesh, x, atol=1e-4)
    assert p.residual <= 1e-6 * p.mean_residual
    # reconstruct reproduces the projection from its (alpha, rho)
    again = reconstruct(tube_space, p.alpha, p.rho, level="full")
    np.testing.assert_allclose(again, p.mesh, atol=1e-6)


def test_opposite_corners_cancel_to_canonical_weights(tube_space):
    """p_-2 and p_2 together are about the mean: the projection names the point with one of
    each pair (alpha_-2 = 0.25 - 0.1, alpha_2 = 0), the canonical weights."""
    x = reconstruct(tube_space, [0.25, 0.0, 0.0, 0.1], 1.0, level="full")
    p = project(tube_space, x)
    np.testing.assert_allclose(p.alpha, [0.15, 0.0, 0.0, 0.0], atol=5e-4)
    assert p.residual <= 1e-4 * p.mean_residual


def test_polyhedron_terms_keep_the_weighted_energy(tube_space):
    """Canonical alpha: J + 1 terms (the mean, one corner a pair) with the same weighted energy
    and minimiser as all 2J + 1; alpha with both corners of a pair positive keeps all of them."""
    poly = tube_space.coarse_polyhedron
    energy, J = poly.energy, poly.J
    alpha = alpha_from_coordinates(np.array([-0.3, 0.0]))
    shapes, w = poly.terms(alpha)
    assert shapes.shape[0] == J + 1 and w.sum() == pytest.approx(1.0)
    q, _ = poly.point(alpha)

    def weighted(f, pairs):
        return sum(a * f(p, q) for a, p in pairs)

    every = list(zip(poly.weights(alpha), poly.shapes, strict=True))
    full = weighted(energy.energy, every)
    assert weighted(energy.energy, zip(w, shapes, strict=True)) == pytest.approx(full, rel=1e-14)
    assert np.linalg.norm(weighted(energy.grad2, every)) <= 1e-6 * poly.gradient_scale
    both = np.array([0.25, 0.0, 0.0, 0.1])
    assert poly.terms(both)[0].shape[0] == 2 * J + 1


def test_extrapolated_shape_projects_back(tube_space):
    """rho < 1: the mesh is recovered; its name is the projection's own scale (alpha / rho is
    about the same point of the tangent polyhedron)."""
    alpha, rho = np.array([0.0, 0.3, 0.0, 0.2]), 0.6
    x = reconstruct(tube_space, alpha, rho, level="full")
    p = project(tube_space, x)
    assert p.residual <= 1e-4 * p.mean_residual
    np.testing.assert_allclose(p.aligned_mesh, x, atol=2e-3)
    np.testing.assert_allclose(p.alpha / p.rho, alpha / rho, atol=0.05)
    np.testing.assert_allclose(
        reconstruct(tube_space, p.alpha, p.rho, level="full"), p.mesh, atol=1e-6
    )


def test_projection_is_rigid_invariant(tube_space, held_out):
    p = project(tube_space, held_out)
    R, b = random_rigid_motion(np.random.default_rng(3), scale=2.0)
    q = project(tube_space, held_out @ R.T + b)
    np.testing.assert_allclose(q.alpha, p.alpha, atol=1e-6)
    assert q.rho == pytest.approx(p.rho, abs=1e-9)
    assert q.residual == pytest.approx(p.residual, rel=1e-6)
    np.testing.assert_allclose(q.aligned_mesh, p.aligned_mesh @ R.T + b, atol=1e-6)


def test_projection_is_never_worse_than_the_mean(tube_space, held_out):
    training = tube_family(*MODEL_TUBES)[1]
    for s in [held_out, *training]:
        p = project(tube_space, s)
        assert p.residual <= p.mean_residual
        assert p.stats.residual_coarse < 0.5 * p.stats.mean_residual_coarse
        assert 0.0 < p.rho <= 1.0 and np.all(p.alpha >= 0) and p.alpha.sum() <= 1.0


def test_a_failed_rescaling_gives_the_mean_and_says_why(tube_space, held_out):
    """The mean guard: where the rescaling failed (no P), the mean (alpha = 0, rho = 1)."""
    s = tube_space.restrict(held_out)
    mean = tube_space.coarse_polyhedron.mean
    choice = projection._ScaledLocal(0.5, s, None)
    failed = projection._Rescaled(
        choice, np.full(tube_space.J, 0.1), s, None, None, SolverError("injected")
    )
    stats = projection.ProjectionStats()
    out = projection._never_worse_than_mean(tube_space, s, failed, ProjectionOptions(), stats)
    assert stats.fell_back_to_mean and "rescaling failed (injected)" in stats.message
    assert out.choice.rho == 1.0 and not out.beta.any() and out.P is mean
    assert stats.residual_coarse == stats.mean_residual_coarse > 0


def test_a_projection_closer_than_the_mean_passes_the_mean_guard(tube_space, held_out):
    s = tube_space.restrict(held_out)
    p = project(tube_space, s)
    choice = projection._ScaledLocal(p.rho, p.scaled, None)
    result = projection._Rescaled(choice, p.beta, p.local, p.coarse, p.path, None)
    stats = projection.ProjectionStats()
    out = projection._never_worse_than_mean(tube_space, s, result, ProjectionOptions(), stats)
    assert out is result and not stats.fell_back_to_mean
    assert stats.residual_coarse == pytest.approx(p.stats.residual_coarse, rel=1e-12)


def test_a_warm_scale_far_too_small_is_chosen_afresh(tube_space, held_out):
    """A warm start whose scale leaves most of C^J unused is dropped: the projection is the cold
    one."""
    cold = project(tube_space, held_out)
    tiny = dataclasses.replace(cold, rho=0.01 * cold.rho, scaled=None)
    s = tube_space.restrict(held_out)
    stats = projection.ProjectionStats()
    options = ProjectionOptions()
    assert projection._scaled_local_projection(tube_space, s, options, tiny, stats, []) is None
    again = project(tube_space, held_out, warm=tiny)
    np.testing.assert_allclose(again.alpha, cold.alpha, rtol=0, atol=1e-12)
    assert again.rho == cold.rho


def test_local_projection_reports_the_boundary(tube_space):
    """A shape 2.5 times farther out than p_-1: unscaled (rho = 1) it projects onto the boundary
    |beta|_1 = 1 of C^J, which is what makes `project` shrink rho."""
    far = reconstruct(tube_space, [0.0, 1.0, 0.0, 0.0], 0.4, level="coarse")
    loc = local_projection(tube_space.coarse_polyhedron, far)
    assert loc.on_boundary
    assert np.abs(loc.beta).sum() == pytest.approx(1.0, abs=1e-9)
    p = project(tube_space, far)
    assert p.rho < 1.0 and p.alpha.sum() < 1.0
    assert p.residual <= 1e-3 * p.mean_residual


def test_reconstruct_levels(tube_space):
    alpha, rho = np.array([0.1, 0.0, 0.2, 0.0]), 0.8
    coarse = reconstruct(tube_space, alpha, rho, level="coarse")
    full = reconstruct(tube_space, alpha, rho, level="full")
    fine = reconstruct(tube_space, alpha, rho, level="fine")
    model = tube_space.model
    assert coarse.shape == (model.coarse_vertices, 3) and full.shape == (model.vertices, 3)
    np.testing.assert_array_equal(full[model.kept], coarse)
    from shellpga.core import align_rigidly

    # the fine-level solve moves the shape by much less than its size
    diff = align_rigidly(fine, full, model.faces) - full
    assert np.sqrt(np.mean(np.sum(diff**2, 1))) < 0.05 * np.ptp(full, axis=0).max()


def test_bad_input_is_rejected(tube_space, held_out):
    with pytest.raises(TopologyMismatchError, match="vertices"):
        project(tube_space, held_out[:-1])
    bad = held_out.copy()
    bad[5, 1] = np.nan
    with pytest.raises(NonFiniteError):
        project(tube_space, bad)
    with pytest.raises(ParameterError, match="rho"):
        reconstruct(tube_space, np.zeros(4), 0.0)
    with pytest.raises(ParameterError, match="rho"):
        reconstruct(tube_space, np.zeros(4), 1.5)
    with pytest.raises(ParameterError, match="alpha"):
        reconstruct(tube_space, [0.7, 0.7, 0.0, 0.0], 1.0)
    with pytest.raises(ParameterError, match="level"):
        reconstruct(tube_space, np.zeros(4), 1.0, level="medium")
    with pytest.raises(ParameterError, match="kappa"):
        ProjectionOptions(kappa=0.0)
    with pytest.raises(ParameterError, match="metric"):
        ProjectionOptions(metric="l2")


# --- the vertex metric (ProjectionOptions.metric = "vertex") ------------------------------------

VERTEX = ProjectionOptions(metric="vertex")


def test_vertex_closeness_derivatives_match_finite_differences(tube_space, held_out):
    """grad V against central differences of V; near s (small residual) the Gauss-Newton Hessian
    M - M F (F^T M F)^-1 F^T M against differences of grad V along a non-rigid direction."""
    poly = tube_space.coarse_polyhedron
    s = tube_space.restrict(held_out)
    rng = np.random.default_rng(5)
    for q, hessian_tol in ((poly.corners[0], None), (s + 1e-3 * rng.normal(size=s.shape), 0.02)):
        V = VertexCloseness(poly.energy, s, poly.mean)
        g, H = V.derivatives(q)
        direction = rng.normal(size=q.shape)
        h = 1e-6
        fd = (V.value(q + h * direction) - V.value(q - h * direction)) / (2 * h)
        assert fd == pytest.approx(g @ direction.ravel(), rel=1e-6)
        if hessian_tol is not None:
            fields = rigid_fields(q)
            d = (
                direction.ravel()
                - fields @ np.linalg.lstsq(fields, direction.ravel(), rcond=None)[0]
            )
            g_plus = V.derivatives(q + h * d.reshape(q.shape))[0]
            g_minus = V.derivatives(q - h * d.reshape(q.shape))[0]
            fd_hessian = (g_plus - g_minus) / (2 * h)
            hd = H @ d
            assert np.linalg.norm(fd_hessian - hd) <= hessian_tol * np.linalg.norm(hd)
    # a rigid motion of q leaves V unchanged, and the operator annihilates the rigid fields
    q = poly.corners[1]
    R, b = random_rigid_motion(np.random.default_rng(6), scale=1.0)
    V = VertexCloseness(poly.energy, s, poly.mean)
    assert V.value(q @ R.T + b) == pytest.approx(V.value(q), rel=1e-9)
    F = rigid_fields(q)
    assert np.abs(V.derivatives(q)[1] @ F).max() <= 1e-10 * np.abs(F).max()


@pytest.mark.parametrize("alpha", [[0.0, 0.3, 0.0, 0.2], [0.25, 0.0, 0.1, 0.0]])
def test_vertex_metric_recovers_a_shape_made_on_the_model(tube_space, alpha):
    alpha = np.array(alpha)
    x = reconstruct(tube_space, alpha, 1.0, level="full")
    p = project(tube_space, x, VERTEX)
    np.testing.assert_allclose(p.aligned_mesh, x, atol=1e-4)
    np.testing.assert_allclose(p.alpha / p.rho, alpha, atol=2e-3)
    assert p.stats.vertex_distance_coarse <= 1e-4 * p.stats.mean_vertex_distance_coarse
    np.testing.assert_allclose(
        reconstruct(tube_space, p.alpha, p.rho, level="full"), p.mesh, atol=1e-6
    )


def test_vertex_metric_is_rigid_invariant_and_never_worse_than_the_mean(tube_space, held_out):
    """The same (alpha, rho) for a rigidly moved input; the vertex distance to the held-out
    shape no larger than the mean's, nor than the energy projection's (what it minimises)."""
    p = project(tube_space, held_out, VERTEX)
    R, b = random_rigid_motion(np.random.default_rng(3), scale=2.0)
    q = project(tube_space, held_out @ R.T + b, VERTEX)
    np.testing.assert_allclose(q.alpha, p.alpha, atol=1e-6)
    assert q.rho == pytest.approx(p.rho, abs=1e-9)
    assert not p.stats.fell_back_to_mean
    assert p.stats.vertex_distance_coarse < p.stats.mean_vertex_distance_coarse
    by_energy = project(tube_space, held_out)
    mean = tube_space.coarse_polyhedron.mean
    V = VertexCloseness(tube_space.coarse_energy, tube_space.restrict(held_out), mean)
    assert p.stats.vertex_distance_coarse <= V.distance(by_energy.coarse) * (1 + 1e-6)


def test_vertex_metric_falls_back_to_the_energy_projection_then_the_mean(
    tube_space, held_out, monkeypatch
):
    """A vertex scale that cannot be rescaled gets the energy's projection; when no rescaling
    succeeds, the mean, with finite distances (the mean's) in its statistics."""

    real = projection.rescale_path
    energy_rho = project(tube_space, held_out).rho
    calls = []

    def first_fails(energy, mean, q, t, *args, **kwargs):
        calls.append(t)
        if len(calls) == 1:
            raise SolverError("injected rescaling failure")
        return real(energy, mean, q, t, *args, **kwargs)

    monkeypatch.setattr(projection, "rescale_path", first_fails)
    p = project(tube_space, held_out, VERTEX)
    assert len(calls) == 2 and "the energy's projection" in p.stats.message
    assert p.rho == pytest.approx(energy_rho) and not p.stats.fell_back_to_mean
    energy = project(tube_space, held_out)
    np.testing.assert_allclose(p.alpha, energy.alpha, atol=1e-9)

    def always_fails(*args, **kwargs):
        raise SolverError("injected rescaling failure")

    monkeypatch.setattr(projection, "rescale_path", always_fails)
    p = project(tube_space, held_out, VERTEX)
    assert p.stats.fell_back_to_mean and p.rho == 1.0
    assert np.isfinite(p.stats.vertex_distance_coarse)
    assert p.stats.vertex_distance_coarse == p.stats.mean_vertex_distance_coarse


def test_vertex_walk_returns_the_smallest_scale_that_rescales(tube_space, monkeypatch):
    """`_vertex_walk` from scale 1 (s itself, whose vertex-closest point lies beyond C^J):
    vertex-closest points at 1, 0.7, 0.7^2, ..., each rescaled. Where rescaling fails below a
    scale it returns the last scale above it, with that scale's vertex-closest point and its
    rescaling; with no failure it stops at the first point inside C^J."""

    far = tube_family((1.5, -0.3))[1][0]
    s = tube_space.restrict(far)
    poly, energy = tube_space.coarse_polyhedron, tube_space.coarse_energy
    start = local_projection(poly, s)  # the energy's, at rho = 1: on the boundary
    assert start.on_boundary
    choice = projection._ScaledLocal(1.0, s, start)
    factor = projection.VERTEX_WALK_FACTOR

    stats = projection.ProjectionStats()
    rho, s_loc, local, P, path = projection._vertex_walk(tube_space, s, choice, 1e-3, VERTEX, stats)
    assert not local.on_boundary and stats.vertex_walk_scales >= 2
    steps = round(np.log(rho) / np.log(factor))
    assert rho == pytest.approx(factor**steps) and steps == stats.vertex_walk_scales - 1
    np.testing.assert_allclose(path[-1], P)
    # the walk's point is the vertex-closest one at its scale
    fresh = local_projection(poly, s_loc, options=VERTEX)
    np.testing.assert_allclose(local.beta, fresh.beta, atol=1e-5)

    real = projection.rescale_path
    cap = 1.01 / factor ** (steps - 1)  # the walk's last scale fails, the one before rescales

    def fails_beyond_cap(energy, mean, q, t, *args, **kwargs):
        if t > cap:
            raise SolverError("injected rescaling failure")
        return real(energy, mean, q, t, *args, **kwargs)

    monkeypatch.setattr(projection, "rescale_path", fails_beyond_cap)
    capped = projection._vertex_walk(
        tube_space, s, choice, 1e-3, VERTEX, projection.ProjectionStats()
    )
    assert capped[0] == pytest.approx(factor ** (steps - 1))
    assert capped[2].on_boundary
    expected = real(
        energy, poly.mean, capped[2].q, 1.0 / capped[0], tube_space.rescale_step(VERTEX), VERTEX
    )
    np.testing.assert_allclose(capped[3], expected[-1], atol=1e-8)
    # no scale lies between the energy's and the failed one: nothing to walk
    assert (
        projection._vertex_walk(tube_space, s, choice, 1.0, VERTEX, projection.ProjectionStats())
        is None
    )
    # warm-started from the vertex search's first local projection (stopped at the boundary)
    monkeypatch.setattr(projection, "rescale_path", real)
    first = local_projection(poly, s, start.beta, start.q, VERTEX, stop_at_boundary=True)
    assert first.on_boundary
    warm = projection._vertex_walk(
        tube_space, s, choice, 1e-3, VERTEX, projection.ProjectionStats(), first
    )
    assert warm[0] == pytest.approx(rho)
    np.testing.assert_allclose(warm[2].beta, local.beta, atol=1e-5)


def test_rescale_path_tries_each_refinement_then_raises(tube_space, monkeypatch):
    """A rescaling whose shooting fails is tried again with N times each of `refinements`
    (1, 2, 4 by default; the vertex walk's 1, 2), then raises naming the failure."""

    energy, poly = tube_space.coarse_energy, tube_space.coarse_polyhedron
    beta = np.zeros(poly.J)
    beta[0] = 0.5
    q = poly.point(alpha_from_coordinates(beta))[0]
    step = 0.25 * np.sqrt(energy.energy(poly.mean, q))  # 1/rho = 2: N = 8 steps at least
    firsts = []

    def fails(energy, s0, s1, **kwargs):
        firsts.append(len(firsts))
        raise SolverError("injected shooting failure")

    monkeypatch.setattr(rescaling, "shoot_forward", fails)
    for refinements in (rescaling.RESCALE_REFINEMENTS, projection.VERTEX_WALK_REFINEMENTS):
        firsts.clear()
        with pytest.raises(SolverError, match="injected shooting failure"):
            rescaling.rescale_path(energy, poly.mean, q, 2.0, step, refinements=refinements)
        assert len(firsts) == len(refinements)
    assert rescaling.RESCALE_REFINEMENTS == (1, 2, 4)


class _LinearPolyhedron:
    """q[beta] = sum_j beta_j D_j: the polyhedron interface with points linear in beta."""

    def __init__(self, D):
        self.D, self.J, self.energy = D, D.shape[0], None
        self.mean = np.zeros(D.shape[1:])

    def point(self, alpha, q0=None, options=None):
        return np.tensordot(coordinates_from_alpha(alpha), self.D, 1), None

    def tangents(self, beta, q):
        return self.D


class _LowCurvature:
    """f(q) = f* + |q - x*|^2 / 2 with a Gauss-Newton curvature 1/1.9 of the true one: every
    full step lands at -0.9 times the error, so f - f* shrinks by 0.81 a step while the model
    keeps predicting 1.9 (f - f*) (what the cactus's vertex-ordered models showed)."""

    def __init__(self, x_star, f_star):
        self.x_star, self.f_star = x_star, f_star

    def value(self, q):
        return self.f_star + 0.5 * float(np.sum((q - self.x_star) ** 2))

    def derivatives(self, q):
        return (q - self.x_star).ravel(), np.eye(q.size) / 1.9


def test_local_projection_stops_where_f_stalls(monkeypatch):
    """Three accepted steps in a row that move f by less than 1e-5 f: converged, near the
    minimiser. Without that rule the same solve runs into its 50-iteration cap and raises (the
    predicted decrease stays above tol * f for 58 steps)."""
    from shellpga.core.errors import ConvergenceError

    rng = np.random.default_rng(8)
    D = rng.normal(size=(2, 4, 3))
    beta_star = np.array([0.3, -0.2])
    x_star = np.tensordot(beta_star, D, 1)
    poly = _LinearPolyhedron(D)
    monkeypatch.setattr(local_module, "closeness", lambda *args: _LowCurvature(x_star, 1.0))
    delta = np.linalg.lstsq(D.reshape(2, -1).T, rng.normal(size=12), rcond=None)[0]
    offset = np.tensordot(delta, D, 1)
    start = beta_star + delta * np.sqrt(2e-3 / np.sum(offset**2))  # f - f* = 1e-3
    result = local_projection(poly, None, start)
    assert result.converged and not result.on_boundary and result.iterations < 30
    assert result.energy - 1.0 < 1e-4
    np.testing.assert_allclose(result.beta, beta_star, atol=1e-2)
    monkeypatch.setattr(local_module, "STALL_ITERATIONS", 10**9)
    with pytest.raises(ConvergenceError, match="did not converge in 50"):
        local_projection(poly, None, start)
