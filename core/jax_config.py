"""JAX settings shellpga needs: 64-bit floats, and (when asked for) a folder for compiled kernels.

Importing core sets `jax_enable_x64`, the one global change it makes: every solve needs float64,
and JAX reads the flag when a kernel is first traced. Keeping compiled kernels is the caller's
choice: the CLI and the service point `enable_compilation_cache` at their folder, so a second
process loads the kernels' executables instead of tracing and compiling them
(`energy.kernel_store`); a notebook or a library user may do the same, or not.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)


def default_compilation_cache_dir() -> Path:
    """The per-user cache folder the CLI and the service use unless told otherwise."""
    return Path.home() / ".cache" / "shellpga" / "jax"


#: the folder `enable_compilation_cache` set, where the kernels keep their executables
_cache_dir: str | None = None


def compilation_cache_dir() -> str | None:
    """The folder the kernels' compiled executables are kept in (`enable_compilation_cache`),
    or None."""
    return _cache_dir


def enable_compilation_cache(path: str | os.PathLike) -> str | None:
    """Keep the element kernels' compiled executables in `path` ("off": keep none), so that a
    later process loads them instead of tracing and compiling (`energy.kernel_store`); returns
    the folder in use, or None when the cache is off or the folder cannot be made.

    JAX's own persistent compilation cache is not used: an executable it returns does not
    serialize whole (its copy lacks fused functions), and the kernel store keeps the
    executables themselves, which also spares a later process the tracing that finds JAX's
    entries. Only the element kernels run through JAX in core.
    """
    global _cache_dir
    path = str(path)
    if path.lower() == "off":
        _cache_dir = None
        return None
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    _cache_dir = path
    return path
