r"""Reading recorded marker frames: motion-capture trajectories the model is fitted to.

Formats (by suffix):

  .npy   an array (frames, L, 3), or (L, 3) for one frame; never unpickled
  .csv   one row per frame, 3L columns x, y, z per marker; an optional header row of
         `<label>_x, <label>_y, <label>_z` (also `<label>:X`, `<label>.x`, `<label> x`), after
         optional leading `frame` / `time` columns, which are skipped; empty cells are missing
  .c3d   through ezc3d (the C3D reference implementation): POINT:LABELS (and LABELS2, ...),
         POINT:RATE, POINT:UNITS; a sample is missing where its residual is negative or its
         coordinates are all zero (the C3D convention)

A missing sample is NaN in all three coordinates. Coordinates are float64 in the requested `units`
("m", "cm" or "mm"); C3D files declare theirs, .npy and .csv files are taken to be in `units` unless
`source_units` says otherwise. Errors are `MarkerFileError`, naming the file and the problem.
"""

from __future__ import annotations

import csv
import io
import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import MarkerError, MarkerFileError
from .markers import match_labels

__all__ = ["MARKER_FORMATS", "MarkerFrames", "load_marker_frames"]

MARKER_FORMATS = ("npy", "csv", "c3d")

# Lengths in millimetres: conversions are then an exact integer multiply or divide.
_UNIT_MM = {"m": 1000, "cm": 10, "mm": 1}
_UNIT_ALIASES = {
    "m": "m",
    "meter": "m",
    "meters": "m",
    "metre": "m",
    "metres": "m",
    "cm": "cm",
    "centimeter": "cm",
    "centimeters": "cm",
    "centimetre": "cm",
    "centimetres": "cm",
    "mm": "mm",
    "millimeter": "mm",
    "millimeters": "mm",
    "millimetre": "mm",
    "millimetres": "mm",
}
# Leading CSV columns that are not marker coordinates.
_INDEX_COLUMNS = frozenset({"frame", "frames", "frame#", "sub frame", "subframe", "time", "t"})
_AXIS_RE = re.compile(r"^(?P<label>.+?)\s*[_:.\s-]\s*(?P<axis>[xyzXYZ])$")


@dataclass(frozen=True, eq=False)
class MarkerFrames:
    """Recorded marker positions.

    positions     (frames, L, 3) float64 in `units`, NaN where a sample is missing
    names         the L marker labels, or None when the file has none
    rate          frames per second, or None when the file does not say
    source_units  the units the file's coordinates were in ("m", "cm", "mm")
    units         the units of `positions`
    """

    positions: np.ndarray
    names: list[str] | None
    rate: float | None
    source_units: str
    units: str = "m"

    @property
    def frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def L(self) -> int:
        """Number of markers."""
        return int(self.positions.shape[1])

    @property
    def present(self) -> np.ndarray:
        """(frames, L) bool: where a sample was recorded."""
        return ~np.isnan(self.positions[..., 0])


def _unit(value, what: str) -> str:
    key = str(value).strip().lower()
    if key not in _UNIT_ALIASES:
        raise MarkerFileError(f"{what} {value!r} is not a length unit; use one of m, cm, mm")
    return _UNIT_ALIASES[key]


def _convert(x: np.ndarray, source: str, target: str) -> np.ndarray:
    a, b = _UNIT_MM[source], _UNIT_MM[target]
    if a == b:
        return x
    return x * (a // b) if a > b else x / (b // a)


# --- .npy -------------------------------------------------------------------------------------


def _read_npy(path: Path, name: str) -> tuple[np.ndarray, None, None, None]:
    try:
        a = np.load(path, allow_pickle=False)
    except ValueError as exc:  # object arrays (would need pickle), bad headers
        raise MarkerFileError(f"{name}: cannot read as .npy ({exc})") from exc
    except (OSError, EOFError) as exc:  # truncated data, not an .npy at all
        raise MarkerFileError(f"{name}: cannot read as .npy ({exc})") from exc
    if not isinstance(a, np.ndarray):
        raise MarkerFileError(f"{name}: not a single .npy array")
    if a.dtype.kind not in "iuf":
        raise MarkerFileError(f"{name}: holds dtype {a.dtype}, not numbers")
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[2] != 3:
        raise MarkerFileError(
            f"{name}: marker array must be (frames, L, 3) or (L, 3), got shape {a.shape}"
        )
    return a.astype(np.float64), None, None, None


# --- .csv -------------------------------------------------------------------------------------


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _parse_header(header: list[str], name: str) -> tuple[int, list[str]]:
    """(number of leading index columns, marker labels) from a CSV header row."""
    cells = [c.strip() for c in header]
    skip = 0
    while skip < len(cells) and cells[skip].lower() in _INDEX_COLUMNS:
        skip += 1
    coords = cells[skip:]
    if not coords or len(coords) % 3:
        raise MarkerFileError(
            f"{name}: header has {len(coords)} coordinate columns, not 3 per marker"
            + (f" (after {skip} frame/time column(s))" if skip else "")
        )
    labels = []
    for m in range(len(coords) // 3):
        triple = coords[3 * m : 3 * m + 3]
        parsed = [_AXIS_RE.match(c) for c in triple]
        ok = all(parsed) and [p["axis"].lower() for p in parsed] == ["x", "y", "z"]
        if not ok or len({p["label"] for p in parsed}) != 1:
            col = skip + 3 * m + 1
            raise MarkerFileError(
                f"{name}: header columns {col}..{col + 2} {triple} are not one marker's x, y, z "
                "(expected e.g. 'LFWT_x, LFWT_y, LFWT_z' or 'LFWT:X, LFWT:Y, LFWT:Z')"
            )
        labels.append(parsed[0]["label"])
    return skip, labels


def _read_csv(path: Path, name: str) -> tuple[np.ndarray, list[str] | None, None, None]:
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise MarkerFileError(f"{name}: not a UTF-8 text file") from exc
    try:
        rows = [
            (i + 1, row)
            for i, row in enumerate(csv.reader(io.StringIO(text)))
            if len(row) > 1 or (row and row[0].strip())  # skip blank lines, keep ",,," rows
        ]
    except csv.Error as exc:
        raise MarkerFileError(f"{name}: cannot parse as CSV ({exc})") from exc
    if not rows:
        raise MarkerFileError(f"{name}: the file is empty")
    labels = None
    skip = 0
    first = [c.strip() for c in rows[0][1]]
    if any(first) and not any(_is_number(c) for c in first if c):
        while first and not first[-1]:  # trailing separators
            first.pop()
        skip, labels = _parse_header(first, name)
        width = len(first)
        rows = rows[1:]
        if not rows:
            raise MarkerFileError(f"{name}: the file holds no frames (a header only)")
    else:
        width = len(rows[0][1])
        if width % 3:
            raise MarkerFileError(
                f"{name}: line {rows[0][0]} has {width} columns, not 3 per marker"
            )
    columns = labels and [f"{lab}_{ax}" for lab in labels for ax in "xyz"]
    out = np.empty((len(rows), width - skip), dtype=np.float64)
    for r, (line, row) in enumerate(rows):
        if len(row) != width:
            if len(row) < width or any(c.strip() for c in row[width:]):
                raise MarkerFileError(
                    f"{name}: line {line} has {len(row)} columns, expected {width}"
                )
            row = row[:width]
        for c, cell in enumerate(row[skip:]):
            cell = cell.strip()
            if not cell:
                out[r, c] = np.nan
                continue
            try:
                out[r, c] = float(cell)
            except ValueError:
                where = f"column {skip + c + 1}" + (f" ({columns[c]})" if columns else "")
                raise MarkerFileError(
                    f"{name}: line {line}, {where}: {cell!r} is not a number"
                ) from None
    return out.reshape(len(rows), -1, 3), labels, None, None


# --- .c3d -------------------------------------------------------------------------------------


def _c3d_header(path: Path, name: str) -> tuple[int | None, int]:
    """(frames the header declares, or None when it cannot say; bytes the data needs).

    Read from the raw 512-byte header before ezc3d sees the file: ezc3d reads a truncated file as
    a shorter one, without complaint.
    """
    with open(path, "rb") as f:
        head = f.read(512)
        if len(head) < 512 or head[1] != 0x50:
            raise MarkerFileError(f"{name}: not a C3D file (no C3D header)")
        f.seek((head[0] - 1) * 512 if head[0] else 0)
        param = f.read(4)
    if len(param) < 4 or head[0] == 0:
        raise MarkerFileError(f"{name}: C3D file is truncated (no parameter section)")
    processor = param[3] - 83  # 1 Intel, 2 DEC, 3 MIPS
    if processor not in (1, 2, 3):
        raise MarkerFileError(f"{name}: C3D file has an unknown processor type ({param[3]})")
    end = ">" if processor == 3 else "<"
    points, analog_per_frame, first, last = struct.unpack(end + "HHHH", head[2:10])
    (data_start,) = struct.unpack(end + "H", head[16:18])
    # The scale factor's sign says float (negative) or integer storage; only its sign bit is read,
    # which sits in a different byte for each processor's float format.
    negative = head[{1: 15, 2: 13, 3: 12}[processor]] & 0x80
    word = 4 if negative else 2
    # The header's frame words are 16-bit: longer recordings (and some writers) leave them unusable.
    frames = last - first + 1 if 0 < first <= last < 0xFFFF else None
    needed = (data_start - 1) * 512 + (frames or 0) * (4 * points + analog_per_frame) * word
    return frames, needed


def _c3d_labels(point: dict, n: int, name: str) -> list[str]:
    labels: list[str] = []
    for key in ["LABELS"] + [f"LABELS{i}" for i in range(2, 100)]:
        if key not in point:
            break
        labels.extend(str(s).strip() for s in point[key]["value"])
    if len(labels) < n:
        raise MarkerFileError(f"{name}: POINT:LABELS names {len(labels)} of its {n} points")
    return labels[:n]


def _read_c3d(path: Path, name: str, source_units: str | None):
    try:
        import ezc3d
    except ImportError as exc:  # a declared dependency; guards a broken environment
        raise MarkerFileError(f"{name}: reading C3D files needs ezc3d (pip install ezc3d)") from exc
    frames_declared, needed = _c3d_header(path, name)
    size = path.stat().st_size
    if size < needed:
        raise MarkerFileError(
            f"{name}: C3D file is truncated ({size} bytes; its header declares "
            f"{frames_declared} frames, which need {needed})"
        )
    try:
        c = ezc3d.c3d(str(path))
    except Exception as exc:  # ezc3d raises OSError / RuntimeError for malformed files
        raise MarkerFileError(f"{name}: cannot read as C3D ({exc})") from exc
    data = np.asarray(c["data"]["points"], dtype=np.float64)  # (4, L, frames), row 3 all ones
    if data.ndim != 3 or data.shape[1] == 0:
        raise MarkerFileError(f"{name}: C3D file holds no 3D points")
    n, frames = data.shape[1], data.shape[2]
    if frames_declared is not None and frames < frames_declared:
        raise MarkerFileError(
            f"{name}: C3D file is truncated (read {frames} of {frames_declared} frames)"
        )
    point = c["parameters"].get("POINT", {})
    labels = _c3d_labels(point, n, name)
    rate = None
    if "RATE" in point and len(point["RATE"]["value"]):
        rate = float(point["RATE"]["value"][0])
    if not rate or not np.isfinite(rate) or rate <= 0:
        rate = float(c["header"]["points"]["frame_rate"]) or None
    if source_units is None:
        declared = list(point.get("UNITS", {}).get("value", []))
        if not declared or not str(declared[0]).strip():
            raise MarkerFileError(f"{name}: C3D file declares no POINT:UNITS; pass source_units")
        try:
            source_units = _unit(declared[0], "POINT:UNITS")
        except MarkerFileError as exc:
            raise MarkerFileError(f"{name}: {exc}; pass source_units") from exc
    xyz = np.transpose(data[:3], (2, 1, 0)).copy()  # (frames, L, 3)
    missing = np.all(xyz == 0.0, axis=2)
    residuals = c["data"]["meta_points"].get("residuals")
    if residuals is not None and np.shape(residuals) == (1, n, frames):
        missing |= np.asarray(residuals)[0].T < 0
    xyz[missing] = np.nan
    return xyz, labels, rate, source_units


# --- entry point ------------------------------------------------------------------------------


def load_marker_frames(
    path, names=None, units: str = "m", *, source_units: str | None = None
) -> MarkerFrames:
    """Read marker frames from a .npy, .csv or .c3d file.

    `names`: the labels to keep, in this order (e.g. a layout's names); a label may also match a
    file label without its "Subject:" prefix (see `match_labels`). `units`: those of the result.
    `source_units`: the file's units; for C3D files it overrides POINT:UNITS, for .npy and .csv
    (which declare none) it defaults to `units`.

    Raises `MarkerFileError` for an unknown suffix, an unreadable, truncated or malformed file,
    a wrong array shape, non-numeric or infinite values, labels the file lacks, no frames, and a
    (kept) marker that is missing in every frame.
    """
    path = Path(path)
    name = path.name
    units = _unit(units, "units")
    if source_units is not None:
        source_units = _unit(source_units, "source_units")
    kind = path.suffix.lower().lstrip(".")
    if kind not in MARKER_FORMATS:
        raise MarkerFileError(
            f"{name}: unknown marker file format '{kind or '(none)'}'; "
            f"use one of {', '.join('.' + k for k in MARKER_FORMATS)}"
        )
    if not path.exists():
        raise MarkerFileError(f"{name}: cannot read file (no such file: {os.path.abspath(path)})")
    if not path.is_file():  # ezc3d never returns on a directory
        raise MarkerFileError(
            f"{name}: cannot read file ({os.path.abspath(path)} is not a regular file)"
        )
    try:
        if kind == "npy":
            xyz, labels, rate, declared = _read_npy(path, name)
        elif kind == "csv":
            xyz, labels, rate, declared = _read_csv(path, name)
        else:
            xyz, labels, rate, declared = _read_c3d(path, name, source_units)
    except OSError as exc:
        raise MarkerFileError(f"{name}: cannot read file ({exc.strerror or exc})") from exc
    src = declared or source_units or units

    if xyz.shape[0] == 0:
        raise MarkerFileError(f"{name}: the file holds no frames")
    if xyz.shape[1] == 0:
        raise MarkerFileError(f"{name}: the file holds no markers")
    if np.isinf(xyz).any():
        f, l, _ = np.argwhere(np.isinf(xyz))[0]
        raise MarkerFileError(f"{name}: frame {f}, {_marker(labels, l)} has an infinite coordinate")
    if labels is not None and len(labels) != xyz.shape[1]:
        raise MarkerFileError(f"{name}: {len(labels)} labels for {xyz.shape[1]} markers")
    if names is not None:
        if isinstance(names, (str, bytes)):
            raise MarkerFileError(f"names must be a list of labels, got the string {names!r}")
        names = [str(s) for s in names]
        if labels is None:
            raise MarkerFileError(
                f"{name}: the file has no marker labels, so markers cannot be selected by name"
            )
        try:
            columns = match_labels(names, labels, what=name)
        except MarkerError as exc:
            raise MarkerFileError(str(exc)) from exc
        xyz = xyz[:, columns]
        labels = names  # the columns now follow `names` (a file label may carry a prefix)
    # A sample is missing as a whole: a NaN in any coordinate blanks the point.
    xyz[np.isnan(xyz).any(axis=2)] = np.nan
    empty = np.isnan(xyz[..., 0]).all(axis=0)
    if empty.any():
        which = ", ".join(_marker(labels, l) for l in np.flatnonzero(empty)[:10])
        raise MarkerFileError(
            f"{name}: {int(empty.sum())} marker(s) missing in every frame: {which}"
        )
    positions = np.ascontiguousarray(_convert(xyz, src, units), dtype=np.float64)
    positions.setflags(write=False)
    return MarkerFrames(positions, labels, rate, src, units)


def _marker(labels, l: int) -> str:
    return f"marker {l}" + (f" ({labels[l]!r})" if labels is not None else "")
