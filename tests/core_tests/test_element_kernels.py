"""Element kernels compiled once for fixed chunks (core.element_kernels) and the host-side sums
(core.sparsity.ElementScatter): the same energy, gradients and Hessians as a plain per-element
autodiff of the element energies, at element counts on and just past every chunk boundary, with
padding that contributes nothing, and no new compilation for a new mesh.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from shellpga.core.energy import element_kernels
from shellpga.core.energy.element_kernels import HEAVY_CHUNKS, KERNELS, LIGHT_CHUNKS, chunk_spans
from shellpga.core.energy.shell_energy import ShellEnergy, bending_element, membrane_element
from shellpga.core.energy.sparsity import element_block_indices
from shellpga.core.mesh.topology import Topology

MU, LAM, ETA = 1.3, 0.7, 2e-2


def strip(n_faces: int, rng) -> tuple[np.ndarray, np.ndarray, Topology]:
    """A wavy triangle strip with n_faces faces (n_faces - 1 hinges) and a deformed copy."""
    n_top = n_faces // 2 + 1
    n_bottom = n_faces - n_faces // 2 + 1
    faces = []
    for i in range(n_faces):
        j = i // 2
        if i % 2 == 0:  # bottom j, bottom j + 1, top j
            faces.append((j, j + 1, n_bottom + j))
        else:  # bottom j + 1, top j + 1, top j
            faces.append((j + 1, n_bottom + j + 1, n_bottom + j))
    faces = np.array(faces)
    n = n_bottom + n_top
    x = np.concatenate([np.arange(n_bottom), np.arange(n_top) + 0.5]) * 0.3
    y = np.concatenate([np.zeros(n_bottom), np.ones(n_top)]) * 0.3
    s = np.stack([x, y, 0.05 * np.sin(x)], axis=1) + 0.01 * rng.normal(size=(n, 3))
    t = s + 0.02 * rng.normal(size=s.shape)
    t[:, 2] += 0.1 * np.cos(2 * s[:, 0])
    return s, t, Topology.from_faces(faces, n)


def _in_batches(fn, rows, size=512):
    """fn over the rows in batches of `size` (the last one padded): one compilation a function."""
    fn = jax.jit(fn)
    out = []
    for start in range(0, rows.shape[0], size):
        batch = np.asarray(rows[start : start + size])
        n = batch.shape[0]
        padded = np.concatenate([batch, np.repeat(batch[:1], size - n, axis=0)])
        out.append(np.asarray(fn(padded))[:n])
    return np.concatenate(out)


def reference(s, t, topology):
    """Energy, gradients and Hessian blocks from jax.grad / jax.hessian of the element energies,
    summed with np.add.at: an assembly independent of the chunked one."""
    f, h = topology.faces, topology.hinges
    mem = jax.vmap(lambda a, b: membrane_element(a, b, MU, LAM))
    bend = jax.vmap(lambda a, b: ETA * bending_element(a, b))
    out = {"energy": float(jnp.sum(mem(s[f], t[f])) + jnp.sum(bend(s[h], t[h])))}
    n = topology.n_vertices
    pattern = ShellEnergy(topology).pattern
    blocks = {name: np.zeros((pattern.n_blocks, 3, 3)) for name in ("11", "12", "22")}
    grads = {"grad1": np.zeros((n, 3)), "grad2": np.zeros((n, 3))}
    for fn, e in ((mem, f), (bend, h)):
        k = e.shape[1]
        xs, xt = s[e], t[e]
        both = jnp.concatenate([xs, xt], axis=1).reshape(-1, 2 * k * 3)

        def scalar(z, fn=fn, k=k):
            z = z.reshape(2 * k, 3)
            return fn(z[None, :k], z[None, k:])[0]

        g = _in_batches(jax.vmap(jax.grad(scalar)), both).reshape(-1, 2, k, 3)
        H = _in_batches(jax.vmap(jax.hessian(scalar)), both).reshape(-1, 2, k, 3, 2, k, 3)
        np.add.at(grads["grad1"], e, g[:, 0])
        np.add.at(grads["grad2"], e, g[:, 1])
        idx = element_block_indices(pattern, e)  # (N, k, k)
        for name, (a, b) in {"11": (0, 0), "12": (0, 1), "22": (1, 1)}.items():
            np.add.at(blocks[name], idx, H[:, a, :, :, b, :, :].transpose(0, 1, 3, 2, 4))
    return out, grads, blocks


def test_chunk_spans_cover_every_element_once_with_bounded_padding():
    for sizes in (LIGHT_CHUNKS, HEAVY_CHUNKS):
        for n in (0, 1, 511, 512, 513, 2047, 2048, 2049, 4095, 4096, 4097, 10518, 15777, 40001):
            spans = chunk_spans(n, sizes)
            starts = [a for a, _, _ in spans]
            assert starts == ([0] + [b for _, b, _ in spans[:-1]] if n else [])
            assert (spans[-1][1] if spans else 0) == n
            assert all(size in sizes and 0 < b - a <= size for a, b, size in spans)
            padding = sum(size - (b - a) for a, b, size in spans)
            assert padding < sizes[-1] or 4 * padding <= n


@pytest.mark.parametrize(
    "n_faces", [LIGHT_CHUNKS[-1], LIGHT_CHUNKS[-1] + 1, HEAVY_CHUNKS[0], HEAVY_CHUNKS[0] + 1]
)
def test_chunked_kernels_equal_plain_autodiff(n_faces):
    """Element counts on a chunk boundary and one past it, for faces (n) and hinges (n - 1)."""
    rng = np.random.default_rng(n_faces)
    s, t, topology = strip(n_faces, rng)
    W = ShellEnergy(topology, mu=MU, lam=LAM, eta=ETA)
    ref, grads, blocks = reference(s, t, topology)
    assert W.energy(s, t) == pytest.approx(ref["energy"], rel=1e-13)
    for name, value in grads.items():
        np.testing.assert_allclose(
            getattr(W, name)(s, t), value, rtol=0, atol=1e-13 * abs(value).max()
        )
    got = dict(zip(("11", "12", "22"), W.hessian_blocks(s, t), strict=True))
    for name, value in blocks.items():
        np.testing.assert_allclose(got[name], value, rtol=0, atol=1e-12 * abs(value).max())


def test_padding_contributes_nothing():
    """Whatever the kernels leave in a chunk's padding slots, the sums do not see it."""
    rng = np.random.default_rng(3)
    s, t, topology = strip(HEAVY_CHUNKS[0] + 2, rng)  # 4098 faces, 4097 hinges: padded chunks
    W = ShellEnergy(topology)
    for kind in ("face", "hinge"):
        chunks = W._chunks(kind)
        x, y = np.ascontiguousarray(s.T), np.ascontiguousarray(t.T)
        out = chunks.run("hessian12", (x, y), params=W._params(kind, "hessian12"))
        clean = W._scatter[kind].block_sum(out)
        spans = chunks.spans(HEAVY_CHUNKS)
        assert any(size > b - a for a, b, size in spans)
        out = [o.copy() for o in out]  # the kernels' outputs are read-only views
        for o, (a, b, _) in zip(out, spans, strict=True):
            o[b - a :] = np.nan
        np.testing.assert_array_equal(W._scatter[kind].block_sum(out), clean)


def test_a_new_topology_compiles_nothing():
    """Kernels compiled for one mesh serve another of a different size and connectivity."""
    rng = np.random.default_rng(5)

    def executables_after_every_method(s, t, topology) -> dict:
        W = ShellEnergy(topology)
        W.energy(s, t), W.grad1(s, t), W.grad2(s, t), W.hessian_blocks(s, t)
        return {(kind, n): k.executables for kind, ks in KERNELS.items() for n, k in ks.items()}

    compiled = executables_after_every_method(*strip(600, rng))
    # other counts and connectivity, the same chunk sizes (512-element chunks)
    assert executables_after_every_method(*strip(900, rng)) == compiled


def test_no_elements_run_no_kernel():
    chunks = element_kernels.ElementChunks("face", np.zeros((0, 3), dtype=np.intp))
    assert chunks.spans(HEAVY_CHUNKS) == ()
    assert chunks.run("energy", (np.zeros((3, 1)), np.zeros((3, 1)))) == []
