"""The file store under the data directory: models by content digest, datasets by id.

    <data_dir>/models/<digest>.spga    one model file each (`shellpga.core.save_model`); the name
                                       is the model digest, so a file is its own id and the same
                                       model stored twice is one file
    <data_dir>/datasets/<id>.npz       vertices (n, M, 3) float64, faces (F, 3) int64, names (n,)
    <data_dir>/tmp/                    uploads being validated; emptied at start

Every write is atomic (`shellpga.core.write_atomically`: a temporary file in the
target directory, fsync, rename, fsync of the directory); a crash leaves either the old state or
the new, never a partial file; a full disk raises `StorageFullError` (the service's 507) with the
previous files unchanged and no temporary file left. Datasets are read back entry by entry through `read_npy` (headers
checked against the bytes, nothing unpickled). Names are built only from validated ids (hex
digits), never from client text, so no path can leave the store.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile
import uuid
import zipfile
from pathlib import Path
from typing import BinaryIO

import numpy as np
from shellpga.core import (
    ShapeModel,
    fsync_directory,
    is_storage_full,
    load_model,
    model_digest,
    read_npy,
    save_model,
    storage_full_error,
    write_atomically,
)

_DIGEST = re.compile(r"[0-9a-f]{64}")
_ID = re.compile(r"[0-9a-f]{32}")


class DataDirInUse(RuntimeError):
    """The data directory is held by another server process."""


def spool_upload(source: BinaryIO, path: Path) -> None:
    """Copy an upload's stream to `path` (under the store's tmp/) in 1 MiB chunks. A full disk
    raises StorageFullError; the caller removes its temporary directory either way."""
    try:
        with open(path, "wb") as out:
            while chunk := source.read(1 << 20):
                out.write(chunk)
    except OSError as exc:
        if is_storage_full(exc):
            raise storage_full_error(exc, path) from exc
        raise


def new_id() -> str:
    """A fresh random id: 32 lowercase hex digits."""
    return uuid.uuid4().hex


class Store:
    def __init__(self, root: Path):
        self.root = Path(root)
        self.models_dir = self.root / "models"
        self.datasets_dir = self.root / "datasets"
        self.tmp_dir = self.root / "tmp"

    def lock(self) -> None:
        """Hold the data directory for this process (an advisory lock, released when the process
        ends, however it ends): two servers on one directory would take each other's running
        jobs for crashed ones. Raises DataDirInUse."""
        self.root.mkdir(parents=True, exist_ok=True)
        try:
            import fcntl
        except ImportError:  # pragma: no cover (Windows: no advisory locks; not guarded)
            return
        f = open(self.root / ".lock", "a+")
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            raise DataDirInUse(
                f"another shellpga server is using the data directory {self.root}; stop it or "
                "choose another (--data-dir / SHELLPGA_DATA_DIR)"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        self._lock_file = f

    def unlock(self) -> None:
        f = getattr(self, "_lock_file", None)
        if f is not None:
            f.close()
            self._lock_file = None

    def init(self) -> None:
        """Create the directories; remove what an interrupted write or upload left behind."""
        for d in (self.models_dir, self.datasets_dir, self.tmp_dir):
            d.mkdir(parents=True, exist_ok=True)
        for d in (self.models_dir, self.datasets_dir):
            for leftover in d.glob(".*.tmp"):
                leftover.unlink(missing_ok=True)
        for leftover in self.tmp_dir.iterdir():
            if leftover.is_dir():
                shutil.rmtree(leftover, ignore_errors=True)
            else:
                leftover.unlink(missing_ok=True)

    # --- models ---------------------------------------------------------------------------------

    def model_path(self, digest: str) -> Path:
        if not _DIGEST.fullmatch(digest):
            raise ValueError(f"not a model digest: {digest!r}")
        return self.models_dir / f"{digest}.spga"

    def put_model(self, model: ShapeModel) -> tuple[str, int]:
        """Store a model under its digest; (digest, bytes). Storing it again changes nothing."""
        digest = model_digest(model)
        path = self.model_path(digest)
        if not path.exists():
            written = save_model(model, path)  # atomic: temporary file, fsync, rename
            if written != digest:  # pragma: no cover (save_model returns model_digest)
                raise RuntimeError("model digest changed while saving")
        return digest, path.stat().st_size

    def adopt_model_file(self, validated: Path, digest: str) -> int:
        """Move an uploaded model file (already read back by `load_model`) into the store."""
        path = self.model_path(digest)
        if path.exists():
            validated.unlink(missing_ok=True)
        else:
            try:
                with open(validated, "rb") as f:
                    os.fsync(f.fileno())
                os.replace(validated, path)
            except OSError as exc:
                if is_storage_full(exc):
                    raise storage_full_error(exc, path) from exc
                raise
            fsync_directory(self.models_dir)
        return path.stat().st_size

    def load_model(self, digest: str) -> ShapeModel:
        return load_model(self.model_path(digest))

    def model_digests(self) -> list[str]:
        """Digests of the model files present."""
        return sorted(p.stem for p in self.models_dir.glob("*.spga") if _DIGEST.fullmatch(p.stem))

    def link_model(self, old: str, new: str) -> None:
        """File the model stored as `old` under `new` as well (a hard link, or a copy where the
        filesystem has none); nothing happens where `new` is stored already (the same content).
        With `delete_model(old)` after it, a crash in between leaves the file under one name or
        both, never neither."""
        source, target = self.model_path(old), self.model_path(new)
        if target.exists():
            return
        try:
            os.link(source, target)
        except OSError:
            shutil.copy2(source, target)
        fsync_directory(self.models_dir)

    def delete_model(self, digest: str) -> None:
        self.model_path(digest).unlink(missing_ok=True)
        fsync_directory(self.models_dir)

    # --- datasets -------------------------------------------------------------------------------

    def dataset_path(self, dataset_id: str) -> Path:
        if not _ID.fullmatch(dataset_id):
            raise ValueError(f"not a dataset id: {dataset_id!r}")
        return self.datasets_dir / f"{dataset_id}.npz"

    def put_dataset(
        self, dataset_id: str, vertices: np.ndarray, faces: np.ndarray, names: list[str]
    ) -> tuple[int, str]:
        """Store (n, M, 3) vertices and (F, 3) faces; (bytes, sha256 of the arrays)."""
        vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        faces = np.ascontiguousarray(faces, dtype=np.int64)
        h = hashlib.sha256()
        h.update(str(vertices.shape).encode())
        h.update(vertices.tobytes())
        h.update(faces.tobytes())
        path = self.dataset_path(dataset_id)
        write_atomically(
            path,
            lambda f: np.savez(
                f, vertices=vertices, faces=faces, names=np.asarray(names, dtype=str)
            ),
        )
        return path.stat().st_size, h.hexdigest()

    def load_dataset(self, dataset_id: str) -> tuple[np.ndarray, np.ndarray]:
        """(vertices (n, M, 3), faces (F, 3)) of a stored dataset."""
        path = self.dataset_path(dataset_id)
        with zipfile.ZipFile(path) as zf:
            try:
                vertices = read_npy(zf.read("vertices.npy"), "f")
                faces = read_npy(zf.read("faces.npy"), "iu")
            except (KeyError, ValueError) as exc:
                raise ValueError(f"dataset file {path.name} is damaged ({exc})") from None
        return vertices, faces

    def delete_dataset(self, dataset_id: str) -> None:
        self.dataset_path(dataset_id).unlink(missing_ok=True)
        fsync_directory(self.datasets_dir)

    # --- uploads --------------------------------------------------------------------------------

    def temp_dir(self) -> Path:
        """A fresh directory for one upload (remove it when done; start-up clears leftovers)."""
        return Path(tempfile.mkdtemp(dir=self.tmp_dir))
