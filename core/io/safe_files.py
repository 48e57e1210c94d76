"""Writing files so that a reader sees the old one or the new one, never a part; reading `.npy`
entries without trusting their headers. Shared by the model file, the sequence file and the
service's stores. A full disk (ENOSPC, EDQUOT) is reported as `errors.StorageFullError`.
"""

from __future__ import annotations

import errno
import io
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..errors import StorageFullError

#: The errno values of a full disk: no space left, or the user's quota exhausted.
STORAGE_FULL_ERRNOS = frozenset(
    code for code in (errno.ENOSPC, getattr(errno, "EDQUOT", None)) if code is not None
)


def is_storage_full(exc: BaseException) -> bool:
    """Whether `exc` is an OSError of a full disk (ENOSPC or EDQUOT)."""
    return isinstance(exc, OSError) and exc.errno in STORAGE_FULL_ERRNOS


def storage_full_error(exc: OSError, path: str | os.PathLike) -> StorageFullError:
    """The StorageFullError of `exc` (a full disk) raised while `path` was written."""
    path = Path(path)
    return StorageFullError(
        f"cannot write {path.name} in {path.parent}: {os.strerror(exc.errno)}; "
        "nothing was changed (free space and try again)",
        path,
        exc.errno,
    )


def fsync_directory(directory: str | os.PathLike) -> None:
    """Make a rename in `directory` durable (not possible everywhere, e.g. Windows; then a no-op)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomically(path: str | os.PathLike, write: Callable, mode: int = 0o644) -> None:
    """Call write(f) on a temporary file beside `path` (opened 'w+b'), then fsync it, give it
    `mode` (mkstemp creates 0600; files are meant to be readable by a service account), rename it
    over `path` and fsync the directory. On any error the temporary file is removed and `path` is
    left as it was; a full disk (ENOSPC, EDQUOT, at any step) raises StorageFullError."""
    path = Path(path)
    try:
        _write_atomically(path, write, mode)
    except OSError as exc:
        if is_storage_full(exc) and not isinstance(exc, StorageFullError):
            raise storage_full_error(exc, path) from exc
        raise


def _write_atomically(path: Path, write: Callable, mode: int) -> None:
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w+b") as f:
            write(f)
            f.flush()
            if hasattr(os, "fchmod"):
                os.fchmod(f.fileno(), mode)
            os.fsync(f.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise
    fsync_directory(path.parent)


def read_npy(raw: bytes, kinds: str = "uif") -> np.ndarray:
    """The array of `.npy` bytes, as an own, writable C-ordered array. The header is parsed and
    checked against the byte count before anything is allocated (a forged shape cannot make us
    allocate more than the entry holds); object arrays are refused. Raises ValueError with the
    reason."""
    buf = io.BytesIO(raw)
    version = np.lib.format.read_magic(buf)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(buf)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(buf)
    else:
        raise ValueError(f"unsupported .npy version {version}")
    if dtype.hasobject or dtype.kind not in kinds:
        raise ValueError(f"unsupported dtype {dtype}")
    count = math.prod(shape)
    offset = buf.tell()
    if len(raw) - offset != count * dtype.itemsize:
        raise ValueError(
            f"holds {len(raw) - offset} data bytes, its header says {count * dtype.itemsize}"
        )
    flat = np.frombuffer(raw, dtype=dtype, count=count, offset=offset)
    return flat.reshape(shape, order="F" if fortran else "C").copy(order="C")
