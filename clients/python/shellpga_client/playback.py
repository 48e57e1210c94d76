"""A range of a fit session's frames as arrays: from REST's binary stream (`GET
/v1/fits/{id}/frames`, the server's `service/playback.py`: a uint32 header length, a JSON header,
then fixed-size records: int32 frame, uint8 exact, 3 pad bytes, float64 estimated error, V x 3
vertices) or from gRPC's PlayFrames, frame by frame (`PlaybackStream`)."""

from __future__ import annotations

import json
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from .frames import FrameStream


@dataclass(frozen=True)
class PlayedFrame:
    """One frame of a playback: its index, vertices (V, 3), whether it was solved exactly, and
    its estimated largest vertex distance from the exact frame as a fraction of the model's
    bounding-box diagonal (0 when exact)."""

    frame: int
    vertices: np.ndarray
    exact: bool
    error: float


@dataclass(frozen=True)
class PlayedFrames:
    """Frames of a session: `frames` (n,) their indices, `vertices` (n, V, 3), `exact` (n,) whether
    each was solved exactly, `error` (n,) the estimated largest vertex distance from the exact
    frame as a fraction of the model's bounding-box diagonal (0 when exact), `header` the
    stream's header (session_id, start, stop, frames, vertices, level, dtype, tolerance; REST's
    also format, version and record_bytes), `faces` (F, 3) the level's faces when the server sent
    them (gRPC; over REST: the model's mesh at the level)."""

    frames: np.ndarray
    vertices: np.ndarray
    exact: np.ndarray
    error: np.ndarray
    header: dict
    faces: np.ndarray | None = None

    @classmethod
    def from_bytes(cls, body: bytes) -> PlayedFrames:
        (n,) = struct.unpack_from("<I", body)
        header = json.loads(body[4 : 4 + n])
        V = int(header["vertices"])
        record = np.dtype(
            [
                ("frame", "<i4"),
                ("exact", "u1"),
                ("pad", "u1", 3),
                ("error", "<f8"),
                ("vertices", header["dtype"], (V, 3)),
            ]
        )
        if record.itemsize != header["record_bytes"]:
            raise ValueError(f"record size {record.itemsize} != header's {header['record_bytes']}")
        recs = np.frombuffer(body, dtype=record, offset=4 + n)
        _check_count(len(recs), header)
        return cls(
            recs["frame"].astype(np.int64),
            np.array(recs["vertices"]),
            recs["exact"].astype(bool),
            recs["error"].copy(),
            header,
        )

    @classmethod
    def from_frames(
        cls, frames: list[PlayedFrame], header: dict, faces: np.ndarray | None = None
    ) -> PlayedFrames:
        """The arrays of `frames`, all of a stream's (ValueError when some are missing)."""
        _check_count(len(frames), header)  # at least one: a range has start < stop
        return cls(
            np.array([f.frame for f in frames], dtype=np.int64),
            np.stack([f.vertices for f in frames]),
            np.array([f.exact for f in frames], dtype=bool),
            np.array([f.error for f in frames], dtype=np.float64),
            header,
            faces,
        )


def _check_count(n: int, header: dict) -> None:
    if n != header["frames"]:
        raise ValueError(f"the stream ended after {n} of {header['frames']} frames")


class PlaybackStream(FrameStream):
    """`PlayedFrame`s as the server decodes them (gRPC PlayFrames), with the stream's `header`
    and the level's `faces` (F, 3), both there before the first frame (the iteration of a
    `FrameStream`). Iterate it once, or take every frame as arrays with `arrays()`; `close()` (or
    leaving a `with` block) ends it early."""

    def __init__(
        self,
        header: dict,
        faces: np.ndarray,
        frames: Iterator[PlayedFrame],
        close: Callable[[], None] | None = None,
    ):
        super().__init__(header["session_id"], frames, close)
        self.header = header
        self.faces = faces

    def arrays(self) -> PlayedFrames:
        """Every frame as `PlayedFrames` (a stream not iterated yet: ValueError otherwise)."""
        return PlayedFrames.from_frames(self.collect(), self.header, self.faces)
