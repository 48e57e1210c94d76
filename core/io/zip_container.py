"""The zip container under shellpga's file formats (models `.spga`, fitted sequences `.npz`).

Entries are stored, not compressed, with a fixed timestamp, so the same content gives the same
bytes; arrays carry SHA-256 digests of their C-order bytes in the metadata; every read names the
file and the entry at fault, in the format's own error class.
"""

from __future__ import annotations

import hashlib
import zipfile
from pathlib import Path

import numpy as np

#: The timestamp of every entry (zip's epoch): files do not change with the time of writing.
ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def shellpga_version() -> str:
    """The installed shellpga's version, recorded in files ("unknown" outside an install)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("shellpga")
    except PackageNotFoundError:
        return "unknown"


def json_default(obj):
    """numpy scalars and arrays as JSON numbers and lists (`json.dumps(default=...)`)."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def array_sha256(a: np.ndarray) -> str:
    """SHA-256 of the array's C-order bytes (its dtype and shape are recorded beside it)."""
    return hashlib.sha256(np.ascontiguousarray(a).reshape(-1).view(np.uint8)).hexdigest()


def describe(exc: BaseException) -> str:
    return str(exc) or type(exc).__name__


def corrupted(path: Path, detail: str, *, kind: str, error: type[Exception]) -> Exception:
    """The error of a `kind` file ("model", "sequence") that is truncated or damaged."""
    return error(f"{path}: {kind} file is truncated or corrupted ({detail})")


def read_entry(
    path: Path,
    zf: zipfile.ZipFile,
    name: str,
    limit: int | None = None,
    *,
    kind: str,
    error: type[Exception],
    stored_only: bool = False,
) -> bytes:
    """The bytes of entry `name`, its CRC-32 checked; `error` where it is missing, larger than
    `limit` bytes, compressed (with `stored_only`) or damaged."""
    try:
        info = zf.getinfo(name)
    except KeyError:
        raise error(f"{path}: {kind} file is missing entry {name!r}") from None
    if stored_only and info.compress_type != zipfile.ZIP_STORED:
        raise error(f"{path}: entry {name!r} is compressed; shellpga stores entries")
    if limit is not None and info.file_size > limit:
        raise error(f"{path}: entry {name!r} is implausibly large ({info.file_size} B)")
    try:
        return zf.read(info)
    # Damage surfaces from zipfile's internals as many exception types (BadZipFile, zlib errors,
    # EOFError, a RuntimeError for a flipped encryption bit, ...).
    except Exception as exc:
        raise corrupted(path, f"entry {name!r}: {describe(exc)}", kind=kind, error=error) from exc
