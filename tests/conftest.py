"""Shared test helpers: where the real meshes live, and small random meshes built in memory.

The real meshes are third-party data in ``../shared/data`` beside the repository (never copied into
it); tests that need them skip with a clear reason when that folder is absent.
"""

from __future__ import annotations

import errno
import gzip
import os

# Before anything imports jax: the tests run on the CPU, whatever accelerator the machine has.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import trimesh  # noqa: E402
from shellpga.cli import enable_kernel_cache  # noqa: E402
from shellpga.core import (  # noqa: E402
    DEMO_GRID,
    DEMO_TUBES,
    Topology,
)

# The in-process kernels share the compilation cache of the CLI and servers the tests start.
enable_kernel_cache()

#: ../shared/data, relative to the repository root (tests/ -> repository -> its parent).
DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def require_data(relpath: str | os.PathLike = "") -> Path:
    """Path of `relpath` under the shared data folder; skips the calling test when it is absent."""
    path = DATA_DIR / relpath
    if not DATA_DIR.is_dir():
        pytest.skip(f"shared test data not found: {DATA_DIR} is absent (../shared/data)")
    if not path.exists():
        pytest.skip(f"shared test data not found: {path} is absent")
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared data folder (skips when absent)."""
    return require_data()


@pytest.fixture(scope="session")
def data_path():
    """`require_data` as a fixture: `data_path("goast/cactus/cactus0.ply")` -> Path, or skip."""
    return require_data


# --- small random meshes -------------------------------------------------------------------------


def random_closed_mesh(seed: int = 0, subdivisions: int = 1, noise: float = 0.02):
    """Icosphere (radius 1) with every vertex moved by N(0, noise^2): (vertices (M, 3), Topology).

    The perturbation is small against the edge length (about 0.6 at subdivisions=1), so the mesh
    stays convex and free of degenerate faces.
    """
    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    rng = np.random.default_rng(seed)
    vertices = np.asarray(ico.vertices, dtype=np.float64)
    vertices = vertices + rng.normal(scale=noise, size=vertices.shape)
    vertices.setflags(write=False)
    return vertices, Topology.from_faces(np.asarray(ico.faces), vertices.shape[0])


def grid_faces(n: int) -> np.ndarray:
    """Faces of an n x n vertex grid (row-major ids), two triangles per cell, one orientation."""
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    v00 = (i * n + j).ravel()
    v01, v10, v11 = v00 + 1, v00 + n, v00 + n + 1
    # Alternate the diagonal so that no vertex sees only one diagonal direction.
    flip = ((i + j) % 2 == 1).ravel()
    a = np.where(flip[:, None], np.stack([v00, v10, v01], 1), np.stack([v00, v10, v11], 1))
    b = np.where(flip[:, None], np.stack([v01, v10, v11], 1), np.stack([v00, v11, v01], 1))
    return np.concatenate([a, b]).astype(np.int64)


def random_open_mesh(seed: int = 1, n: int = 6, noise: float = 0.05):
    """Unit square as an n x n grid, vertices jittered in-plane and in z: (vertices, Topology)."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(0.0, 1.0, n), np.linspace(0.0, 1.0, n), indexing="ij")
    h = 1.0 / (n - 1)
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    vertices[:, :2] += rng.uniform(-0.15 * h, 0.15 * h, size=(n * n, 2))
    vertices[:, 2] += rng.normal(scale=noise, size=n * n)
    vertices.setflags(write=False)
    return vertices, Topology.from_faces(grid_faces(n), n * n)


# Session-scoped (the arrays are read-only; copy before editing): modules may build module-scoped
# fixtures on them, and the jit caches of core see the same shapes throughout.


@pytest.fixture(scope="session")
def closed_mesh():
    """A small random closed mesh: perturbed icosphere, 42 vertices, 80 faces (fixed seed)."""
    return random_closed_mesh()


@pytest.fixture(scope="session")
def open_mesh():
    """A small random open mesh: 6 x 6 grid on the unit square with perturbed z (fixed seed)."""
    return random_open_mesh()


# --- generated tubes ------------------------------------------------------------------------------

#: One tube resolution for every test that uses tubes, the demo's: they share compiled JAX kernels
#: (with the servers and CLI runs of the tests too).
TUBE_SIZE = DEMO_GRID


def tube_family(*bends_twists):
    """Tubes of `TUBE_SIZE` with the given (bend, twist) pairs: (ShellEnergy, (n, M, 3))."""
    from shellpga.core import ShellEnergy, tube_faces, tube_vertices

    faces = tube_faces(*TUBE_SIZE)
    shapes = np.stack([tube_vertices(*TUBE_SIZE, bend=b, twist=t) for b, t in bends_twists])
    return ShellEnergy(Topology.from_faces(faces, shapes.shape[1])), shapes


# --- one small built model, shared by the tests of everything that uses a model -----------------

#: The training tubes (bend, twist) of `tube_model` (the demo model's); `HELD_OUT_TUBE` is a pose
#: it has not seen.
MODEL_TUBES = DEMO_TUBES
HELD_OUT_TUBE = (0.8, 0.1)
MODEL_COARSE = 120


@pytest.fixture(scope="session")
def tube_model():
    """A K = 2, J = 2 model of the five `MODEL_TUBES`, solved on 120 coarse vertices, the energy
    in the meshes' own units (length scale 1, which the projection and fitting tests' tolerances
    were set in; builds at the default unit are tested in test_model_building and over the
    service); its build progress is recorded in stats["_progress"] (not saved)."""
    from shellpga.core import BuildOptions, build_model

    energy, shapes = tube_family(*MODEL_TUBES)
    stages = []
    built = build_model(
        shapes,
        energy.topology.faces,
        BuildOptions(K=2, J=2, coarse_vertices=MODEL_COARSE, name="tubes", length_scale=1.0),
        progress=lambda stage, fraction: stages.append((stage, fraction)),
    )
    built.stats["_progress"] = stages
    return built


@pytest.fixture(scope="session")
def tube_model_file(tube_model, tmp_path_factory) -> bytes:
    """`tube_model` as the bytes of its .spga file: a model to upload to a server of one's own
    (tests that use it do not wait for the session server's build, and run beside it)."""
    from shellpga.core import save_model

    path = tmp_path_factory.mktemp("tube-model") / "tubes.spga"
    save_model(tube_model, path)
    return path.read_bytes()


@pytest.fixture(scope="session")
def tube_space(tube_model):
    """The `ModelSpace` of `tube_model` (energies and maps cached across tests)."""
    from shellpga.core import ModelSpace

    return ModelSpace(tube_model)


# --- decompression bombs -------------------------------------------------------------------------

#: A valid ASCII PLY header (three vertices, one face); a bomb's spaces follow it.
BOMB_HEADER = (
    b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
    b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
)


def write_gzip_bomb(path, expanded: int, head: bytes = BOMB_HEADER, fill: bytes = b" ") -> Path:
    """A gzip file at `path` that decompresses to `head` and then `expanded` bytes of `fill`.

    Written piece by piece: one gzip member of `head`, then the same small member (1 MiB of
    `fill`, about 1 KB compressed) repeated, so a 3 GB bomb is a 3 MB file and making it costs
    ~1 MiB of memory. Concatenated members are one valid gzip stream (RFC 1952).
    """
    piece = 1 << 20
    member = gzip.compress(fill * (piece // len(fill)), 9)
    path = Path(path)
    with open(path, "wb") as f:
        f.write(gzip.compress(head))
        for _ in range(-(-expanded // piece)):
            f.write(member)
    return path


# --- a full disk ---------------------------------------------------------------------------------


class _FullFile:
    """A file opened for writing on a disk that holds `room` more bytes: writes past it store
    what fits, then raise OSError(ENOSPC), as a full filesystem does."""

    def __init__(self, f, room: int):
        self._f, self._room = f, room

    def write(self, data):
        size = len(data) if isinstance(data, str) else memoryview(data).nbytes
        if size > self._room:
            if self._room:
                self._f.write(
                    data[: self._room] if isinstance(data, str) else bytes(data)[: self._room]
                )
            self._room = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._room -= size
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()

    def __iter__(self):
        return iter(self._f)


@pytest.fixture
def disk_full():
    """disk_full(directory, room=4096): a context manager during which every file opened for
    writing under `directory` (by `open` or `os.fdopen`: uploads spooled, the atomic writer's
    temporary files) takes `room` bytes and then fails with OSError(ENOSPC). Files elsewhere, and
    reads, are untouched."""
    import builtins
    import contextlib

    @contextlib.contextmanager
    def full(directory, room: int = 4096):
        directory = Path(directory).resolve()
        real_open, real_fdopen = builtins.open, os.fdopen

        def under(path) -> bool:
            try:
                return Path(path).resolve().is_relative_to(directory)
            except (TypeError, ValueError, OSError):
                return False

        def fd_under(fd) -> bool:
            with contextlib.suppress(OSError):  # Linux: the descriptor's path
                return under(os.readlink(f"/proc/self/fd/{fd}"))
            st = os.fstat(fd)  # elsewhere: a file of that inode under `directory`
            return any(
                p.stat().st_ino == st.st_ino and p.stat().st_dev == st.st_dev
                for p in directory.rglob("*")
                if p.is_file()
            )

        def writing(mode) -> bool:
            return any(c in str(mode) for c in "wax+")

        def fake_open(file, mode="r", *args, **kwargs):
            f = real_open(file, mode, *args, **kwargs)
            if writing(mode) and not isinstance(file, int) and under(file):
                return _FullFile(f, room)
            return f

        def fake_fdopen(fd, mode="r", *args, **kwargs):
            f = real_fdopen(fd, mode, *args, **kwargs)
            if writing(mode) and fd_under(fd):
                return _FullFile(f, room)
            return f

        builtins.open, os.fdopen = fake_open, fake_fdopen
        try:
            yield directory
        finally:
            builtins.open, os.fdopen = real_open, real_fdopen

    return full


# --- parallel runs --------------------------------------------------------------------------------

#: Cheap shared fixtures a slow case may use and still run as a unit of its own.
_CHEAP_SHARED_FIXTURES = frozenset({"shared_data", "data_path", "closed_mesh", "open_mesh"})


def _shares_costly_fixtures(item) -> bool:
    defs = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", None)
    if defs is None:
        return True
    return any(
        fixtures[-1].scope != "function" and name not in _CHEAP_SHARED_FIXTURES
        for name, fixtures in defs.items()
    )


def _uses_session_server(item) -> bool:
    """Whether the test uses a session fixture of service_tests/conftest.py: the session server,
    its dataset or its model (those tests run on one worker)."""
    defs = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
    return any(
        fixtures[-1].scope == "session" and fixtures[-1].baseid.endswith("service_tests")
        for fixtures in defs.values()
    )


def _work_unit(item, session_files: set[Path]) -> tuple[str, bool]:
    """(xdist group, whether it is a slow case of its own); `session_files`: the service test
    files with a test on the session server."""
    path = Path(str(item.fspath))
    package = path.parent.name
    if package == "client_tests":
        return package, False
    if package == "service_tests":
        return ("service_session" if path in session_files else path.stem), False
    if item.get_closest_marker("slow") is not None and not _shares_costly_fixtures(item):
        return item.nodeid, True
    return path.stem, False


def _rank(group: str, alone: bool, early: bool = False) -> int:
    """Where a work unit goes in the queue: the cases marked `early` (they measure the machine,
    so they run before the suite fills its memory), the session-server service tests (the
    longest unit), the slow cases of their own, the client tests (their server then finds the
    tube model's kernels compiled by the session server), then files in their order."""
    if early:
        return -1
    if group == "service_session":
        return 0
    if alone:
        return 1
    return 2 if group == "client_tests" else 3


def pytest_collection_modifyitems(config, items):
    """Work units of pytest-xdist's `--dist loadgroup` (scripts/test.sh): a test file is one unit,
    so its module fixtures (and the JAX kernels they compile) are built once; the client tests
    and the service tests on the session server are one unit each; a slow case that shares no
    costly fixture is a unit of its own. In an xdist worker the units are ordered by `_rank`
    (with `--no-loadscope-reorder` the controller hands them out in that order), so that the
    long ones start first and the two workers finish together; without xdist the marks are
    inert and the order is kept."""
    session_files = {Path(str(it.fspath)) for it in items if _uses_session_server(it)}
    rank = {}
    for item in items:
        group, alone = _work_unit(item, session_files)
        item.add_marker(pytest.mark.xdist_group(group))
        rank[id(item)] = _rank(group, alone, item.get_closest_marker("early") is not None)
    if hasattr(config, "workerinput"):
        items.sort(key=lambda it: rank[id(it)])  # stable: file order within a rank
