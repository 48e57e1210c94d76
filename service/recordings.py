"""Recorded marker files (.c3d, .csv, .npy) fitted into a session as a background job.

`accept_recording` reads and checks an upload at once (a MarkerFileError or InvalidInput naming the
problem), keeps it under `<data_dir>/recordings/` and queues a job of kind `fit_file`; the job's
runner (`register`) fits its frames into the session, in order, with progress, and deletes the
file. Frames with gaps are fitted from the markers they have.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import BinaryIO

import numpy as np
from shellpga.core import load_marker_frames, write_atomically
from shellpga.core.errors import MarkerFileError

from .db import FitSessionRow
from .deps import Services
from .errors import InvalidInput
from .fitting_sessions import session_info
from .ids import check_id
from .jobs import JobContext
from .store import new_id, spool_upload

JOB_KIND = "fit_file"
RECORDING_SUFFIXES = (".c3d", ".csv", ".npy")


def recordings_dir(services: Services) -> Path:
    d = Path(services.settings.data_dir) / "recordings"
    d.mkdir(parents=True, exist_ok=True)
    return d


def load_recording(row: FitSessionRow, path: Path, units: str) -> np.ndarray:
    """The frames of a recording (F, L, 3), matched to the session `row`'s layout: by name when
    the layout has names (and the file labels), else the file's markers in order (L of them)."""
    names = (row.layout or {}).get("names")
    L = session_info(row)["markers"]
    try:
        rec = load_marker_frames(path, names=names, units=units)
    except MarkerFileError as exc:
        raise MarkerFileError(str(exc).replace(str(path), path.name)) from None
    frames = np.asarray(rec.positions)
    if frames.shape[1] != L:
        raise MarkerFileError(
            f"the recording has {frames.shape[1]} markers per frame; the session's layout has {L}"
            + ("" if names else " (give the layout 'names' to pick markers by label)")
        )
    return frames


def accept_recording(
    services: Services, session_id: str, upload: BinaryIO, name: str, units: str
) -> dict:
    """Check the recording `upload` (file name `name`) against the session, keep it, and queue
    the job that fits it; returns the job's info."""
    row = services.fit_sessions.row(session_id)
    suffix = Path(name).suffix.lower()
    if suffix not in RECORDING_SUFFIXES:
        raise MarkerFileError(
            f"{name}: unknown recording format; send a {', '.join(RECORDING_SUFFIXES)} file"
        )
    rid = new_id()
    tmp = Path(tempfile.mkdtemp(dir=services.store.tmp_dir))
    try:
        probe = tmp / f"{Path(name).stem[:60] or 'recording'}{suffix}"
        spool_upload(upload, probe)
        frames = load_recording(row, probe, units)
        limit = services.settings.max_batch_frames
        if frames.shape[0] > limit:
            raise InvalidInput(f"{name}: {frames.shape[0]} frames; the limit is {limit}")
        target = recordings_dir(services) / f"{rid}{suffix}"
        write_atomically(target, lambda f: f.write(probe.read_bytes()))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    params = {
        "session_id": session_id,
        "recording": rid,
        "suffix": suffix,
        "file": name,
        "units": units,
        "frames": int(frames.shape[0]),
    }
    return services.jobs.submit(JOB_KIND, params)


def _runner(services: Services):
    def run(ctx: JobContext) -> dict:
        p = ctx.params
        sid, rid, suffix = p["session_id"], p["recording"], p["suffix"]
        check_id(sid, "fit session")
        check_id(rid, "recording")
        if suffix not in RECORDING_SUFFIXES:
            raise MarkerFileError(f"unknown recording suffix {suffix!r}")
        path = recordings_dir(services) / f"{rid}{suffix}"
        try:
            row = services.fit_sessions.row(sid)
            frames = load_recording(row, path, p.get("units", "m"))
            total = len(frames)
            ctx.progress("fitting", 0.0)
            first = []

            def on_frame(i, result):
                if not first:
                    first.append(result.frame)
                ctx.progress("fitting", (i + 1) / total)

            services.fit_sessions.fit(
                sid, list(frames), "job", allow_missing=True, check_first=False, on_frame=on_frame
            )
            start = first[0] if first else None
            return {
                "session_id": sid,
                "frames": total,
                "first_frame": start,
                "last_frame": None if start is None else start + total - 1,
            }
        finally:
            path.unlink(missing_ok=True)

    return run


def register(services: Services) -> None:
    """Register the `fit_file` job runner. Not resumable: frames fitted before a restart are
    stored, and fitting the file again from its start would append them twice."""
    services.jobs.register(JOB_KIND, _runner(services), resumable=False)
