"""Element kernels whose compiled executables are kept: in the process, and on disk in the folder
`jax_config.enable_compilation_cache` sets.

JAX's persistent cache skips XLA's compilation in a second process, but every process still
traces and lowers each kernel to find its cache entry, a good part of a fresh process's
start-up. `StoredKernel` keeps the executable itself (`jax.experimental.serialize_executable`),
one file per kernel and argument signature, so a fresh process loads it without tracing.

A file's name is a digest of everything the executable depends on: the kernel's name, its
arguments' shapes and dtypes, the versions of jax and jaxlib, the backend, its device kind and
the host CPU's features, float64 being on, and the source of the kernel modules. A changed
kernel or a new JAX gets new files, never an old executable; writing a kernel's file removes
that kernel's files of other environments not written for two weeks (`_remove_stale`).

Files are written whole (a temporary file renamed), and only after their serialized copy has
run and given the compiled executable's outputs to the bit: an executable JAX's persistent
cache returned serialized without some of its fused functions and failed when run ("Function
... not found"), so JAX's cache is not used and no file is trusted untried. A file that does not
load or run is compiled again and replaced. The folder is as trusted as JAX's own cache: both
hold machine code the process runs.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import pickle
import platform
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jaxlib
import numpy as np
from jax.experimental import serialize_executable

from .. import jax_config

log = logging.getLogger(__name__)

#: the folder inside the compilation cache's that holds the executables
STORE_FOLDER = "shellpga-executables"
#: the modules whose source defines what a kernel computes (their bytes are in every key)
KERNEL_SOURCES = ("_kernels.py", "element_kernels.py", "kernel_store.py")


def store_dir() -> Path | None:
    """Where executables are kept: inside the folder `enable_compilation_cache` set, or None
    while that is off (then every process compiles)."""
    cache = jax_config.compilation_cache_dir()
    return Path(cache) / STORE_FOLDER if cache else None


@functools.cache
def _environment_digest() -> str:
    """A digest of what every executable of this process depends on besides its kernel."""
    h = hashlib.sha256()
    device = jax.devices()[0]
    for part in (
        jax.__version__,
        jaxlib.__version__,
        str(jax.config.jax_enable_x64),
        device.platform,
        device.device_kind,
        getattr(device.client, "platform_version", ""),
        platform.machine(),
        _cpu_features(),
    ):
        h.update(part.encode() + b"\0")
    here = Path(__file__).resolve().parent
    for name in KERNEL_SOURCES:
        h.update((here / name).read_bytes())
    return h.hexdigest()


def _cpu_features() -> str:
    """The host CPU's feature flags (XLA's CPU code is compiled for them), where Linux says."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _signature(args: tuple) -> tuple:
    """What an executable is specialised to: each argument's shape and dtype (Python scalars
    stay weakly typed, as JAX traces them)."""
    return tuple(
        ("scalar", type(a).__name__) if isinstance(a, float | int) else (a.shape, a.dtype.str)
        for a in args
    )


class StoredKernel:
    """A kernel `fun(*arrays, *scalars)` run through executables compiled once per argument
    signature and kept (`store_dir`). Calling it is calling `jax.jit(fun)`."""

    def __init__(self, fun: Callable, name: str):
        self._jit = jax.jit(fun)
        self.name = name
        self._executables: dict[tuple, Callable] = {}
        self._lock = threading.Lock()
        #: executables this process compiled, and those it loaded from the store
        self.compiled = self.loaded = 0

    def __repr__(self) -> str:
        return f"StoredKernel({self.name!r}, executables={len(self._executables)})"

    def __call__(self, *args):
        args = tuple(a if isinstance(a, float | int) else np.asarray(a) for a in args)
        signature = _signature(args)
        executable = self._executables.get(signature)
        if executable is None:
            with self._lock:
                executable = self._executables.get(signature)
                if executable is None:
                    executable, out = self._load_or_compile(signature, args)
                    self._executables[signature] = executable
                    return out
        return executable(*args)

    @property
    def executables(self) -> int:
        """Executables this process holds (compiled or loaded), one per argument signature."""
        return len(self._executables)

    def clear(self) -> None:
        """Forget the executables held in this process (the files stay)."""
        with self._lock:
            self._executables.clear()

    def _path(self, folder: Path, signature: tuple) -> Path:
        """`<kernel>-<environment>-<signature>.xla`: the environment part (`_environment_digest`)
        tells this version's files from other versions' (`_remove_stale`)."""
        key = hashlib.sha256(
            f"{_environment_digest()}|{self.name}|{signature!r}".encode()
        ).hexdigest()
        return folder / f"{self.name}-{_environment_digest()[:16]}-{key[:24]}.xla"

    def _load_or_compile(self, signature: tuple, args: tuple) -> tuple[Callable, object]:
        """(executable, its outputs on args): loaded from the store where its file loads and
        runs, else compiled, and then kept where its serialized copy gives the same outputs to
        the bit (some serialized executables lack a function and fail when run, so none is
        trusted untried)."""
        folder = store_dir()
        path = None if folder is None else self._path(folder, signature)
        if path is not None and path.is_file():
            try:
                executable = _deserialize(_read(path))
                out = jax.block_until_ready(executable(*args))
                self.loaded += 1
                return executable, out
            except Exception as exc:  # any entry that does not load or run is compiled again
                log.warning("kernel executable %s does not run (%s): compiling it again", path, exc)
        compiled = self._jit.lower(*args).compile()
        self.compiled += 1
        out = compiled(*args)
        if path is not None:
            entry = serialize_executable.serialize(compiled)
            try:
                same = _same(jax.block_until_ready(_deserialize(entry)(*args)), out)
            except Exception:
                same = False
            if same:
                _write(path, entry)
                _remove_stale(path)
            else:
                log.info("kernel executable %s not kept: its serialized copy does not run", path)
        return compiled, out


def _deserialize(entry: tuple) -> Callable:
    payload, in_tree, out_tree = entry
    return serialize_executable.deserialize_and_load(payload, in_tree, out_tree)


def _same(a, b) -> bool:
    """Whether two kernels' outputs (arrays or tuples of them) are equal to the bit."""
    leaves_a, leaves_b = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(leaves_a) == len(leaves_b) and all(
        np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
        for x, y in zip(leaves_a, leaves_b, strict=True)
    )


#: a file of another environment (another shellpga, jax or CPU) unchanged this long is removed
STALE_SECONDS = 14 * 24 * 3600


def _remove_stale(written: Path) -> None:
    """Remove the files of the kernel just written that belong to another environment and have
    not been written for `STALE_SECONDS` (an old version's executables, which no process of this
    version can use), so that upgrades do not fill the folder. A version still in use rewrites
    what it misses."""
    kernel, environment = written.name.split("-")[:2]
    now = time.time()
    for other in written.parent.glob(f"{kernel}-*-*.xla"):
        try:
            if (
                other.name.split("-")[1] != environment
                and now - other.stat().st_mtime > STALE_SECONDS
            ):
                other.unlink()
        except OSError:
            pass  # removed meanwhile by another process, or not ours to remove


def _read(path: Path) -> tuple:
    with open(path, "rb") as f:
        return pickle.load(f)


def _write(path: Path, entry: tuple) -> None:
    """Write the entry whole or not at all: a temporary file in the folder, renamed."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".xla")
        try:
            with os.fdopen(fd, "wb") as f:
                pickle.dump(entry, f, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError as exc:  # a full or read-only disk costs the next process a compilation
        log.warning("kernel executable %s not kept: %s", path, exc)
