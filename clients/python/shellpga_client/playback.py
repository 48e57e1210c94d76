"""A range of a fit session's frames as arrays (`GET /v1/fits/{id}/frames`, the server's
`service/playback.py`): a uint32 header length, a JSON header, then fixed-size records (int32
frame, uint8 exact, 3 pad bytes, float64 estimated error, V x 3 vertices)."""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PlayedFrames:
    """Frames of a session: `frames` (n,) their indices, `vertices` (n, V, 3), `exact` (n,) whether
    each was solved exactly, `error` (n,) the estimated largest vertex distance from the exact
    frame as a fraction of the model's bounding-box diagonal (0 when exact), `header` the
    stream's JSON header (level, dtype, tolerance, ...)."""

    frames: np.ndarray
    vertices: np.ndarray
    exact: np.ndarray
    error: np.ndarray
    header: dict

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
        if len(recs) != header["frames"]:
            raise ValueError(f"the stream ended after {len(recs)} of {header['frames']} frames")
        return cls(
            recs["frame"].astype(np.int64),
            np.array(recs["vertices"]),
            recs["exact"].astype(bool),
            recs["error"].copy(),
            header,
        )
