"""StreamFitter: every frame answered at once on the current linearisation, the exact fits in
its worker, provisional answers replaced by them; on conftest's tube model and test_tracking's
motion (frame 4 moves the model shape beyond the radius)."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from shellpga.core import FitOptions, Fitter, ParameterError, StreamFitter
from shellpga.core.errors import ConvergenceError
from test_tracking import TRACK, rms_to, tube_motion

EXACT = FitOptions(gamma=1.0, tol=1e-9, max_rounds=60)


@pytest.fixture(scope="module")
def motion(tube_space):
    return tube_motion(tube_space)


def exact_fits(tube_space, layout, frames):
    """Each frame fitted exactly and cold: what a refinement must reach."""
    return [Fitter(tube_space, layout, EXACT).fit(x) for x in frames]


def size_of(mesh) -> float:
    return float(np.linalg.norm(np.ptp(mesh, axis=0)))


def test_every_frame_is_answered_while_an_exact_fit_is_held(tube_space, motion):
    """The exact fit of frame 4 (beyond the radius) is held in the worker until every frame
    has been answered: frames 4-7 come back at once on frame 0's linearisation, in order, the
    far ones flagged provisional; once released, each provisional frame is replaced by its exact
    fit, which is the cold exact fit of that frame."""
    layout, frames = motion
    release, held = threading.Event(), []

    def hold(index):
        if index > 0:
            held.append(index)
            assert release.wait(60), "the test never released the exact fit"

    refined = {}
    stream = StreamFitter(tube_space, layout, TRACK, on_refined=refined.__setitem__, on_exact=hold)
    answers = [stream.answer(x) for x in frames]
    assert [f.tracked for f in answers] == [False] + [True] * 7  # only frame 0 waited
    provisional = [k for k, f in enumerate(answers) if f.provisional]
    assert provisional and provisional[0] == 4 and not any(f.provisional for f in answers[:4])
    assert all("provisional" in answers[k].flags for k in provisional)
    assert "beyond its radius" in answers[4].message
    assert held == [4] and stream.pending == len(provisional) and not refined
    release.set()
    assert stream.wait(120) and stream.pending == 0 and stream.callback_error is None
    assert sorted(refined) == provisional
    cold = exact_fits(tube_space, layout, frames)
    faces = tube_space.model.faces
    for k in provisional:
        f = refined[k]
        assert not f.tracked and not f.provisional and f.rounds >= 1, f.flags
        assert rms_to(f.mesh, cold[k].mesh, faces) < 1e-4 * size_of(cold[k].mesh)
        # the first answer was an approximation of it, not the same
        assert rms_to(answers[k].mesh, f.mesh, faces) > 0
    for k in set(range(1, 8)) - set(provisional):  # the tracked frames stand
        assert rms_to(answers[k].mesh, cold[k].mesh, faces) < 5e-3 * size_of(cold[k].mesh)


def test_a_refined_reference_answers_the_frames_after_it(tube_space, motion):
    """Once frame 4's exact fit is done, the frames after it are tracked on its linearisation:
    frame 4 again is tracked within the radius at its exact fit."""
    layout, frames = motion
    refined = {}
    stream = StreamFitter(tube_space, layout, TRACK, on_refined=refined.__setitem__)
    for x in frames[:5]:
        stream.answer(x)
    assert stream.wait(120)
    again = stream.answer(frames[4])
    assert again.tracked and not again.provisional
    np.testing.assert_allclose(again.alpha, refined[4].alpha, atol=1e-9)


def test_a_failed_refit_keeps_the_first_answer_flagged(tube_space, motion, monkeypatch):
    layout, frames = motion
    refined = {}
    stream = StreamFitter(tube_space, layout, TRACK, on_refined=refined.__setitem__)
    for x in frames[:4]:
        stream.answer(x)
    assert stream.wait(120)

    def fails(self, *args, **kwargs):
        raise ConvergenceError("local projection stalled (injected)")

    monkeypatch.setattr(Fitter, "_alternate", fails)
    first = stream.answer(frames[5])
    assert first.provisional
    assert stream.wait(120)
    f = refined[4]
    assert f.fallback and not f.provisional and "refit_failed" in f.flags
    assert "injected" in f.message
    np.testing.assert_array_equal(f.alpha, first.alpha)


def test_the_first_frame_is_fitted_before_it_is_answered_and_errors_reach_the_caller(
    tube_space, motion, monkeypatch
):
    layout, frames = motion

    def fails(self, *args, **kwargs):
        raise ConvergenceError("local projection stalled (injected)")

    monkeypatch.setattr(Fitter, "_alternate", fails)
    stream = StreamFitter(tube_space, layout, TRACK)
    with pytest.raises(ConvergenceError, match="injected"):
        stream.answer(frames[0])
    monkeypatch.undo()
    f = stream.answer(frames[0])  # the stream goes on
    assert not f.tracked and stream.frames == 1


def test_close_drops_the_refits_not_started(tube_space, motion):
    layout, frames = motion
    release = threading.Event()
    stream = StreamFitter(tube_space, layout, TRACK, on_exact=lambda k: k and release.wait(60))
    for x in frames:
        stream.answer(x)
    stream.close()
    release.set()
    assert not stream.wait(1)  # closed
    stream.close(wait=True)  # the running fit ends
    with pytest.raises(ParameterError, match="closed"):
        for x in frames[::-1]:  # a frame far enough to need an exact fit
            stream.answer(x)


def test_options_are_checked(tube_space, motion):
    layout, _ = motion
    with pytest.raises(ParameterError, match="tracking"):
        StreamFitter(tube_space, layout, EXACT)


def test_frames_with_gaps_are_answered_and_refined(tube_space, motion):
    """Missing markers (NaN, allow_missing): answered on the markers present, refined exactly on
    them, like any frame."""
    layout, frames = motion
    frames = frames.copy()
    frames[5:, 3] = np.nan
    refined = {}
    stream = StreamFitter(tube_space, layout, TRACK, on_refined=refined.__setitem__)
    answers = [stream.answer(x, allow_missing=True) for x in frames]
    assert all(f.tracked for f in answers[1:]) and answers[5].provisional
    assert stream.wait(120) and 5 in refined
    cold = Fitter(tube_space, layout, EXACT).fit(frames[5], allow_missing=True)
    faces = tube_space.model.faces
    assert rms_to(refined[5].mesh, cold.mesh, faces) < 1e-4 * size_of(cold.mesh)
    with pytest.raises(Exception, match="NaN"):
        stream.answer(frames[6])  # without allow_missing


def test_a_caller_numbers_the_frames(tube_space, motion):
    """A session resumed after a restart goes on from its stored frame count: on_refined names
    the caller's index."""
    layout, frames = motion
    refined = {}
    stream = StreamFitter(tube_space, layout, TRACK, on_refined=refined.__setitem__)
    answers = [stream.answer(x, index=100 + k) for k, x in enumerate(frames[:6])]
    assert stream.wait(120) and stream.frames == 106
    assert sorted(refined) == [100 + k for k, f in enumerate(answers) if f.provisional]
