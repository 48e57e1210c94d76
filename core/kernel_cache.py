"""A bound on the compiled kernels a process keeps in memory for the mesh topologies it meets.

The kernels of `shell_energy.py` are jitted once per array shape. The Hessian kernels' shapes
follow a mesh's connectivity (its blocks grouped by their number of element contributions,
`sparsity.Assembly`), so each new topology compiles its own, and JAX keeps every executable for
the life of the process: about 0.7 GB per topology for the Hessian blocks of a 1,000-vertex
cactus mesh (`benchmarks/bench_kernel_memory.py`; the summed Hessian adds 1-3 MB per number of
shapes), and a leave-one-out run over 15 such models filled 24 GB.

A registered kernel is told, before each call, the topology it runs for (`use`). When more
topologies are in use than `max_topologies()`, its compiled code is cleared, and what is used
again recompiles (from the on-disk compilation cache, `jax_config`). The limit is
SHELLPGA_KERNEL_TOPOLOGIES (default 6).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Hashable

from .errors import ParameterError

DEFAULT_MAX_TOPOLOGIES = 6

_lock = threading.Lock()
_budgets: dict[int, tuple[object, set]] = {}  # id(kernel) -> (kernel, topologies in use)
_state = {"limit": None, "clears": 0}


def register(kernel) -> None:
    """Bound a jitted function (with `clear_cache()`) to max_topologies() topologies."""
    _budgets[id(kernel)] = (kernel, set())


def max_topologies() -> int:
    """The limit: `set_max_topologies`'s, else SHELLPGA_KERNEL_TOPOLOGIES, else 6."""
    if _state["limit"] is None:
        raw = os.environ.get("SHELLPGA_KERNEL_TOPOLOGIES", str(DEFAULT_MAX_TOPOLOGIES))
        try:
            _state["limit"] = _checked(int(raw))
        except ValueError as exc:
            raise ParameterError(
                f"SHELLPGA_KERNEL_TOPOLOGIES must be a positive integer, got {raw!r}"
            ) from exc
    return _state["limit"]


def set_max_topologies(limit: int | None) -> None:
    """Set the limit (None: back to the environment's or the default)."""
    _state["limit"] = None if limit is None else _checked(limit)


def _checked(limit) -> int:
    if int(limit) != limit or limit < 1:
        raise ParameterError(f"a kernel cache limit must be a positive integer, got {limit}")
    return int(limit)


def use(kernel, key: Hashable) -> bool:
    """Note that `kernel` is about to run for the topology `key` (the shapes it compiles for);
    True when that cleared its compiled code (one topology too many)."""
    limit = max_topologies()
    with _lock:
        _, keys = _budgets[id(kernel)]
        if key in keys:
            return False
        keys.add(key)
        if len(keys) <= limit:
            return False
        # clear_cache drops every shape's code, so every key starts afresh (no recency to keep)
        kernel.clear_cache()
        keys.clear()
        keys.add(key)
        _state["clears"] += 1
        return True


def clears() -> int:
    """How often this process cleared a kernel's compiled code."""
    return _state["clears"]
