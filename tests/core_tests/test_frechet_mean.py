"""Discrete Fréchet mean over a spider of K-geodesics, and the elastic average it starts from."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_data, tube_family
from shellpga.core import (
    ConvergenceError,
    ParameterError,
    ShellEnergy,
    align_rigidly,
    elastic_average,
    euler_lagrange_residual,
    geodesic,
    load_mesh_set,
)
from shellpga.core.executors.executor import LocalExecutor
from shellpga.core.mesh.rigid import random_rigid_motion
from shellpga.core.mesh.topology import lumped_masses
from shellpga.core.statistics.frechet_mean import frechet_mean
from shellpga.core.statistics.pga import (
    centred_gram,
    energy_gram_matrix,
    gram_matrix,
    principal_variations,
    spectrum,
)


@pytest.fixture(scope="module")
def tubes():
    """Three tubes on one connectivity."""
    return tube_family((0.0, 0.0), (1.0, 0.4), (0.5, -0.3))


@pytest.fixture(scope="module")
def spider4(tubes):
    energy, shapes = tubes
    return frechet_mean(energy, shapes, K=4)


def test_rigid_copies_have_that_shape_as_mean(tubes):
    energy, shapes = tubes
    rng = np.random.default_rng(5)
    copies = []
    for _ in range(4):
        R, t = random_rigid_motion(rng, scale=3.0)
        copies.append(shapes[2] @ R.T + t)
    spider = frechet_mean(energy, np.stack(copies), K=2)
    assert spider.functional < 1e-12
    assert np.abs(align_rigidly(spider.mean, shapes[2]) - shapes[2]).max() < 1e-7


def test_two_shapes_mean_is_the_geodesic_midpoint(tubes):
    energy, shapes = tubes
    a, b = shapes[0], shapes[1]
    spider = frechet_mean(energy, np.stack([a, b]), K=2)
    midpoint = geodesic(energy, a, b, K=4).nodes[2]
    # Arms run towards the mean, the geodesic from a to b: W is not symmetric, so the two agree to
    # third order in the distance (measured 5.7e-4 of the shapes' difference).
    err = np.abs(align_rigidly(spider.mean, midpoint) - midpoint).max() / np.abs(a - b).max()
    assert err < 2e-3


def test_spider_solves_the_euler_lagrange_equations(tubes, spider4):
    energy, shapes = tubes
    assert spider4.K == 4
    assert spider4.arm_residuals.max() < 1e-8
    assert spider4.mean_residual < 1e-8
    np.testing.assert_array_equal(spider4.inputs, shapes)
    np.testing.assert_array_equal(spider4.arms[:, -1], np.broadcast_to(spider4.mean, shapes.shape))
    # The functional decreases along the cascade K = 1, 2, 4 and its rounds.
    values = [v for _, v, _ in spider4.history]
    assert np.all(np.diff(values) <= 1e-15)


def test_k1_mean_is_the_elastic_average(tubes):
    energy, shapes = tubes
    spider = frechet_mean(energy, shapes, K=1)
    average, _ = elastic_average(energy, shapes)
    assert np.abs(align_rigidly(spider.mean, average) - average).max() < 1e-8
    assert spider.functional == pytest.approx(
        np.mean([energy.energy(s, spider.mean) for s in shapes]), rel=1e-12
    )


def test_executor_with_threads_gives_the_same_mean(tubes, spider4):
    energy, shapes = tubes
    spider = frechet_mean(energy, shapes, K=4, executor=LocalExecutor(workers=2))
    assert np.abs(spider.mean - spider4.mean).max() < 1e-9


def test_failed_reflections_fall_back_to_the_variational_one(tubes, spider4, monkeypatch):
    """Where shooting cannot reflect a point at the mean, principal_variations uses the
    variational reflection and says where; where that fails too, an arm node drops out of the
    modes that weigh it negatively, and a variation that cannot be reflected is an error."""
    import shellpga.core.statistics.pga as pga
    from shellpga.core.errors import SolverError

    energy, _ = tubes
    fractions = []
    exact = principal_variations(energy, spider4, 2, progress=fractions.append)
    assert exact.approximate == pga.ApproximateReflections()
    assert fractions == sorted(fractions) and fractions[-1] == pytest.approx(1.0)
    vectors = exact.spectrum.eigenvectors[:, :2]
    negative = tuple(int(i) for i in np.flatnonzero((vectors < 0).any(axis=1)))
    size = np.abs(spider4.arms[:, 0] - spider4.mean).max()

    def fails(*args, **kwargs):
        raise SolverError("shooting line search stalled (simulated)")

    monkeypatch.setattr(pga, "reflect", fails)
    approx = principal_variations(energy, spider4, 2)
    assert approx.approximate.variational == negative and approx.approximate.dropped == ()
    assert approx.approximate.variations == (1, 2)
    assert all("simulated" in r for r in approx.approximate.reasons)
    for name in ("variations", "reflections"):
        a, b = getattr(approx, name), getattr(exact, name)
        assert np.all(np.isfinite(a)) and np.abs(a - b).max() < 0.1 * size

    # neither reflection exists for the arm nodes: they drop out, the variations still reflect
    near = [spider4.arms[i, -2] for i in range(spider4.arms.shape[0])]
    real_variational = pga.variational_reflection

    def fails_on_arm_nodes(energy, mean, p, options=None, **kwargs):
        if any(np.array_equal(p, a) for a in near):
            raise SolverError("unbounded (simulated)")
        return real_variational(energy, mean, p, options, **kwargs)

    monkeypatch.setattr(pga, "variational_reflection", fails_on_arm_nodes)
    dropped = principal_variations(energy, spider4, 2)
    assert dropped.approximate.dropped == negative and dropped.approximate.variational == ()
    negative_weight = np.abs(np.minimum(vectors[list(negative)], 0.0)).sum(axis=0)
    expected = (negative_weight / np.abs(vectors).sum(axis=0)).max()
    assert dropped.approximate.dropped_weight == pytest.approx(expected)
    assert np.all(np.isfinite(dropped.variations)) and np.all(np.isfinite(dropped.reflections))

    monkeypatch.setattr(pga, "variational_reflection", fails)
    with pytest.raises(SolverError, match=r"variation\(s\) \[1, 2\] cannot be reflected"):
        principal_variations(energy, spider4, 2)


def test_k_not_a_power_of_two(tubes):
    energy, shapes = tubes
    spider = frechet_mean(energy, shapes[:2], K=3)
    assert spider.K == 3 and spider.arm_residuals.max() < 1e-8


def test_alternating_only_reports_non_convergence(tubes):
    energy, shapes = tubes
    with pytest.raises(ConvergenceError, match="alternating rounds"):
        frechet_mean(energy, shapes, K=2, alternating_rounds=2, coupled=False)


def test_bad_weights_are_rejected(tubes):
    energy, shapes = tubes
    with pytest.raises(ParameterError):
        frechet_mean(energy, shapes, K=2, weights=[1.0, -1.0, 1.0])
    with pytest.raises(ParameterError):
        frechet_mean(energy, shapes, K=2, weights=[0.0, 0.0, 0.0])
    with pytest.raises(ParameterError):
        frechet_mean(energy, shapes, K=0)


@pytest.mark.slow
def test_cactus_elastic_average_test_vector():
    """GOAST: min_m sum_i W[cactus_i, m], i = 0..9, unit weights, reaches 1.5108733563e-1."""
    root = require_data("goast/cactus")
    shapes, topology = load_mesh_set([root / f"cactus{i}.ply" for i in range(10)])
    energy = ShellEnergy(topology)
    _, report = elastic_average(energy, shapes, weights=np.ones(10))
    assert report.energy == pytest.approx(1.5108733563e-1, rel=1e-6)
    assert report.gradient_norm < 1e-8


# --- Gram matrix, spectrum, principal variations --------------------------------------------------


def test_gram_matrix_is_symmetric_psd_and_rigid_invariant(tubes, spider4):
    energy, shapes = tubes
    G = gram_matrix(energy, spider4)
    np.testing.assert_array_equal(G, G.T)
    eig = np.linalg.eigvalsh(G)
    # PSD up to the time discretisation (at K = 4 eq. 11 alone has an eigenvalue of -2.8e-4 of the
    # largest); centred, the weights are an exact null direction (the logs sum to zero)
    assert eig.min() > -1e-3 * eig.max()
    weights = spider4.weights / spider4.weights.sum()
    assert np.abs(G @ weights).max() < 1e-12 * eig.max()
    raw = energy_gram_matrix(energy, spider4)
    assert np.abs(raw @ weights).max() > 1e-4 * eig.max()  # uncentred, it is not
    rng = np.random.default_rng(11)
    moved = []
    for s in shapes:
        R, t = random_rigid_motion(rng, scale=2.0)
        moved.append(s @ R.T + t)
    G_moved = gram_matrix(energy, frechet_mean(energy, np.stack(moved), K=4))
    assert np.abs(G_moved - G).max() < 1e-7 * np.abs(G).max()


def test_centred_gram_is_the_gram_matrix_of_the_centred_vectors():
    """centred_gram(X X^T, w) = (X - 1 xbar^T)(X - 1 xbar^T)^T with xbar = sum_i w_i x_i / sum w:
    a common offset of the vectors leaves no trace, w becomes a null vector, and the other
    eigenvectors are orthogonal to w."""
    rng = np.random.default_rng(4)
    X = rng.normal(size=(6, 9))
    w = rng.uniform(0.5, 2.0, size=6)
    xbar = (w / w.sum()) @ X
    expected = (X - xbar) @ (X - xbar).T
    np.testing.assert_allclose(centred_gram(X @ X.T, w), expected, atol=1e-12)
    offset = X + 3.0 * rng.normal(size=9)  # the same vectors about another origin
    np.testing.assert_allclose(centred_gram(offset @ offset.T, w), expected, atol=1e-10)
    spec = spectrum(centred_gram(X @ X.T, w))
    assert spec.eigenvalues[-1] < 1e-12 * spec.eigenvalues[0]
    np.testing.assert_allclose(spec.eigenvectors[:, :-1].T @ w, 0.0, atol=1e-10)


def test_rigid_copies_give_zero_gram_and_no_variations(tubes):
    energy, shapes = tubes
    rng = np.random.default_rng(2)
    copies = []
    for _ in range(3):
        R, t = random_rigid_motion(rng)
        copies.append(shapes[1] @ R.T + t)
    spider = frechet_mean(energy, np.stack(copies), K=2)
    assert np.abs(gram_matrix(energy, spider)).max() < 1e-10
    with pytest.raises(ParameterError, match="modes of variation"):
        principal_variations(energy, spider, J=1)


def test_principal_variations_and_reflections_form_3_geodesics(tubes, spider4):
    energy, _ = tubes
    pv = principal_variations(energy, spider4, J=2)
    assert pv.variations.shape == (2,) + spider4.mean.shape
    lam = pv.spectrum.eigenvalues
    assert np.all(np.diff(lam) <= 0) and lam[1] > 0
    assert pv.spectrum.compactness[-1] == pytest.approx(1.0)
    for p, r in zip(pv.variations, pv.reflections, strict=True):
        chain = np.stack([r, spider4.mean, p])
        scale = np.linalg.norm(energy.grad1(spider4.mean, p))
        assert np.linalg.norm(euler_lagrange_residual(energy, chain)) < 1e-8 * max(scale, 1.0)
        # a variation is a genuine deformation of the mean, of the size of one arm step
        assert energy.energy(spider4.mean, p) > 0
    with pytest.raises(ParameterError, match="J must be"):
        principal_variations(energy, spider4, J=3)


def test_principal_variations_from_a_given_gram_matrix(tubes, spider4):
    """gram=: eq. 11's matrix gives the default variations; another (the identity: every arm
    node its own mode, in its index order) weighs eq. 14 by its eigenvectors; a matrix of the
    wrong shape or not symmetric is an error."""
    energy, _ = tubes
    default = principal_variations(energy, spider4, J=2)
    given = principal_variations(energy, spider4, J=2, gram=gram_matrix(energy, spider4))
    np.testing.assert_allclose(given.variations, default.variations, atol=1e-12)
    n = spider4.arms.shape[0]
    weights = np.diag(np.arange(n, 0, -1.0))  # distinct eigenvalues: mode j is arm node j
    single = principal_variations(energy, spider4, J=1, gram=weights)
    a0 = spider4.arms[0, -2]  # the variation is that node, up to a rigid motion
    assert energy.energy(a0, single.variations[0]) <= 1e-10 * energy.energy(spider4.mean, a0)
    for bad in (np.eye(n + 1), np.triu(np.ones((n, n)))):
        with pytest.raises(ParameterError, match="gram must be"):
            principal_variations(energy, spider4, J=1, gram=bad)


@pytest.fixture(scope="module")
def bends_and_stretches():
    """Two tubes bent by +-0.3 rad and two stretched by +-4 % along their axis, and their K = 1
    spider. Per unit of W a bend moves the vertices about three times as far as a stretch."""
    from conftest import TUBE_SIZE
    from shellpga.core import Topology
    from shellpga.core.mesh.demo_shapes import tube_faces, tube_vertices

    shapes = np.stack(
        [tube_vertices(*TUBE_SIZE, bend=b) for b in (0.3, -0.3)]
        + [tube_vertices(*TUBE_SIZE, length=4.0 * f) for f in (1.04, 0.96)]
    )
    energy = ShellEnergy(Topology.from_faces(tube_faces(*TUBE_SIZE), shapes.shape[1]))
    return energy, shapes, frechet_mean(energy, shapes, K=1)


def _mass_product(energy, mean, X, Y):
    mass = np.repeat(lumped_masses(mean, energy.topology.faces), 3)
    return (X.reshape(len(X), -1) * mass) @ Y.reshape(len(Y), -1).T


def test_vertex_gram_matrix_is_psd_rigid_invariant_and_pca_like(tubes, spider4):
    """G_ij = K^2 / n <a_i - m, a_j - m>_M: symmetric PSD, unchanged by rigid motions of the
    inputs, and close to linear PCA's (1/n) <s_i - m, s_j - m>_M (the arm nodes next to the mean
    lie about 1/K of the way to the inputs)."""
    energy, shapes = tubes
    G = gram_matrix(energy, spider4, "vertex")
    np.testing.assert_array_equal(G, G.T)
    eig = np.linalg.eigvalsh(G)
    assert eig.min() > -1e-12 * eig.max() and eig.max() > 0
    m, faces = spider4.mean, energy.topology.faces
    D = np.stack([align_rigidly(s, m, faces) - m for s in shapes])
    pca = _mass_product(energy, m, D, D) / len(shapes)
    assert np.abs(G - pca).max() < 0.03 * np.abs(pca).max()  # 1.6 % measured
    rng = np.random.default_rng(12)
    moved = []
    for s in shapes:
        R, t = random_rigid_motion(rng, scale=2.0)
        moved.append(s @ R.T + t)
    G_moved = gram_matrix(energy, frechet_mean(energy, np.stack(moved), K=4), "vertex")
    assert np.abs(G_moved - G).max() < 1e-7 * np.abs(G).max()
    with pytest.raises(ParameterError, match="modes_by must be"):
        gram_matrix(energy, spider4, "euclid")
    with pytest.raises(ParameterError, match="modes_by must be"):
        principal_variations(energy, spider4, J=1, modes_by="euclid")


def test_vertex_gram_matrix_orders_large_vertex_motions_first(bends_and_stretches):
    """W ranks the stretch first (membrane strain everywhere), the vertex product the bend (its
    ends move far); the first vertex-ordered variation moves the mean along the bend."""
    energy, shapes, spider = bends_and_stretches
    by_energy = spectrum(gram_matrix(energy, spider)).eigenvectors[:, 0]
    by_vertex = spectrum(gram_matrix(energy, spider, "vertex")).eigenvectors[:, 0]
    assert np.abs(by_energy[:2]).sum() < 0.1 < np.abs(by_energy[2:]).sum()
    assert np.abs(by_vertex[2:]).sum() < 0.1 < np.abs(by_vertex[:2]).sum()
    pv = principal_variations(energy, spider, J=1, modes_by="vertex")
    m, faces = spider.mean, energy.topology.faces
    d = (align_rigidly(pv.variations[0], m, faces) - m)[None]
    bend = (align_rigidly(shapes[0], m, faces) - m)[None]
    cosine = _mass_product(energy, m, d, bend)[0, 0] / np.sqrt(
        _mass_product(energy, m, d, d)[0, 0] * _mass_product(energy, m, bend, bend)[0, 0]
    )
    assert abs(cosine) > 0.95


# --- solvers: Schur-complement coupled Newton, reduced Newton, direct coupled Newton --------------


def test_schur_and_direct_coupled_newton_reach_the_same_mean(tubes, spider4):
    """The default (one round per level, Schur-complement Newton) against the direct coupled
    Newton on the whole factorised system after three alternating rounds per level."""
    energy, shapes = tubes
    direct = frechet_mean(energy, shapes, K=4, method="direct")
    assert np.abs(align_rigidly(spider4.mean, direct.mean) - direct.mean).max() < 1e-8
    for spider in (spider4, direct):
        assert spider.arm_residuals.max() <= 1e-8
        assert spider.mean_residual <= 1e-8
    with pytest.raises(ParameterError, match="method"):
        frechet_mean(energy, shapes, K=2, method="lu")


def test_reduced_newton_on_the_mean_meets_the_stopping_rule(tubes, spider4):
    """Newton on F(m) with the arms relaxed at every step, from a one-round state at K = 4."""
    from shellpga.core.statistics.spider import Spider
    from shellpga.core.statistics.spider_newton import mean_newton

    energy, shapes = tubes
    rough = frechet_mean(energy, shapes, K=4, alternating_rounds=1, method="direct", coupled=True)
    start = Spider(energy, rough.weights, rough.arms.copy())
    # perturb the mean and re-run from there
    start.arms[:, -1] += 1e-3 * np.sin(np.arange(start.mean.size)).reshape(start.mean.shape)
    spider, report = mean_newton(energy, start, tol=1e-9)
    assert report.converged and report.iterations <= 10
    assert spider.arm_residuals.max() <= 1e-9 and spider.mean_residual <= 1e-9
    assert np.abs(align_rigidly(spider.mean, spider4.mean) - spider4.mean).max() < 1e-8
    values = [v for _, v, _ in spider.history]
    assert np.all(np.diff(values) <= 1e-15)


def test_schur_newton_descends_at_every_step(tubes, spider4):
    """The trust-region Schur-complement Newton from a mean pushed far off (arms not relaxed to
    it): the functional falls at every accepted step and it reaches the default solve's mean."""
    from shellpga.core.statistics.spider import Spider
    from shellpga.core.statistics.spider_newton import schur_newton

    energy, shapes = tubes
    start = Spider(energy, spider4.weights, spider4.arms.copy())
    push = 0.05 * np.sin(np.arange(start.mean.size)).reshape(start.mean.shape)
    start.arms[:, -1] += push * np.ptp(spider4.mean, axis=0)
    before = start.functional
    spider, report = schur_newton(energy, start, max_iter=60)
    assert report.converged, report.message
    values = [before] + [v for _, v, _ in spider.history]
    assert np.all(np.diff(values) <= 1e-12 * abs(values[0]))
    assert spider.arm_residuals.max() <= 1e-8 and spider.mean_residual <= 1e-8
    assert np.abs(align_rigidly(spider.mean, spider4.mean) - spider4.mean).max() < 1e-7


def test_schur_newton_past_round_off_converges_at_the_floor(tubes, spider4):
    """Asked for residuals <= 1e-300, the Schur-complement Newton stops where both residuals are
    at their round-off floor (eps | |Hess| |x| |), converged and saying so, on the mean."""
    from shellpga.core.statistics.spider import Spider
    from shellpga.core.statistics.spider_newton import schur_newton

    energy, _ = tubes
    start = Spider(energy, spider4.weights, spider4.arms.copy())
    start.arms[:, -1] += 1e-3 * np.sin(np.arange(start.mean.size)).reshape(start.mean.shape)
    spider, report = schur_newton(energy, start, tol=1e-300, max_iter=60)
    assert report.converged and "round-off floor" in report.message, report.message
    assert 0 < max(report.arm_residual, report.mean_residual) <= report.round_off_floor < 1e-10
    assert np.abs(align_rigidly(spider.mean, spider4.mean) - spider4.mean).max() < 1e-8


def test_a_midpoint_that_does_not_converge_names_its_arm():
    """The cascade's error says which input it could not join to the mean, and where."""
    from shellpga.core import NewtonOptions
    from shellpga.core.statistics.spider import refine_arm_task

    energy, shapes = tube_family((0.0, 0.0), (1.0, 0.5), (1.5, -0.5))
    arm = np.stack([shapes[2], shapes[0]])
    with pytest.raises(
        ConvergenceError, match=r"arm 2 \(from input shape 2\), midpoint 1 of 1 on the way to K = 2"
    ) as info:
        refine_arm_task(energy, NewtonOptions(max_iter=1), (2, arm))
    assert info.value.report is not None
