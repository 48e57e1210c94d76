"""One exception hierarchy for everything core rejects or fails at.

Every error names the problem in its message; callers (CLI, service) map the class to an exit code or
an HTTP status without parsing text.
"""

import errno as _errno
import os as _os


class ShellPGAError(Exception):
    """Base class of every error raised by shellpga.core."""


class MeshError(ShellPGAError, ValueError):
    """A mesh (or a set of meshes) cannot be used."""


class MeshFormatError(MeshError):
    """A file cannot be read as a triangle mesh (unknown format, unreadable, not triangles)."""


class MeshTooLargeError(MeshFormatError):
    """A mesh file expands past the limit on decompressed data (a .gz or an .npz entry larger than
    `limit` bytes once decompressed): refused before more is read. `limit` is that bound."""

    def __init__(self, message: str, limit: int | None = None):
        super().__init__(message)
        self.limit = limit


class NonFiniteError(MeshError):
    """Vertex coordinates (or other numeric input) contain NaN or inf."""


class EmptyMeshError(MeshError):
    """A mesh has no faces (or no vertices)."""


class DegenerateFaceError(MeshError):
    """A face has (numerically) zero area, or repeats a vertex."""


class NonManifoldError(MeshError):
    """An edge is shared by more than two faces, or two neighbouring faces disagree on orientation."""


class IsolatedVertexError(MeshError):
    """A vertex belongs to no face: the energy does not see it and the Hessian would be singular."""


class TopologyMismatchError(MeshError):
    """Meshes of one set differ in vertex count or in their face array."""


class ParameterError(ShellPGAError, ValueError):
    """A numeric parameter is out of its admissible range (mu, lam, eta, K, t, tolerances, ...)."""


class SolverError(ShellPGAError, RuntimeError):
    """A nonlinear or linear solve failed; the message says which and why."""


class ConvergenceError(SolverError):
    """Newton's method stopped before reaching its tolerance (iteration cap or stalled line search).

    `report` carries the solver statistics at the point it gave up.
    """

    def __init__(self, message: str, report=None):
        super().__init__(message)
        self.report = report


class FactorizationError(SolverError):
    """A sparse factorisation failed (matrix not positive definite or singular)."""


class ExecutorError(ShellPGAError, RuntimeError):
    """The executor could not run a round's tasks: cluster unreachable, tasks lost or stalled."""


class ModelFileError(ShellPGAError, ValueError):
    """A model file cannot be read: not a model file, truncated, or its checksum does not match."""


class ModelVersionError(ModelFileError):
    """A model file was written in a format version this release does not read."""


class MarkerError(ShellPGAError, ValueError):
    """A marker layout (where markers sit on the mesh) is malformed or does not fit the mesh."""


class MarkerFileError(MarkerError):
    """A file of recorded marker frames cannot be read (format, truncation, shape, labels)."""


class SequenceError(ShellPGAError, ValueError):
    """A fitted motion sequence is inconsistent (shapes, non-finite values, bad metadata)."""


class SequenceFileError(SequenceError):
    """A sequence file cannot be read: not a sequence file, truncated, or corrupted."""


class SequenceVersionError(SequenceFileError):
    """A sequence file was written in a format version this release does not read."""


class StorageFullError(ShellPGAError, OSError):
    """A file could not be written: no space left on its device (ENOSPC) or the disk quota is
    exhausted (EDQUOT). Raised by the atomic writer (`safe_files.write_atomically`) after it has
    removed its temporary file: the previous file at `path`, if any, is unchanged. An OSError too
    (`errno`, `strerror`, `filename` are set), so handlers of OS errors still see it."""

    def __init__(self, message: str, path=None, errno: int = _errno.ENOSPC):
        super().__init__(message)
        self.errno = errno
        self.strerror = _os.strerror(errno)
        self.filename = None if path is None else _os.fspath(path)
        self.path = self.filename

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "no space left on the device"
