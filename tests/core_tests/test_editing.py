"""Model-based mesh editing (eq. 21) on conftest's five-tube model."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import MODEL_TUBES, tube_family
from shellpga.core import ParameterError, align_rigidly, edit


def rms_to(x, target, faces):
    return float(np.sqrt(np.mean(np.sum((align_rigidly(x, target, faces) - target) ** 2, 1))))


@pytest.fixture(scope="module")
def target():
    return tube_family(MODEL_TUBES[3])[1][0]


@pytest.fixture(scope="module")
def handles(tube_space):
    rng = np.random.default_rng(0)
    return rng.choice(tube_space.model.vertices, 12, replace=False)


@pytest.fixture(scope="module")
def full_edit(tube_space, target, handles):
    return edit(tube_space, handles, target[handles], level="full", max_rounds=8)


def test_edit_meets_its_handles_exactly(full_edit, target, handles):
    np.testing.assert_array_equal(full_edit.shape[handles], target[handles])


def test_handles_of_a_training_shape_give_a_result_close_to_it(full_edit, tube_space, target):
    faces = tube_space.model.faces
    mean_error = rms_to(tube_space.model.mean, target, faces)
    assert rms_to(full_edit.shape, target, faces) < 0.1 * mean_error
    assert rms_to(full_edit.projection.aligned_mesh, target, faces) < 0.15 * mean_error
    # the alternation ends far below where it started (W[s, P[s]])
    assert full_edit.history[-1] < 0.1 * full_edit.history[0]
    assert full_edit.projection.alpha.shape == (4,) and 0 < full_edit.projection.rho <= 1


def test_coarse_edit_needs_handles_on_the_coarse_mesh(tube_space, target):
    kept = tube_space.model.kept
    ids = kept[np.linspace(0, kept.size - 1, 10).astype(int)]
    result = edit(tube_space, ids, target[ids], level="coarse", max_rounds=3)
    coarse_of = {v: c for c, v in enumerate(kept)}
    np.testing.assert_array_equal(result.shape[[coarse_of[v] for v in ids]], target[ids])
    removed = np.setdiff1d(np.arange(tube_space.model.vertices), kept)
    ids = np.r_[ids[:3], removed[:1]]
    with pytest.raises(ParameterError, match="not on the coarse mesh"):
        edit(tube_space, ids, target[ids], level="coarse")


@pytest.mark.parametrize(
    "ids, positions, message",
    [
        ([0, 1], np.zeros((2, 3)), "at least 3 handles"),
        ([0, 1, 2], [[0, 0, 0], [1, 1, 1], [2, 2, 2]], "collinear"),
        ([0, 1, 10_000], np.eye(3), "out of range"),
        ([0, 1, -1], np.eye(3), "out of range"),
        ([0, 1, 1], np.eye(3), "repeat"),
        ([0, 1, 2], [[0, 0, np.nan], [1, 0, 0], [0, 1, 0]], "NaN"),
        ([0, 1, 2], np.eye(4)[:, :3], r"\(3, 3\)"),
        ([0.5, 1, 2], np.eye(3), "vertex indices"),
    ],
)
def test_bad_handles_are_rejected(tube_space, ids, positions, message):
    with pytest.raises(ParameterError, match=message):
        edit(tube_space, ids, positions)


def test_bad_parameters_are_rejected(tube_space, target, handles):
    with pytest.raises(ParameterError, match="level"):
        edit(tube_space, handles, target[handles], level="fine")
    with pytest.raises(ParameterError, match="max_rounds"):
        edit(tube_space, handles, target[handles], max_rounds=0)


def test_anderson_accelerates_a_linear_fixed_point_iteration():
    from shellpga.core.solvers.anderson import Anderson

    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    A = Q @ np.diag([0.9, 0.5, -0.3]) @ Q.T  # contraction, slow along one direction
    b = rng.normal(size=3)
    fixed = np.linalg.solve(np.eye(3) - A, b)
    plain, accelerated, mixer = np.zeros(3), np.zeros(3), Anderson(3)
    for _ in range(6):
        plain = A @ plain + b
        accelerated = mixer.step(accelerated, A @ accelerated + b)
    assert np.linalg.norm(accelerated - fixed) < 1e-8 * np.linalg.norm(fixed)
    assert np.linalg.norm(plain - fixed) > 0.1 * np.linalg.norm(fixed)
