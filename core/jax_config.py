"""JAX settings shellpga needs: 64-bit floats, and (when asked for) a persistent compilation cache.

Importing core sets `jax_enable_x64`, the one global change it makes: every solve needs float64,
and JAX reads the flag when a kernel is first traced. The persistent compilation cache is the
caller's choice: the CLI and the service point it at their directory with
`enable_compilation_cache`, so a second process skips XLA compilation of the same kernels; a
notebook or a library user may do the same, or not.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)


def default_compilation_cache_dir() -> Path:
    """The per-user cache folder the CLI and the service use unless told otherwise."""
    return Path.home() / ".cache" / "shellpga" / "jax"


def compilation_cache_dir() -> str | None:
    """The folder JAX's persistent compilation cache is configured to use, or None."""
    return jax.config.jax_compilation_cache_dir or None


def enable_compilation_cache(path: str | os.PathLike) -> str | None:
    """Point JAX's persistent compilation cache at `path` ("off": leave it unset); returns the
    folder in use, or None when the cache is off or the folder cannot be made.

    Entries are kept from 0.2 s of compile time up, whatever their size: the element kernels
    each take about that long.
    """
    path = str(path)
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
