"""Marker fitting (eq. 22), streams of frames and compressed sequences, on conftest's tube model."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import HELD_OUT_TUBE, MODEL_TUBES, tube_family
from shellpga.core import (
    FitOptions,
    Fitter,
    MarkerError,
    MarkerLayout,
    ParameterError,
    SequenceError,
    align_rigidly,
    decode_frames,
    fit_markers,
    load_sequence,
    project,
    save_sequence,
)
from shellpga.core.mesh.rigid import random_rigid_motion
from shellpga.core.use.fitting import reconstruct_frame

OPTIONS = FitOptions(gamma=1.0, max_rounds=6)


def rms_to(x, target, faces):
    return float(np.sqrt(np.mean(np.sum((align_rigidly(x, target, faces) - target) ** 2, 1))))


@pytest.fixture(scope="module")
def unseen():
    """The held-out tube, moved rigidly away from the model's frame."""
    x = tube_family(HELD_OUT_TUBE)[1][0]
    R, b = random_rigid_motion(np.random.default_rng(7), scale=1.0)
    return x @ R.T + b


def layout_of(space, L, seed=0):
    rng = np.random.default_rng(seed)
    return MarkerLayout.from_vertex_ids(rng.choice(space.model.vertices, L, replace=False))


@pytest.mark.parametrize("level", ["coarse", "full"])
def test_markers_of_an_unseen_shape_give_a_close_mesh(tube_space, unseen, level):
    faces = tube_space.model.faces
    layout = layout_of(tube_space, 24)
    markers = layout.positions(unseen)
    frame = fit_markers(tube_space, layout, markers, FitOptions(gamma=1.0, level=level))
    mean_error = rms_to(tube_space.model.mean, unseen, faces)
    # the best the model can do: the projection of the whole shape
    model_error = rms_to(project(tube_space, unseen).aligned_mesh, unseen, faces)
    assert frame.mesh.shape == unseen.shape
    assert rms_to(frame.mesh, unseen, faces) < min(1.25 * model_error, 0.2 * mean_error)
    # the reconstruction sits on the markers (not only up to a rigid motion)
    assert frame.marker_rms < 0.2 * mean_error
    np.testing.assert_allclose(
        np.sqrt(np.mean(np.sum((layout.positions(frame.mesh) - markers) ** 2, 1))),
        frame.marker_rms,
        rtol=1e-12,
    )
    # with noise (sd 0.005, a seventh of the mean's error) still far better than the mean
    noisy = markers + np.random.default_rng(1).normal(scale=0.005, size=markers.shape)
    frame = fit_markers(tube_space, layout, noisy, OPTIONS)
    assert rms_to(frame.mesh, unseen, faces) < 0.35 * mean_error


def test_error_decreases_as_markers_are_added(tube_space, unseen):
    faces = tube_space.model.faces
    errors = []
    for L in (4, 40):
        runs = [
            rms_to(
                fit_markers(
                    tube_space,
                    layout_of(tube_space, L, seed),
                    layout_of(tube_space, L, seed).positions(unseen),
                    OPTIONS,
                ).mesh,
                unseen,
                faces,
            )
            for seed in range(3)
        ]
        errors.append(np.mean(runs))
    assert errors[1] < errors[0]


def test_stream_matches_cold_fits(tube_space):
    """Frames along a motion, warm-started, agree with fitting each frame cold."""
    faces = tube_space.model.faces
    a, b = tube_family(MODEL_TUBES[1], MODEL_TUBES[2])[1]
    b = align_rigidly(b, a, faces)
    layout = layout_of(tube_space, 24, seed=3)
    frames = np.stack([layout.positions((1 - t) * a + t * b) for t in np.linspace(0.0, 1.0, 3)])
    stream = Fitter(tube_space, layout, OPTIONS)
    for markers in frames:
        warm = stream.fit(markers)
        cold = fit_markers(tube_space, layout, markers, OPTIONS)
        size = np.ptp(cold.mesh, axis=0).max()
        assert np.abs(warm.mesh - cold.mesh).max() < 2e-3 * size
        assert abs(warm.marker_rms - cold.marker_rms) < 0.1 * cold.marker_rms + 1e-3 * size


@pytest.mark.parametrize("failures", [1, 2, 3], ids=["warm", "warm and cold", "every try"])
def test_a_failed_frame_is_retried_cold_then_looser(tube_space, unseen, monkeypatch, failures):
    """fit_with_retries: a warm frame whose solve fails (injected) is fitted cold, then cold
    with a looser Newton tolerance; when every try fails the cold try's error is raised."""
    from shellpga.core.errors import ConvergenceError

    layout = layout_of(tube_space, 24, seed=4)
    markers = layout.positions(unseen)
    cold = fit_markers(tube_space, layout, markers, OPTIONS)
    fitter = Fitter(tube_space, layout, OPTIONS)
    fitter.fit(markers)
    real, tries = Fitter.fit, []

    def failing(self, x, allow_missing=False, **options):
        tries.append(self.options.newton.tol)
        if len(tries) <= failures:
            raise ConvergenceError(f"try {len(tries)} stalled (injected)")
        return real(self, x, allow_missing, **options)

    monkeypatch.setattr(Fitter, "fit", failing)
    messages = []
    if failures == 3:
        with pytest.raises(ConvergenceError, match="try 2 stalled"):  # the cold try's
            fitter.fit_with_retries(markers, on_retry=messages.append)
        assert not fitter.is_warm  # the next frame starts cold
    else:
        f = fitter.fit_with_retries(markers, on_retry=messages.append)
        assert rms_to(f.mesh, cold.mesh, tube_space.model.faces) < 2e-3 * np.ptp(cold.mesh).max()
        assert fitter.is_warm
    assert len(tries) == min(failures + 1, 3) and len(messages) == len(tries) - 1
    assert "retrying the frame cold" in messages[0]
    if len(tries) == 3:
        assert tries[2] == 10 * tries[0] and "Newton tol" in messages[1]


def test_sequence_round_trip_and_frame_reconstruction(tube_space, tmp_path):
    layout = layout_of(tube_space, 20, seed=4)
    shapes = tube_family(MODEL_TUBES[0], HELD_OUT_TUBE)[1]
    frames = np.stack([layout.positions(s) for s in shapes])
    frames[1, 2] = np.nan  # a gap in a recording
    fitter = Fitter(tube_space, layout, OPTIONS)
    with pytest.raises(MarkerError, match="marker 2 of the frame is NaN"):
        fitter.fit_frames(frames)
    fitter.reset()
    done = []
    seq = fitter.fit_frames(frames, allow_missing=True, progress=lambda k, n: done.append((k, n)))
    assert done == [(1, 2), (2, 2)]
    assert seq.frames == 2 and seq.alpha.shape == (2, 4) and seq.model_id == tube_space.digest
    path = tmp_path / "seq.npz"
    save_sequence(seq, path)
    back = load_sequence(path)
    np.testing.assert_array_equal(back.alpha, seq.alpha)
    np.testing.assert_array_equal(back.rigid, seq.rigid)
    assert back.layout == layout
    # a frame comes back as a mesh on its markers, as accurate as the fit said
    for k in range(2):
        mesh = reconstruct_frame(tube_space, back, k)
        present = np.all(np.isfinite(frames[k]), axis=1)
        err = np.sqrt(np.mean(np.sum((layout.positions(mesh) - frames[k])[present] ** 2, 1)))
        assert err == pytest.approx(seq.marker_rms[k], rel=1e-3, abs=1e-6)
    with pytest.raises(ParameterError, match="out of range"):
        reconstruct_frame(tube_space, back, 2)
    # decoded in order, warm-started: the frame-by-frame reconstructions
    size = float(np.linalg.norm(np.ptp(tube_space.model.mean, axis=0)))
    for level in ("coarse", "full"):
        decoded = list(decode_frames(tube_space, back, [0, 1, 0], level=level))
        for k, mesh in zip([0, 1, 0], decoded, strict=True):
            one = reconstruct_frame(tube_space, back, k, level=level)
            assert np.abs(mesh - one).max() < 1e-6 * size
    with pytest.raises(ParameterError, match="out of range"):
        decode_frames(tube_space, back, [0, 2])
    back.model_id = "0" * 64
    with pytest.raises(SequenceError, match="not"):
        decode_frames(tube_space, back)
    with pytest.raises(SequenceError, match="another|not"):
        reconstruct_frame(tube_space, back, 0)


def test_bad_input_is_rejected(tube_space, unseen):
    layout = layout_of(tube_space, 10)
    markers = layout.positions(unseen)
    with pytest.raises(MarkerError, match="out of range|range"):
        Fitter(tube_space, MarkerLayout.from_vertex_ids([0, 1, 10_000]))
    with pytest.raises(MarkerError, match="3 markers not on one line"):
        Fitter(tube_space, MarkerLayout.from_vertex_ids([0, 1]))
    bad = markers.copy()
    bad[4] = np.nan
    with pytest.raises(MarkerError, match="marker 4 of the frame is NaN"):
        fit_markers(tube_space, layout, bad)
    with pytest.raises(MarkerError, match=r"\(10, 3\)"):
        fit_markers(tube_space, layout, markers[:-1])
    for gamma in (0.0, -1.0, np.nan):
        with pytest.raises(ParameterError, match="gamma"):
            FitOptions(gamma=gamma)
    with pytest.raises(ParameterError, match="level"):
        FitOptions(level="fine")
