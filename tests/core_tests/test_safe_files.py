"""The atomic writer (core.safe_files.write_atomically) on a full disk: ENOSPC or EDQUOT at any
step raises StorageFullError (an OSError and a ShellPGAError, naming the file), the previous file
is unchanged and no temporary file is left; once there is room again the write succeeds."""

from __future__ import annotations

import errno
import os

import pytest
from shellpga.core.errors import ShellPGAError, StorageFullError
from shellpga.core.io import safe_files
from shellpga.core.io.safe_files import write_atomically

OLD, NEW = b"old contents\n" * 10, b"new contents\n" * 1000


@pytest.fixture
def old_file(tmp_path):
    path = tmp_path / "data.bin"
    path.write_bytes(OLD)
    return path


def test_a_full_disk_mid_write_keeps_the_previous_file(old_file, disk_full):
    """The disk fills after 100 bytes of the new file: half of it was on disk, none is left."""
    with disk_full(old_file.parent, room=100):
        with pytest.raises(StorageFullError) as info:
            write_atomically(old_file, lambda f: f.write(NEW))
    exc = info.value
    assert isinstance(exc, OSError) and isinstance(exc, ShellPGAError)
    assert exc.errno == errno.ENOSPC and exc.filename == str(old_file)
    assert isinstance(exc.__cause__, OSError) and exc.__cause__.errno == errno.ENOSPC
    assert "data.bin" in str(exc) and os.strerror(errno.ENOSPC) in str(exc)
    assert "nothing was changed" in str(exc)
    assert old_file.read_bytes() == OLD
    assert os.listdir(old_file.parent) == ["data.bin"]  # no temporary file

    write_atomically(old_file, lambda f: f.write(NEW))  # room again
    assert old_file.read_bytes() == NEW
    assert os.listdir(old_file.parent) == ["data.bin"]


def _raise(code):
    def fail(*args, **kwargs):
        raise OSError(code, os.strerror(code))

    return fail


@pytest.mark.parametrize("step", ["mkstemp", "fsync", "replace"])
@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT], ids=["ENOSPC", "EDQUOT"])
def test_a_full_disk_at_any_step_keeps_the_previous_file(old_file, monkeypatch, step, code):
    """Creating the temporary file, syncing it (delayed allocation finds the disk full there) and
    renaming it (a directory that must grow) can fail too."""
    target = {
        "mkstemp": (safe_files.tempfile, "mkstemp"),
        "fsync": (safe_files.os, "fsync"),
        "replace": (safe_files.os, "replace"),
    }[step]
    monkeypatch.setattr(*target, _raise(code))
    with pytest.raises(StorageFullError) as info:
        write_atomically(old_file, lambda f: f.write(NEW))
    monkeypatch.undo()
    assert info.value.errno == code and os.strerror(code) in str(info.value)
    assert old_file.read_bytes() == OLD
    assert os.listdir(old_file.parent) == ["data.bin"]


def test_other_os_errors_pass_unchanged(old_file, monkeypatch):
    monkeypatch.setattr(safe_files.os, "fsync", _raise(errno.EIO))
    with pytest.raises(OSError) as info:
        write_atomically(old_file, lambda f: f.write(NEW))
    monkeypatch.undo()
    assert not isinstance(info.value, StorageFullError) and info.value.errno == errno.EIO
    assert old_file.read_bytes() == OLD and os.listdir(old_file.parent) == ["data.bin"]


def test_storage_full_error_reads_as_an_os_error():
    exc = StorageFullError("cannot write m.spga: full", "/x/m.spga", errno.EDQUOT)
    assert str(exc) == "cannot write m.spga: full"
    assert (exc.errno, exc.strerror, exc.filename) == (
        errno.EDQUOT,
        os.strerror(errno.EDQUOT),
        "/x/m.spga",
    )
    assert safe_files.is_storage_full(exc) and safe_files.is_storage_full(
        OSError(errno.ENOSPC, "full")
    )
    assert not safe_files.is_storage_full(OSError(errno.EACCES, "denied"))
    assert not safe_files.is_storage_full(ValueError("no"))
