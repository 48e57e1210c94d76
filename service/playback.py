"""Playback of a fit session's frames as one binary stream, and the plans that make replays cheap.

Wire format (`application/vnd.shellpga.frames`, version 1), written as the frames are decoded:

    uint32 (little-endian) n, then n bytes of UTF-8 JSON, the header: `format`
    ("shellpga-frames"), `version` (1), `session_id`, `start`, `stop`, `frames` (stop - start),
    `vertices` (V), `level`, `dtype` ("<f4" or "<f8"), `tolerance`, `record_bytes`;
    then `frames` records of `record_bytes` = 16 + 12 V (float32) or 16 + 24 V (float64) bytes:
    int32 frame index, uint8 exact (1: solved exactly, 0: interpolated), 3 zero bytes, float64
    error (the estimated largest vertex distance from the exact frame, as a fraction of the
    bounding-box diagonal of the model's mean; 0 when exact), then V x 3 vertices (C order).

Records have one size, so a viewer can read them as they arrive (numpy: one structured dtype
over the bytes after the header) and show the first frames while later ones are still being
solved. The faces are the model's (`GET /v1/models/{id}/mesh`, or a frame's mesh).

The plans (core's `PlaybackPlan`: keyframes and their derivatives) are kept per session, level-
independent, in a small LRU keyed by the session, the tolerance and a digest of the sequence's
frames (a session that gained or refitted frames gets a new plan); one playback at a time per
plan (a lock).
"""

from __future__ import annotations

import hashlib
import json
import struct
import threading
from collections import OrderedDict

import numpy as np
from shellpga.core import PlaybackPlan

#: Media type of a playback stream.
FRAMES_MEDIA_TYPE = "application/vnd.shellpga.frames"
FRAMES_FORMAT = "shellpga-frames"
FRAMES_VERSION = 1
#: dtypes a stream may carry its vertices in.
DTYPES = {"float32": "<f4", "float64": "<f8"}
_RECORD_HEAD = struct.Struct("<iB3xd")


def header_bytes(header: dict) -> bytes:
    """The stream's head: uint32 length, then the JSON header."""
    raw = json.dumps(header, separators=(",", ":")).encode("utf-8")
    return struct.pack("<I", len(raw)) + raw


def record_bytes(frame, dtype: str) -> bytes:
    """One frame's record (module docstring) of a core `PlayedFrame`."""
    head = _RECORD_HEAD.pack(frame.frame, 1 if frame.exact else 0, float(frame.error))
    return head + np.ascontiguousarray(frame.vertices, dtype=dtype).tobytes()


def record_size(vertices: int, dtype: str) -> int:
    return _RECORD_HEAD.size + 3 * vertices * np.dtype(dtype).itemsize


def sequence_digest(seq) -> str:
    """A digest of what a plan depends on: the frames' alpha, rho and rigid motions."""
    h = hashlib.sha256()
    for a in (seq.alpha, seq.rho, seq.rigid):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


class PlaybackPlans:
    """An LRU of `PlaybackPlan`s with a lock each (see the module docstring)."""

    def __init__(self, capacity: int = 4):
        self.capacity = capacity
        self._plans: OrderedDict[tuple, tuple[PlaybackPlan, threading.Lock]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, session_id: str, space, seq, tolerance: float):
        """(plan, its lock) for the session's current frames at `tolerance`."""
        key = (session_id, float(tolerance), space.digest, sequence_digest(seq))
        with self._lock:
            if key in self._plans:
                self._plans.move_to_end(key)
                return self._plans[key]
            plan = (PlaybackPlan(space, seq, tolerance), threading.Lock())
            self._plans[key] = plan
            while len(self._plans) > self.capacity:
                self._plans.popitem(last=False)
            return plan

    def forget(self, session_id: str) -> None:
        with self._lock:
            for key in [k for k in self._plans if k[0] == session_id]:
                del self._plans[key]
