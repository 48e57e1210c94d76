"""Element kernels of the shell energy, compiled once for fixed chunks of elements.

Every kernel maps the gathered corners of a chunk of C elements, S and T (3, k, C) (coordinate,
corner, element; faces k = 3, hinges k = 4), to per-element values: energies (C,), corner
gradients (3, k, C), the numbers W_,22 is linear in (q, C) and Hessian blocks (C, 9 k^2). Nothing
in them depends on the mesh, so each compiles once per chunk size, whatever the topologies a
process meets, and a later process loads the executable (`kernel_store`).

`ElementChunks` splits one topology's elements of one kind into chunks, the last one padded with
copies of a real element. Summing per-element values into vertices and Hessian blocks is the
host's work on sparse 0/1 matrices built once per topology, in which padded slots have no entry:
padding contributes exactly nothing (`sparsity.ElementScatter`).

Chunk sizes: a ladder per kernel (`ladder`, `chunk_spans`), each size used while the rest fills
more than three quarters of it and the smallest to the end, so at most the smallest size or a
quarter of the work is padding.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np

from .. import jax_config  # noqa: F401  (float64 before any kernel is traced)
from . import _kernels
from .kernel_store import StoredKernel

#: chunk sizes, largest first: the cheap kernels (energies, gradients, the terms of W_,22) are
#: bound by dispatch, so they get a longer ladder (fewer calls); the Hessian kernels are bound by
#: compute and compile time, so they get two sizes.
LIGHT_CHUNKS = (8192, 2048, 512)
HEAVY_CHUNKS = (4096, 512)


#: jitted kernels by element kind and name. Arguments (S, T, *parameters), but (T, terms22, *p)
#: for "blocks22"; parameters (mu, lam) for faces, eta for the hinges' Hessians. Their
#: executables are kept on disk where the compilation cache is on (`kernel_store`).
_FUNCTIONS = {
    "face": {
        "energy": _kernels.face_energy,
        "grad_s": partial(_kernels.face_gradient, wrt=0),
        "grad_t": partial(_kernels.face_gradient, wrt=1),
        "hessian11": partial(_kernels.face_hessian, name="11"),
        "hessian12": partial(_kernels.face_hessian, name="12"),
        "terms22": _kernels.face_terms22,
        "blocks22": lambda T, terms, mu, lam: _kernels.face_blocks22(T, terms),
    },
    "hinge": {
        "energy": _kernels.hinge_energy,
        "grad_s": partial(_kernels.hinge_gradient, wrt=0),
        "grad_t": partial(_kernels.hinge_gradient, wrt=1),
        "hessian11": partial(_kernels.hinge_hessian, name="11"),
        "hessian12": partial(_kernels.hinge_hessian, name="12"),
        "terms22": _kernels.hinge_terms22,
        "blocks22": _kernels.hinge_blocks22,
    },
}
KERNELS = {
    kind: {name: StoredKernel(fun, f"{kind}_{name}") for name, fun in funs.items()}
    for kind, funs in _FUNCTIONS.items()
}

#: kernels whose per-element outputs run along the first axis (C, ...), on HEAVY_CHUNKS; the
#: others' outputs run along the last axis, on LIGHT_CHUNKS
ROW_OUTPUTS = ("hessian11", "hessian12", "blocks22")


def ladder(name: str) -> tuple[int, ...]:
    """The chunk sizes kernel `name` runs on."""
    return HEAVY_CHUNKS if name in ROW_OUTPUTS else LIGHT_CHUNKS


def compiled_executables() -> int:
    """How many executables the element kernels hold in this process (compiled, or loaded from
    the executable store): one per kernel and chunk size used, whatever the meshes."""
    return sum(kernel.executables for kinds in KERNELS.values() for kernel in kinds.values())


def clear_executables() -> None:
    """Forget every kernel executable this process holds (the next call loads or compiles)."""
    for kinds in KERNELS.values():
        for kernel in kinds.values():
            kernel.clear()


def chunk_spans(n: int, sizes: tuple[int, ...]) -> tuple[tuple[int, int, int], ...]:
    """(start, stop, chunk size) covering range(n) with the chunk sizes `sizes` (largest
    first): each size while the rest fills more than three quarters of it, the smallest to
    the end. The padding is under the smallest size or a quarter of the work."""
    spans, start = [], 0
    for size in sizes[:-1]:
        while 4 * (n - start) > 3 * size:
            spans.append((start, min(start + size, n), size))
            start += size
    while start < n:
        spans.append((start, min(start + sizes[-1], n), sizes[-1]))
        start += sizes[-1]
    return tuple(spans)


@dataclass(frozen=True, eq=False)
class ElementChunks:
    """The elements (N, k) of one kind ("face" or "hinge") in kernel-sized chunks.

    For each ladder of chunk sizes, `spans(sizes)` and `index(sizes)`: chunk i's (start, stop,
    size) and the vertex ids (k, size) of its corners, the padding slots repeating the chunk's
    first element (real geometry: finite outputs, which nothing sums)."""

    kind: str
    elements: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "_plans", {})

    @property
    def n_elements(self) -> int:
        return self.elements.shape[0]

    def _plan(self, sizes):
        plan = self._plans.get(sizes)
        if plan is None:
            spans = chunk_spans(self.n_elements, sizes)
            index = []
            for start, stop, size in spans:
                idx = np.empty((self.elements.shape[1], size), dtype=np.intp)
                idx[:, : stop - start] = self.elements[start:stop].T
                idx[:, stop - start :] = self.elements[start][:, None]
                index.append(idx)
            plan = self._plans.setdefault(sizes, (spans, tuple(index)))
        return plan

    def spans(self, sizes) -> tuple[tuple[int, int, int], ...]:
        return self._plan(sizes)[0]

    def index(self, sizes) -> tuple[np.ndarray, ...]:
        return self._plan(sizes)[1]

    def run(self, name: str, shapes: tuple[np.ndarray, ...], per_element=(), params=()) -> list:
        """KERNELS[kind][name] on every chunk: a list of per-chunk outputs (host arrays, padded).

        shapes: (3, M) arrays (coordinates by row) gathered at the chunk's corners; per_element:
        (q, N) arrays cut into the chunk's columns (padding repeats the chunk's first column)."""
        kernel = KERNELS[self.kind][name]
        spans, index = self._plan(ladder(name))
        pending = []
        for (start, stop, size), idx in zip(spans, index, strict=True):
            args = [np.take(x, idx, axis=1) for x in shapes]
            for a in per_element:
                block = np.empty((a.shape[0], size))
                block[:, : stop - start] = a[:, start:stop]
                block[:, stop - start :] = a[:, start : start + 1]
                args.append(block)
            pending.append(kernel(*args, *params))  # dispatched asynchronously
        return [np.asarray(out) for out in pending]

    def trimmed(self, name: str, outputs: list) -> np.ndarray:
        """The per-chunk outputs (..., size) of a kernel on the light ladder without their
        padding, joined: (..., N). (The Hessian kernels' outputs go to
        `sparsity.ElementScatter.block_sum` padded: its matrix has no entry for padding.)"""
        spans = self.spans(ladder(name))
        parts = [out[..., : b - a] for out, (a, b, _) in zip(outputs, spans, strict=True)]
        return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=-1)
