"""shellpga.cli."""

from __future__ import annotations

import os

#: The environment variable naming the folder of compiled kernels ("off": none), as for
#: the server.
CACHE_ENV = "SHELLPGA_JAX_CACHE"
#: The environment variable that bounds what .gz meshes may expand to (as for the server).
MESH_LIMIT_ENV = "SHELLPGA_MAX_DECOMPRESSED_BYTES"


def mesh_limit() -> int:
    """The bound on decompressed mesh data for the commands' mesh reads: SHELLPGA_MAX_DECOMPRESSED_
    BYTES when set (the server's setting of that name), else core's default (1 GiB). Past it the
    read fails with MeshTooLargeError (exit code 2)."""
    from shellpga.core import DEFAULT_MAX_DECOMPRESSED_BYTES

    value = os.environ.get(MESH_LIMIT_ENV, "").strip()
    if not value:
        return DEFAULT_MAX_DECOMPRESSED_BYTES
    try:
        return max(int(value), 0)
    except ValueError:
        from shellpga.core.errors import ParameterError

        raise ParameterError(f"{MESH_LIMIT_ENV} must be a number of bytes, got {value!r}") from None


def enable_kernel_cache() -> str | None:
    """Keep compiled kernels in SHELLPGA_JAX_CACHE, else the per-user folder,
    so that a command loads the kernels an earlier process compiled; returns the folder or None."""
    from shellpga.core import default_compilation_cache_dir, enable_compilation_cache

    return enable_compilation_cache(os.environ.get(CACHE_ENV) or default_compilation_cache_dir())
