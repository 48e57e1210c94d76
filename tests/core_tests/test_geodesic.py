"""Discrete geodesic calculus: K-geodesics, shooting, interpolation for every t, exp/log, reflection."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_data, tube_family
from shellpga.core import (
    ConvergenceError,
    NewtonOptions,
    ParameterError,
    ShellEnergy,
    SolverError,
    TopologyMismatchError,
    discrete_exp,
    discrete_log,
    euler_lagrange_residual,
    geodesic,
    initial_path,
    interpolate,
    load_mesh_set,
    path_energy,
    reflect,
    rigid_constraint_matrix,
    shoot_backward,
    shoot_forward,
)
from shellpga.core.mesh.rigid import random_rigid_motion


@pytest.fixture(scope="module")
def tubes():
    """A straight tube and a bent, twisted one (192 vertices): (energy, a, b)."""
    energy, shapes = tube_family((0.0, 0.0), (1.0, 0.4))
    return energy, shapes[0], shapes[1]


@pytest.fixture(scope="module")
def tube_geodesic(tubes):
    energy, a, b = tubes
    return geodesic(energy, a, b, K=4, options=NewtonOptions(tol=1e-10))


def test_geodesic_keeps_end_points_and_solves_euler_lagrange(tubes, tube_geodesic):
    energy, a, b = tubes
    g = tube_geodesic
    assert g.report.converged
    np.testing.assert_array_equal(g.nodes[0], a)
    np.testing.assert_array_equal(g.nodes[-1], b)
    residual = euler_lagrange_residual(energy, g.nodes)
    scale = np.linalg.norm(energy.grad2(g.nodes[0], g.nodes[1]))
    for k in range(residual.shape[0]):
        assert np.linalg.norm(residual[k]) < 1e-10, f"node {k + 1}"
    assert g.residual < 1e-10 < scale


def test_geodesic_energy_not_above_blends(tubes, tube_geodesic):
    energy, a, b = tubes
    for init in ("linear", "rotation"):
        start = path_energy(energy, initial_path(energy, a, b, 4, init))
        assert tube_geodesic.path_energy <= start
    assert tube_geodesic.distance == pytest.approx(np.sqrt(tube_geodesic.path_energy))


def test_both_starts_reach_the_same_geodesic(tubes, tube_geodesic):
    energy, a, b = tubes
    g = geodesic(energy, a, b, K=4, init="linear", options=NewtonOptions(tol=1e-10))
    assert g.path_energy == pytest.approx(tube_geodesic.path_energy, rel=1e-9)


def test_gauge_constraints_hold_at_every_inner_node(tubes):
    energy, a, b = tubes
    start = initial_path(energy, a, b, 4, "rotation")
    g = geodesic(energy, a, b, K=4, init=start[1:-1])
    for k in range(1, 4):
        C = rigid_constraint_matrix(start[k], energy.topology.faces)
        assert np.abs(C @ (g.nodes[k] - start[k]).ravel()).max() < 1e-10


def test_shooting_reproduces_the_geodesic(tubes, tube_geodesic):
    energy, _, _ = tubes
    nodes = tube_geodesic.nodes
    size = np.ptp(nodes[0], axis=0).max()
    prev, cur = nodes[0], nodes[1]
    for k in range(2, 5):
        nxt, rep = shoot_forward(energy, prev, cur)
        assert rep.converged
        # compare modulo the rigid gauge
        err = np.abs(_aligned(nxt, nodes[k]) - nodes[k]).max() / size
        assert err < 1e-6, f"forward node {k}: {err}"
        prev, cur = cur, nxt
    back, _ = shoot_backward(energy, nodes[3], nodes[4])
    assert np.abs(_aligned(back, nodes[2]) - nodes[2]).max() / size < 1e-7


def _aligned(x, target):
    from shellpga.core import align_rigidly

    return align_rigidly(x, target)


def test_rigid_copy_has_zero_path_energy(tubes):
    energy, a, _ = tubes
    R, t = random_rigid_motion(np.random.default_rng(3), scale=2.0)
    g = geodesic(energy, a, a @ R.T + t, K=3)
    assert g.path_energy < 1e-14


def test_fractional_interpolation_lies_between_neighbours(tubes, tube_geodesic):
    energy, _, _ = tubes
    g = tube_geodesic
    for t in (0.1, 0.37, 0.6):
        m = int(np.floor(t * g.K))
        q = g.at(t)
        step = energy.energy(g.nodes[m], g.nodes[m + 1])
        assert 0 < energy.energy(g.nodes[m], q) < step
        assert 0 < energy.energy(q, g.nodes[m + 1]) < step
    # The nodes themselves come back exactly.
    np.testing.assert_array_equal(g.at(0.5), g.nodes[2])


def test_interpolation_is_monotone_in_t(tubes, tube_geodesic):
    energy, a, _ = tubes
    g = tube_geodesic
    values = [energy.energy(a, g.at(t)) for t in (0.1, 0.3, 0.5, 0.7, 0.9)]
    assert np.all(np.diff(values) > 0)


def test_extrapolation_forwards_and_backwards_satisfies_euler_lagrange(tubes, tube_geodesic):
    energy, _, _ = tubes
    g = tube_geodesic
    beyond = g.at(1.5)  # nodes 5 and 6
    before = g.at(-0.25)  # node -1
    chain = np.stack([g.node(-1), g.node(0), g.node(1)])
    np.testing.assert_array_equal(before, chain[0])
    assert np.linalg.norm(euler_lagrange_residual(energy, chain)) < 1e-9
    chain = np.stack([g.node(4), g.node(5), g.node(6)])
    np.testing.assert_array_equal(beyond, chain[2])
    assert np.linalg.norm(euler_lagrange_residual(energy, chain)) < 1e-9
    # Extrapolating keeps moving away: energy from the start grows.
    assert energy.energy(g.nodes[0], beyond) > energy.energy(g.nodes[0], g.nodes[-1])


def test_interpolate_function_matches_geodesic_nodes(tubes, tube_geodesic):
    energy, a, b = tubes
    q = interpolate(energy, a, b, 0.25, K=4)
    assert np.abs(q - tube_geodesic.nodes[1]).max() < 1e-6


def test_reflection_is_a_backward_shooting_step(tubes):
    energy, a, b = tubes
    mean = interpolate(energy, a, b, 0.5, K=2)
    r = reflect(energy, mean, b)
    chain = np.stack([r, mean, b])
    assert np.linalg.norm(euler_lagrange_residual(energy, chain)) < 1e-9
    # A reflection is about as far from the mean as the reflected shape.
    assert energy.energy(mean, r) == pytest.approx(energy.energy(mean, b), rel=0.2)


def test_reflection_falls_back_to_short_steps(tubes, monkeypatch):
    """When one backward shooting step fails, the reflection extrapolates the K-geodesic from the
    mean in K short steps: the same point up to the time discretisation."""
    import importlib

    # the module, not the function `geodesic` that shadows its name in shellpga.core
    geodesic_module = importlib.import_module("shellpga.core.geodesics.geodesic")

    energy, a, b = tubes
    mean = interpolate(energy, a, b, 0.5, K=2)
    one_step = reflect(energy, mean, b)
    real = geodesic_module.shoot_backward
    calls = []

    def fails_once(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise SolverError("shooting line search stalled (simulated)")
        return real(*args, **kwargs)

    monkeypatch.setattr(geodesic_module, "shoot_backward", fails_once)
    r = reflect(energy, mean, b)
    assert len(calls) == 3  # the failed step, then two short ones (K = 2)
    size = np.abs(b - mean).max()
    assert np.abs(_aligned(r, one_step) - one_step).max() < 0.05 * size

    def always_fails(*args, **kwargs):
        raise SolverError("simulated")

    monkeypatch.setattr(geodesic_module, "shoot_backward", always_fails)
    with pytest.raises(SolverError, match="reflection at the mean failed"):
        reflect(energy, mean, b)


def test_variational_reflection_is_second_order_close_to_the_reflection():
    """argmin_q 2 W[m, q] - W[p, q] against the shooting reflection of p at m: the difference is
    small against |p - m| and shrinks about fourfold when p is twice as close (second order)."""
    from shellpga.core.geodesics.geodesic import variational_reflection

    energy, shapes = tube_family((0.0, 0.0), (0.4, 0.1), (0.2, 0.05))
    m = shapes[0]
    errors, distances = [], []
    for p in shapes[1:]:
        exact = reflect(energy, m, p)
        approx = variational_reflection(energy, m, p)
        errors.append(np.abs(_aligned(approx, exact) - exact).max())
        distances.append(np.abs(p - m).max())
    assert errors[0] < 0.1 * distances[0]
    assert errors[1] / errors[0] < 0.4, errors


def test_variational_reflection_stops_when_running_off_below():
    """The objective 2 W[m, q] - W[p, q] starts at -W[p, m] (q = m); a floor above its first
    Newton iterate's value stops the solve at once with a clear error, not after Newton's cap."""
    from shellpga.core.geodesics.geodesic import variational_reflection

    energy, shapes = tube_family((0.0, 0.0), (0.4, 0.1))
    with pytest.raises(SolverError, match=r"after [12] Newton steps \(unbounded below\)"):
        variational_reflection(energy, shapes[0], shapes[1], unbounded_below=0.5)


def test_exp_inverts_log(tubes):
    energy, a, b = tubes
    v = discrete_log(energy, a, b, K=4, options=NewtonOptions(tol=1e-11))
    back = discrete_exp(energy, a, v, K=4)
    size = np.ptp(b, axis=0).max()
    assert np.abs(_aligned(back, b) - b).max() / size < 1e-6


def test_bad_parameters_are_rejected(tubes):
    energy, a, b = tubes
    with pytest.raises(ParameterError, match="K must be"):
        geodesic(energy, a, b, K=0)
    with pytest.raises(ParameterError, match="init must be"):
        geodesic(energy, a, b, K=2, init="spline")
    with pytest.raises(TopologyMismatchError):
        geodesic(energy, a, b[:-1], K=2)
    g = geodesic(energy, a, b, K=2)
    with pytest.raises(ParameterError, match="finite"):
        g.at(float("nan"))


def test_newton_that_cannot_converge_raises(tubes):
    energy, a, b = tubes
    with pytest.raises(ConvergenceError) as info:
        geodesic(energy, a, b, K=4, init="linear", options=NewtonOptions(tol=1e-12, max_iter=1))
    assert info.value.report.iterations == 1
    assert "no convergence" in str(info.value)


# --- real data ------------------------------------------------------------------------------------


def _cactus(*ids):
    root = require_data("goast/cactus")
    shapes, topology = load_mesh_set([root / f"cactus{i}.ply" for i in ids])
    return ShellEnergy(topology), shapes


@pytest.mark.slow
def test_defsphere_geodesic():
    root = require_data("goast/sphere")
    shapes, topology = load_mesh_set([root / "defSphere0.ply", root / "defSphere3.ply"])
    energy = ShellEnergy(topology)
    g = geodesic(energy, shapes[0], shapes[1], K=4)
    assert g.residual < 1e-8
    linear = path_energy(energy, initial_path(energy, shapes[0], shapes[1], 4, "linear"))
    assert g.path_energy <= linear


@pytest.mark.slow
def test_cactus_geodesic_test_vector():
    """GOAST: K = 4 geodesic cactus0 -> cactus1 (linear start, 6-constraint gauge) 3.2056969158e-2."""
    energy, shapes = _cactus(0, 1)
    g = geodesic(energy, shapes[0], shapes[1], K=4, init="linear")
    assert g.path_energy == pytest.approx(3.2056969158e-2, rel=1e-6)
    assert g.residual < 1e-8


@pytest.mark.slow
def test_rotation_start_on_the_most_distant_cactus_pair():
    """The most distant cactus pair (2, 8: largest W[i, j] + W[j, i] among the 15 poses), at the
    default unit of the CLI and of builds (sqrt of the pair's mean area): the rotation-aware
    start has less path energy than the vertex-linear blend (0.197 against 0.277) and Newton
    converges from it (25 steps; in the meshes' own units, L = 1, it takes about 300)."""
    from shellpga.core import reference_length

    in_mesh_units, shapes = _cactus(2, 8)
    a, b = shapes
    topology = in_mesh_units.topology
    energy = ShellEnergy(topology, length_scale=reference_length(shapes, topology.faces))
    linear = path_energy(energy, initial_path(energy, a, b, 4, "linear"))
    rotation = path_energy(energy, initial_path(energy, a, b, 4, "rotation"))
    assert rotation < 0.9 * linear
    g = geodesic(energy, a, b, K=4, init="rotation")
    assert g.residual < 1e-8
    assert g.path_energy <= rotation


def test_degenerate_start_is_refused_with_a_clear_error(tubes):
    energy, a, b = tubes
    inner = initial_path(energy, a, b, 2, "linear")[1:-1].copy()
    f = energy.topology.faces[0]
    inner[0, f[1]] = inner[0, f[0]]  # collapse one triangle of the start
    with pytest.raises(ConvergenceError, match="non-finite"):
        geodesic(energy, a, b, K=2, init=inner)


# --- the trust region and the unit of length ------------------------------------------------------


def test_every_accepted_step_decreases_the_energy_and_the_end_is_newton(tubes):
    """From the vertex-linear blend of a strongly bent, twisted pair (an indefinite start): the
    path energy falls at every accepted step (or moves at round-off only), and the last steps
    are exact Newton steps: the gradient falls faster than linearly."""
    energy, a, b = tubes
    c = tube_family((2.5, 1.2))[1][0]
    seen = []
    g = geodesic(energy, a, c, K=3, init="linear", callback=lambda r: seen.append(r.history[-1]))
    values = [f for f, _ in seen]
    assert len(values) == g.report.iterations + 1 > 3
    for before, after in zip(values, values[1:], strict=False):
        assert after <= before + 1e-12 * abs(before)
    grads = [gn for _, gn in seen]
    assert grads[-1] < 1e-3 * grads[-3]


class _Rosenbrock:
    """(1 - x)^2 + 100 (y - x^2)^2: a curved valley, the Hessian indefinite off it."""

    def value(self, z):
        x, y = z
        return (1 - x) ** 2 + 100 * (y - x * x) ** 2

    def gradient(self, z):
        x, y = z
        return np.array([-2 * (1 - x) - 400 * x * (y - x * x), 200 * (y - x * x)])

    def hessian(self, z):
        import scipy.sparse as sp

        x, y = z
        return sp.csr_matrix(np.array([[2 - 400 * (y - 3 * x * x), -400 * x], [-400 * x, 200.0]]))


def test_trust_region_on_an_indefinite_valley():
    """From (-1.2, 1) and from (0.5, -1) (where the Hessian is indefinite): the minimum (1, 1),
    every accepted step decreasing f, steps rejected and the shift raised on the way."""
    from shellpga.core.solvers.newton import newton_minimize

    for start in ((-1.2, 1.0), (0.5, -1.0)):
        seen = []
        x, report = newton_minimize(
            _Rosenbrock(),
            np.array(start),
            np.zeros(0, dtype=np.int64),
            NewtonOptions(tol=1e-10, max_iter=100),
            callback=lambda r, seen=seen: seen.append(r.energy),
        )
        assert np.abs(x - 1.0).max() < 1e-8
        assert all(after < before for before, after in zip(seen, seen[1:], strict=False))
        assert report.regularisations > 0


def test_round_off_floor_bounds_the_gradient_change_of_one_rounding(tubes, tube_geodesic):
    """eps | |H| |x| | at the tubes' geodesic bounds how far the path gradient moves when every
    coordinate moves by one rounding error (up to the gradient's own round-off), is above
    the gradient there, and scales with the mesh like the gradient does."""
    from shellpga.core.geodesics.path_energy import PathObjective
    from shellpga.core.solvers.newton import gradient_round_off

    energy, a, b = tubes
    x = tube_geodesic.nodes[1:-1].ravel()
    objective = PathObjective(energy, a, b, 4)
    floor = gradient_round_off(objective.hessian(x), x)
    g = objective.gradient(x)
    assert np.linalg.norm(g) < 0.5 * floor
    rng = np.random.default_rng(3)
    eps = np.finfo(np.float64).eps
    for _ in range(3):
        moved = x * (1 + eps * rng.choice([-1.0, 1.0], x.shape))
        assert 0 < np.linalg.norm(objective.gradient(moved) - g) <= 2 * floor
    scaled = ShellEnergy(energy.topology, length_scale=100.0)
    objective100 = PathObjective(scaled, 100 * a, 100 * b, 4)
    floor100 = gradient_round_off(objective100.hessian(100 * x), 100 * x)
    assert floor100 * 100 == pytest.approx(floor, rel=1e-9)


def test_a_tolerance_past_round_off_converges_at_the_floor(tubes, tube_geodesic):
    """Asked for |grad| <= 1e-300, Newton stops where the gradient is at its round-off floor,
    converged and saying so, on the geodesic solved to an attainable tolerance."""
    energy, a, b = tubes
    g = geodesic(energy, a, b, K=4, options=NewtonOptions(tol=1e-300))
    report = g.report
    assert report.converged and "round-off floor" in report.message
    assert 0 < report.gradient_norm <= report.round_off_floor
    np.testing.assert_allclose(g.nodes, tube_geodesic.nodes, atol=1e-9)


def test_scaled_meshes_give_the_scaled_geodesic(tubes):
    """With the unit of length scaled with the meshes (100 and 1/100): the same nodes scaled, the
    same path energy, the same Newton steps."""
    from shellpga.core import reference_length

    energy, a, b = tubes
    runs = []
    for scale in (1.0, 100.0, 0.01):
        unit = reference_length(scale * a, energy.topology.faces)
        W = ShellEnergy(energy.topology, length_scale=unit)
        runs.append((scale, geodesic(W, scale * a, scale * b, K=3)))
    _, base = runs[0]
    for scale, g in runs[1:]:
        assert g.report.iterations == base.report.iterations
        assert g.path_energy == pytest.approx(base.path_energy, rel=1e-9)
        assert np.abs(g.nodes / scale - base.nodes).max() < 1e-8 * np.ptp(a)


def test_unit_of_length_is_refused_when_not_positive(tubes):
    energy, _, _ = tubes
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ParameterError, match="length_scale"):
            ShellEnergy(energy.topology, length_scale=bad)


@pytest.mark.slow
def test_cat_pair_converges_at_defaults():
    """Sumner cat reference -> pose 5, K = 2, full resolution, default start and cap: it crosses
    folded hinges (the wrapped bending) and needs the trust region (the smallest-shift Newton
    stalled)."""
    from shellpga.core import reference_length

    root = require_data("sumner-cat-poses")
    shapes, topology = load_mesh_set([root / "reference.obj.gz", root / "0005.obj.gz"])
    W = ShellEnergy(topology, length_scale=reference_length(shapes[0], topology.faces))
    g = geodesic(W, shapes[0], shapes[1], K=2)
    L = W.length_scale
    # converged to the tolerance or to the gradient's round-off floor, whichever is larger
    # (the floor, eps | |H| |x| |, is 5e-8 here: a one-rounding move of x changes |grad| by that)
    floor = g.report.round_off_floor
    assert g.report.converged and g.report.gradient_norm <= max(1e-8 / L, floor)
    # The nodes are rigidly re-aligned after Newton: the same solution, but a rigid motion of the
    # inner node moves this residual by round-off (7e-9 to 2e-8 absolute here, measured)
    assert g.residual < max(5e-8 / L, 2 * floor)
    assert g.path_energy < path_energy(W, initial_path(W, shapes[0], shapes[1], 2, "rotation"))


def test_cascade_in_K_reaches_the_same_geodesic(tubes, tube_geodesic):
    """K = 4 from the K = 2 geodesic and its midpoints: the geodesic of the direct solve."""
    energy, a, b = tubes
    g = geodesic(energy, a, b, K=4, options=NewtonOptions(tol=1e-10), cascade=True)
    assert g.residual < 1e-10
    assert g.path_energy == pytest.approx(tube_geodesic.path_energy, rel=1e-9)
    from shellpga.core import align_rigidly

    for node, ref in zip(g.nodes, tube_geodesic.nodes, strict=True):  # each up to a rigid motion
        assert np.abs(align_rigidly(node, ref) - ref).max() < 1e-6 * np.ptp(a)


def test_coarse_to_fine_reaches_the_full_resolution_geodesic(tubes, tube_geodesic):
    """The coarse path only starts the fine solve: the result is the direct solve's geodesic."""
    from shellpga.core import align_rigidly, multiresolution_geodesic

    energy, a, b = tubes
    stages = []
    result = multiresolution_geodesic(
        energy,
        a,
        b,
        K=4,
        coarse_vertices=96,
        options=NewtonOptions(tol=1e-10),
        on_stage=stages.append,
    )
    assert stages == ["decimation", "coarse", "fine"]
    assert result.decimation.n_vertices <= 96 < a.shape[0]
    assert result.coarse.nodes.shape[1] == result.decimation.n_vertices
    assert result.coarse.report.converged and set(result.seconds) == {
        "decimation",
        "coarse",
        "fine",
    }
    g = result.geodesic
    assert g.residual < 1e-10
    assert g.path_energy == pytest.approx(tube_geodesic.path_energy, rel=1e-9)
    for node, ref in zip(g.nodes, tube_geodesic.nodes, strict=True):
        assert np.abs(align_rigidly(node, ref) - ref).max() < 1e-6 * np.ptp(a)
    # units: the pair and the energy's unit scaled by 100 give the same coarse mesh, the same
    # steps at both levels and the geodesic scaled by 100
    big = ShellEnergy(
        energy.topology, **{**energy.params, "length_scale": 100.0 * energy.length_scale}
    )
    scaled = multiresolution_geodesic(
        big, 100 * a, 100 * b, K=4, coarse_vertices=96, options=NewtonOptions(tol=1e-10)
    )
    assert np.array_equal(scaled.decimation.faces, result.decimation.faces)
    assert scaled.coarse.report.iterations == result.coarse.report.iterations
    assert scaled.geodesic.report.iterations == g.report.iterations
    assert scaled.geodesic.path_energy == pytest.approx(g.path_energy, rel=1e-8)


def test_coarse_to_fine_names_the_stage_that_failed(tubes):
    from shellpga.core import multiresolution_geodesic

    energy, a, b = tubes
    with pytest.raises(ParameterError, match="coarse_vertices"):
        multiresolution_geodesic(energy, a, b, K=4, coarse_vertices=2)
    with pytest.raises(ConvergenceError, match="the coarse geodesic"):
        multiresolution_geodesic(
            energy, a, b, K=4, coarse_vertices=96, options=NewtonOptions(max_iter=1)
        )
