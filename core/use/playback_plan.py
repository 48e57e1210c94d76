r"""Playback at video rates: exact keyframes, Hermite-interpolated frames between them, each
frame saying whether it is exact and, if not, its estimated error.

A `PlaybackPlan` covers a sequence's frames with segments [a, b] between keyframes
(`key_frames.py`). A segment is accepted when every frame inside it has an estimated error
(`keyframe_interpolation.py`) of at most `tolerance` times the bounding-box diagonal of the
model's mean and lies near the chord (|perp|_G <= 0.5 |Delta|_G); otherwise it is halved, the
midpoint becoming a keyframe. Segment lengths adapt as in an ODE solver: after an accepted
segment with largest estimate e the next proposal is n sqrt(tolerance / e) (the estimate is
second order), at most twice as long and at most `max_gap` frames. tolerance = 0 makes every frame
a keyframe, the frame-by-frame decode.

The plan keeps its keyframes (theta, X, D: (J + 2) m 3 floats each), so replaying a range that is
covered costs the interpolation alone: a few (m x (J + 1)) products per frame, and a batched
prolongation at the full level. Frames are produced in order, a segment at a time (a viewer can
start on the first while later segments are still being solved).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError
from .key_frames import KeyFrame, fitted_space, frame_theta, key_frame
from .keyframe_interpolation import interpolate, vertex_distance
from .projection import apply_rigid
from .projection_options import ProjectionOptions
from .sequence import FittedSequence

__all__ = ["DEFAULT_PLAYBACK_TOLERANCE", "PlaybackPlan", "PlayedFrame", "play_frames"]

#: Default tolerance of an interpolated frame, as a fraction of the bounding-box diagonal: about a
#: pixel when the model fills a 1000-pixel view.
DEFAULT_PLAYBACK_TOLERANCE = 1e-3
#: Longest segment between two keyframes (frames), by default.
DEFAULT_MAX_GAP = 64
#: A frame farther than this from its segment's chord (|perp|_G / |Delta|_G) splits the segment.
_MAX_OFF_CHORD = 0.5
#: First proposed segment length.
_FIRST_GAP = 4
#: A segment whose scale t = 1 / rho changes by more than this fraction is split: X is far from
#: linear in t over the jumps of rho a fit makes (measured, docs/design.md), and such a corner of
#: the path in theta is not seen by the estimate.
_MAX_SCALE_CHANGE = 0.05
#: The stated error is the interpolation's estimate times this (the estimate's worst measured
#: underestimate on the cactus benchmark was about 2x before, docs/design.md).
ERROR_SAFETY = 2.0


@dataclass(frozen=True, eq=False)
class PlayedFrame:
    """One decoded frame: its index, vertices (coarse (m, 3) or full (M, 3), placed on its
    markers), whether it was solved exactly (a keyframe, as `reconstruct_frame` gives it, to the
    solvers' tolerance) and `error`, the estimated largest vertex distance from that exact mesh
    as a fraction of the bounding-box diagonal of the model's mean (0 for an exact frame)."""

    frame: int
    vertices: np.ndarray
    exact: bool
    error: float


class PlaybackPlan:
    """Keyframes and accepted segments over one sequence (see the module docstring); grows as
    ranges are played. Not thread-safe: one playback at a time per plan."""

    def __init__(
        self,
        model,
        sequence: FittedSequence,
        tolerance: float = DEFAULT_PLAYBACK_TOLERANCE,
        options: ProjectionOptions = ProjectionOptions(),
        max_gap: int = DEFAULT_MAX_GAP,
    ):
        space = fitted_space(model, sequence)
        if not (isinstance(tolerance, int | float) and math.isfinite(tolerance)) or tolerance < 0:
            raise ParameterError(f"tolerance must be a finite number >= 0, got {tolerance!r}")
        if int(max_gap) < 1:
            raise ParameterError(f"max_gap must be >= 1, got {max_gap!r}")
        self.space, self.sequence, self.options = space, sequence, options
        self.tolerance, self.max_gap = float(tolerance), int(max_gap)
        self.diagonal = float(np.linalg.norm(np.ptp(space.model.mean, axis=0)))
        self.keys: dict[int, KeyFrame] = {}
        self._starts: list[int] = []  # accepted segments [a, ends[a]], sorted by a
        self._ends: dict[int, int] = {}
        self._gap = _FIRST_GAP
        self._warm: tuple | None = None  # (q, nodes) of the keyframe solved last

    @property
    def frames(self) -> int:
        return self.sequence.frames

    # --- planning -------------------------------------------------------------------------------

    def _key(self, k: int) -> KeyFrame:
        if k not in self.keys:
            key, warm = key_frame(
                self.space, self.sequence, k, self.options, self._warm, self.tolerance > 0.0
            )
            self.keys[k] = key
            self._warm = warm
        return self.keys[k]

    def _segment_at(self, i: int) -> tuple[int, int] | None:
        """The accepted segment [a, b] with a <= i <= b starting last, if any."""
        j = bisect.bisect_right(self._starts, i) - 1
        if j >= 0 and i <= self._ends[self._starts[j]]:
            return self._starts[j], self._ends[self._starts[j]]
        return None

    def _interior(self, a: int, b: int):
        """(frames, H, L, cross, off) of the frames strictly between keyframes a and b
        (`interpolate`)."""
        inside = np.arange(a + 1, b)
        thetas = np.stack([frame_theta(self.sequence, k) for k in inside])
        return (inside, *interpolate(self.keys[a], self.keys[b], thetas))

    def _estimate(self, H, L, cross) -> np.ndarray:
        """Stated errors as fractions of the diagonal: `ERROR_SAFETY` times the estimate of
        `keyframe_interpolation`."""
        return ERROR_SAFETY * (vertex_distance(H, L) + cross) / self.diagonal

    def _plan_from(self, a: int, limit: int) -> int:
        """Accept the segment that starts at keyframe a and ends at most at `limit`; its end."""
        if self._ends.get(a) == a:  # a one-frame segment, extended now
            self._starts.remove(a)
            del self._ends[a]
        self._key(a)
        b = min(a + (1 if self.tolerance == 0.0 else self._gap), limit)
        later = [k for k in self.keys if a < k <= b]  # reuse a keyframe solved before
        if later:
            b = max(later)
        if b <= a + 1 and self.tolerance > 0.0:  # nothing inside to judge by: try longer next
            self._gap = min(self.max_gap, max(2, 2 * self._gap))
        while b > a + 1:
            self._key(b)
            _, H, L, cross, off = self._interior(a, b)
            worst = float(self._estimate(H, L, cross).max())
            ta, tb = self.keys[a].theta[-1], self.keys[b].theta[-1]
            smooth = abs(tb - ta) <= _MAX_SCALE_CHANGE * ta and off.max() <= _MAX_OFF_CHORD**2
            if worst <= self.tolerance and smooth:
                grow = math.sqrt(self.tolerance / max(worst, 1e-300))
                self._gap = max(1, min(self.max_gap, 2 * (b - a), int((b - a) * 0.9 * grow)))
                break
            b = (a + b) // 2
            self._gap = max(1, b - a)
        self._key(b)
        bisect.insort(self._starts, a)
        self._ends[a] = b
        return b

    # --- playing --------------------------------------------------------------------------------

    def play(self, start: int = 0, stop: int | None = None, level: str = "full"):
        """The frames start..stop - 1 (`PlayedFrame`s, in order) at `level` ('coarse' or
        'full'); keyframes are solved as the frames are asked for, and kept."""
        stop = self.frames if stop is None else int(stop)
        start = int(start)
        if level not in ("coarse", "full"):
            raise ParameterError(f"level must be 'coarse' or 'full', got {level!r}")
        if not 0 <= start < stop <= self.frames:
            raise ParameterError(
                f"frames {start}..{stop - 1} are out of range: the sequence has {self.frames} "
                "(need 0 <= start < stop <= frames)"
            )
        return self._play(start, stop, level)

    def _play(self, start: int, stop: int, level: str) -> Iterator[PlayedFrame]:
        i = start
        while i < stop:
            seg = self._segment_at(i)
            if seg is None:
                nxt = bisect.bisect_right(self._starts, i)
                limit = stop - 1 if nxt == len(self._starts) else min(stop - 1, self._starts[nxt])
                a = i - 1 if i - 1 in self.keys else i  # go on from the keyframe before
                seg = (a, self._plan_from(a, limit))
            last = min(seg[1], stop - 1)
            yield from self._emit(*seg, i, last, level)
            i = last + 1

    def _emit(self, a: int, b: int, first: int, last: int, level: str) -> Iterator[PlayedFrame]:
        """Frames first..last of segment [a, b]."""
        seq, space = self.sequence, self.space
        full = level == "full"
        if first < b and b > a + 1:
            _, H, L, cross, _ = self._interior(a, b)
            if full:  # the estimate at the level played
                H, L = space.prolong(H), space.prolong(L)
            est = self._estimate(H, L, cross)
        for k in range(first, last + 1):
            if k in self.keys:
                shape = self.keys[k].shape
                x = space.prolong(shape) if full else shape
                yield PlayedFrame(k, apply_rigid(seq.rigid[k], x), True, 0.0)
            else:
                j = k - a - 1
                yield PlayedFrame(k, apply_rigid(seq.rigid[k], H[j]), False, float(est[j]))


def play_frames(
    model,
    sequence: FittedSequence,
    start: int = 0,
    stop: int | None = None,
    level: str = "full",
    tolerance: float = DEFAULT_PLAYBACK_TOLERANCE,
    options: ProjectionOptions = ProjectionOptions(),
) -> Iterator[PlayedFrame]:
    """The frames start..stop - 1 of `sequence` as meshes (`PlayedFrame`s), keyframes exact and
    the frames between them interpolated to an estimated `tolerance` of the bounding-box
    diagonal (a one-off `PlaybackPlan`; keep a plan to replay ranges without solving again)."""
    return PlaybackPlan(model, sequence, tolerance, options).play(start, stop, level)
