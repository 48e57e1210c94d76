"""Whole model builds: decimation -> Fréchet mean -> Gram matrix and variations -> prolongation,
the model file of a real build, and the Gram matrix's convergence in K."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import MODEL_COARSE, MODEL_TUBES, tube_family
from shellpga.core import (
    BuildOptions,
    ParameterError,
    ShellEnergy,
    align_rigidly,
    build_model,
    euler_lagrange_residual,
    frechet_mean,
    gram_matrix,
    load_model,
    model_digest,
    save_model,
)
from shellpga.core.mesh.rigid import random_rigid_motion
from shellpga.core.model.build import coarse_energy, model_prolongation
from shellpga.core.statistics.spider import Spider

#: Five tubes of `TUBE_SIZE` (192 vertices) and one coarse size for every build here, so that the
#: builds share compiled kernels (the model itself is conftest's session-wide `tube_model`).
BENDS_TWISTS = MODEL_TUBES
COARSE = MODEL_COARSE


@pytest.fixture(scope="module")
def tubes():
    return tube_family(*BENDS_TWISTS)


@pytest.fixture(scope="module")
def model(tube_model):
    return tube_model


def test_build_solves_every_stage(model, tubes):
    energy, shapes = tubes
    assert (model.n, model.vertices, model.coarse_vertices, model.K, model.J) == (
        5,
        192,
        COARSE,
        2,
        2,
    )
    np.testing.assert_array_equal(model.inputs, shapes)
    # the coarse spider is converged to the tolerance (eq. 23 arms, eq. 25 mean)
    assert model.stats["arm_residual"] <= 1e-8 and model.stats["mean_residual"] <= 1e-8
    np.testing.assert_array_equal(model.arms[:, 0], shapes[:, model.kept])
    # kept vertices of the prolonged shapes are the coarse ones exactly
    np.testing.assert_array_equal(model.mean[model.kept], model.mean_coarse)
    np.testing.assert_array_equal(model.variations[:, model.kept], model.variations_coarse)
    # spectrum: descending, >= 0, orthonormal vectors, compactness increasing to 1
    lam = model.eigenvalues
    assert np.all(np.diff(lam) <= 0) and lam[-1] >= 0 and lam[1] > 0
    np.testing.assert_allclose(model.eigenvectors.T @ model.eigenvectors, np.eye(5), atol=1e-12)
    assert np.all(np.diff(model.compactness) >= 0) and model.compactness[-1] == pytest.approx(1)
    seconds = model.stats["seconds"]
    assert set(seconds) == {"decimation", "mean", "variations", "prolongation", "total"}
    # every reflection is a 3-geodesic one here: nothing approximated or dropped
    approximate = model.stats["approximate_reflections"]
    assert approximate["variational"] == approximate["dropped"] == approximate["variations"] == []


def test_build_reports_monotone_progress(model):
    stages = model.stats["_progress"]
    fractions = [f for _, f in stages]
    assert fractions[0] == 0.0 and fractions[-1] == 1.0
    assert np.all(np.diff(fractions) >= 0)
    assert stages[-1][0] == "prolongation"
    assert {"decimation", "mean", "variations", "prolongation"} <= {s for s, _ in stages}


def test_prolonged_mean_is_close_to_the_input_resolution_mean(model, tubes):
    """The prolonged coarse mean against the mean solved at full resolution: the decimation error
    (a fifth of the vertices kept here) stays a small fraction of the shapes' spread."""
    energy, shapes = tubes
    fine = frechet_mean(energy, shapes, K=2).mean
    err = np.abs(align_rigidly(model.mean, fine) - fine).max()
    spread = np.abs(shapes - shapes.mean(axis=0)).max()
    assert err < 0.05 * spread, (err, spread)


def test_variations_form_3_geodesics_on_the_coarse_mesh(model):
    energy = coarse_energy(model)
    for p, r in zip(model.variations_coarse, model.reflections_coarse, strict=True):
        chain = np.stack([r, model.mean_coarse, p])
        scale = max(np.linalg.norm(energy.grad1(model.mean_coarse, p)), 1.0)
        assert np.linalg.norm(euler_lagrange_residual(energy, chain)) < 1e-8 * scale


def test_prolongation_operator_from_the_model(model):
    prolong = model_prolongation(model)
    np.testing.assert_array_equal(prolong(model.mean_coarse), model.mean)
    np.testing.assert_array_equal(prolong(model.reflections_coarse), model.reflections)


def test_two_builds_of_the_same_data_and_settings_share_the_model_id(tubes, model):
    """The id is the content's: a second build (other timings in its stats) gets the same."""
    energy, shapes = tubes
    options = BuildOptions(K=2, J=2, coarse_vertices=COARSE, name="tubes", length_scale=1.0)
    again = build_model(shapes, energy.topology.faces, options)
    assert again.stats["seconds"] != model.stats["seconds"]
    assert model_digest(again) == model_digest(model)


def test_model_file_round_trip_of_a_build(model, tmp_path):
    stats = dict(model.stats)
    model.stats.pop("_progress")
    try:
        path = tmp_path / "tubes.spga"
        digest = save_model(model, path)
        loaded = load_model(path)
    finally:
        model.stats.update(stats)
    assert digest == model_digest(loaded)
    for name in ("inputs", "arms", "mean", "gram", "eigenvalues", "variations", "reflections"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(model, name))
    assert loaded.energy_params == model.energy_params and loaded.K == model.K


def test_fine_relaxation_holds_the_kept_vertices(tubes):
    energy, shapes = tubes
    relaxed = build_model(
        shapes,
        energy.topology.faces,
        BuildOptions(K=1, J=1, coarse_vertices=COARSE, fine_relaxation=True),
    )
    plain = build_model(
        shapes, energy.topology.faces, BuildOptions(K=1, J=1, coarse_vertices=COARSE)
    )
    np.testing.assert_array_equal(relaxed.mean[relaxed.kept], plain.mean[plain.kept])
    # the relaxed mean minimises sum_i w_i W[s_i, x] over the removed vertices (W with the
    # model's unit of length): never above the detail-prolonged one
    w = relaxed.weights
    energy = ShellEnergy(energy.topology, **relaxed.energy_params)

    def average_energy(x):
        return float(w @ energy.energy_batch(shapes, np.broadcast_to(x, shapes.shape)))

    assert average_energy(relaxed.mean) <= average_energy(plain.mean)
    removed = np.setdiff1d(np.arange(relaxed.vertices), relaxed.kept)
    g = energy.grad2_sum(shapes, relaxed.mean, w)[removed]
    assert energy.length_scale * np.linalg.norm(g) <= 1e-8


def test_rigid_copies_refuse_variations(tubes):
    energy, shapes = tubes
    rng = np.random.default_rng(4)
    copies = np.stack(
        [shapes[1] @ R.T + t for R, t in (random_rigid_motion(rng) for _ in range(3))]
    )
    for modes_by in ("energy", "vertex"):
        with pytest.raises(ParameterError, match="modes of variation"):
            build_model(
                copies,
                energy.topology.faces,
                BuildOptions(K=1, J=1, coarse_vertices=None, modes_by=modes_by),
            )


def test_build_with_vertex_ordered_modes(tubes, tmp_path):
    """modes_by='vertex': the same spider, its modes from the vertex Gram matrix (recorded in
    the model's stats and kept by its file); the default build's are eq. 11's."""
    energy, shapes = tubes
    faces = energy.topology.faces
    by_vertex = build_model(
        shapes, faces, BuildOptions(K=1, J=2, coarse_vertices=COARSE, modes_by="vertex")
    )
    by_energy = build_model(shapes, faces, BuildOptions(K=1, J=2, coarse_vertices=COARSE))
    assert by_vertex.stats["modes_by"] == "vertex" and by_energy.stats["modes_by"] == "energy"
    np.testing.assert_array_equal(by_vertex.arms, by_energy.arms)
    coarse = coarse_energy(by_vertex)
    spider = Spider(coarse, by_vertex.weights, by_vertex.arms)
    np.testing.assert_allclose(by_vertex.gram, gram_matrix(coarse, spider, "vertex"), rtol=1e-12)
    np.testing.assert_allclose(by_energy.gram, gram_matrix(coarse, spider), rtol=1e-12)
    assert not np.allclose(by_vertex.eigenvalues, by_energy.eigenvalues)
    assert by_vertex.compactness[-1] == pytest.approx(1.0)
    path = tmp_path / "vertex.spga"
    save_model(by_vertex, path)
    assert load_model(path).stats["modes_by"] == "vertex"


def test_a_failed_build_names_its_stage_and_what_it_solved(tubes):
    """Newton capped at one step: the mean's first solve fails, and the error says the build
    stage, the solve (the K = 1 elastic average from the medoid) and why, with the report."""
    from shellpga.core import ConvergenceError, NewtonOptions

    energy, shapes = tubes
    options = BuildOptions(K=2, J=2, coarse_vertices=COARSE, newton=NewtonOptions(max_iter=1))
    with pytest.raises(ConvergenceError) as info:
        build_model(shapes, energy.topology.faces, options)
    message = str(info.value)
    assert message.startswith("build stage mean, the elastic average from the medoid (K = 1)")
    assert "no convergence in 1 iterations" in message
    assert info.value.report is not None


def test_build_unit_of_length(tubes, model):
    """The default unit (None) is sqrt of the shapes' mean area, whatever their scale and order;
    a given one is kept and recorded with the model."""
    from shellpga.core import reference_length
    from shellpga.core.model.build import _energy_params

    energy, shapes = tubes
    topology = energy.topology
    areas = [reference_length(x, topology.faces) ** 2 for x in shapes]
    unit = float(np.sqrt(np.mean(areas)))
    assert reference_length(shapes, topology.faces) == pytest.approx(unit, rel=1e-14)
    auto = BuildOptions()
    assert auto.length_scale is None
    assert _energy_params(auto, shapes, topology)["length_scale"] == pytest.approx(unit, rel=1e-14)
    assert _energy_params(auto, shapes[::-1], topology)["length_scale"] == pytest.approx(
        unit, rel=1e-14
    )
    assert _energy_params(auto, 100 * shapes, topology)["length_scale"] == pytest.approx(
        100 * unit, rel=1e-12
    )
    assert _energy_params(BuildOptions(length_scale=2.5), shapes, topology)["length_scale"] == 2.5
    assert model.energy_params["length_scale"] == 1.0  # the session model's, given
    with pytest.raises(ParameterError, match="length_scale"):
        BuildOptions(length_scale=0.0)


def test_build_parameters_are_checked(tubes):
    energy, shapes = tubes
    faces = energy.topology.faces
    with pytest.raises(ParameterError, match="at least 2 shapes"):
        build_model(shapes[:1], faces)
    with pytest.raises(ParameterError, match="J must be"):
        build_model(shapes, faces, BuildOptions(K=1, J=5, coarse_vertices=None))
    for bad in (
        {"K": 0},
        {"J": 0},
        {"variance": 1.5},
        {"J": 2, "variance": 0.9},
        {"coarse_vertices": 2},
        {"alternating_rounds": 0},
        {"modes_by": "euclid"},
    ):
        with pytest.raises(ParameterError):
            BuildOptions(**bad)


@pytest.mark.slow
def test_gram_matrix_converges_in_K():
    """G(K) for K = 2, 4, 8 on three tubes: the differences shrink geometrically.

    Measured here: |G2 - G4| = 2.51e-5, |G4 - G8| = 1.21e-5, |G8 - G16| = 5.9e-6 (ratios 2.08,
    2.04): first order in 1/K. The paper's Fig. 3 shows second order on SCAPE; on these tubes
    the discrete Fréchet mean itself, and even a plain geodesic midpoint, move at first order (W
    is dist^2 plus an asymmetric cubic term), so the Gram matrix cannot do better.
    """
    energy, shapes = tube_family(*BENDS_TWISTS[:3])
    G = {K: gram_matrix(energy, frechet_mean(energy, shapes, K=K)) for K in (2, 4, 8)}
    d1 = np.abs(G[2] - G[4]).max()
    d2 = np.abs(G[4] - G[8]).max()
    assert d2 < d1
    assert 1.8 < d1 / d2 < 4.5  # at least first order; second order would give ~4
    assert d2 < 1e-3 * np.abs(G[8]).max()


def test_J_from_a_variance_fraction():
    from shellpga.core.model.build import _choose_J

    lam = np.array([5.0, 3.0, 1.5, 0.5, 0.0])  # compactness 0.5, 0.8, 0.95, 1, 1
    assert _choose_J(BuildOptions(variance=0.8), lam, 5) == 2
    assert _choose_J(BuildOptions(variance=0.81), lam, 5) == 3
    assert _choose_J(BuildOptions(variance=1.0), lam, 5) == 4
    assert _choose_J(BuildOptions(J=3), lam, 5) == 3
    assert _choose_J(BuildOptions(), lam, 5) == 4  # min(10, n - 1)
    with pytest.raises(ParameterError, match="no variation"):
        _choose_J(BuildOptions(variance=0.5), np.zeros(5), 5)


def test_principal_geodesic_points(model):
    from shellpga.core import principal_geodesic_point

    np.testing.assert_array_equal(principal_geodesic_point(model, 1, 1.0), model.variations[0])
    np.testing.assert_array_equal(principal_geodesic_point(model, 2, -1.0), model.reflections[1])
    np.testing.assert_array_equal(principal_geodesic_point(model, 2, 0.0), model.mean)
    half = principal_geodesic_point(model, 1, 0.5)
    # kept vertices: the coarse eq. 24 point between the mean and p_1, the rest prolonged
    energy = coarse_energy(model)
    assert energy.energy(model.mean_coarse, half[model.kept]) < energy.energy(
        model.mean_coarse, model.variations_coarse[0]
    )
    with pytest.raises(ParameterError, match="variation index"):
        principal_geodesic_point(model, 3, 0.5)
    with pytest.raises(ParameterError, match="finite"):
        principal_geodesic_point(model, 1, float("nan"))


def test_the_build_report_names_the_build_statistics(tube_model):
    from shellpga.core import BuildReport

    report = BuildReport.of(tube_model)
    stats = tube_model.stats
    assert report.seconds == stats["seconds"]["total"] > 0
    assert set(report.stage_seconds) == set(stats["seconds"]) - {"total"}
    assert report.arm_residual == stats["arm_residual"]
    assert report.mean_residual == stats["mean_residual"]
    assert report.coarse_vertices_target == stats["decimation"]["target"]
    assert report.collapses == stats["decimation"]["collapses"]
    assert report.modes_by == "energy" and report.tolerance == stats["tolerance"]
    # a file written before a field existed: None, or the default, never a KeyError
    old = BuildReport.from_stats({"seconds": {"total": 2.0}})
    assert old.seconds == 2.0 and old.arm_residual is None and old.modes_by == "energy"
    assert BuildReport.from_stats({}).stage_seconds == {}
