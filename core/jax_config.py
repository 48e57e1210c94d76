"""JAX settings shellpga needs: 64-bit floats, and a persistent compilation cache.

The Newton solves need float64 (`jax_enable_x64`). Compiled kernels are cached on disk (directory
from SHELLPGA_JAX_CACHE, default ~/.cache/shellpga/jax; "off" disables it) so a second process on the
same topology size skips XLA compilation. A cache directory the user configured is left alone.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Point JAX's persistent compilation cache at shellpga's directory; returns it (or None).

    An explicit `path` wins over a directory already configured: a Dask worker is handed its
    client's directory this way, so every process on a machine shares one cache.
    """
    if path is None and jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    if path is None:
        path = os.environ.get(
            "SHELLPGA_JAX_CACHE", str(Path.home() / ".cache" / "shellpga" / "jax")
        )
    if path.lower() == "off":
        return None
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


enable_compilation_cache()
