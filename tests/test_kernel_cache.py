"""The bound on the topologies whose compiled kernels stay in memory (`core/kernel_cache.py`)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from shellpga.core import ShellEnergy, Topology, kernel_cache
from shellpga.core.demo_shapes import tube_faces, tube_vertices
from shellpga.core.errors import ParameterError


@pytest.fixture
def limit():
    """Restores the process's limit and topology list after a test that changes them."""
    saved = kernel_cache.max_topologies()
    yield kernel_cache.set_max_topologies
    kernel_cache.set_max_topologies(saved)


def test_the_topology_beyond_the_limit_clears_that_kernel(limit):
    """Within the limit nothing is cleared, and a topology used again costs nothing; one more
    clears that kernel's compiled code, not another's."""
    f, g = jax.jit(lambda x: 2.0 * x), jax.jit(lambda x: 3.0 * x)
    kernel_cache.register(f)
    kernel_cache.register(g)
    limit(2)
    f(np.ones(3)), g(np.ones(3))
    before = kernel_cache.clears()
    assert not kernel_cache.use(f, "a") and not kernel_cache.use(f, "b")
    assert not kernel_cache.use(f, "a")  # used again
    assert not kernel_cache.use(g, "a")
    assert f._cache_size() == 1 and kernel_cache.clears() == before
    assert kernel_cache.use(f, "c")  # a third topology for a limit of 2: cleared
    assert f._cache_size() == 0 and g._cache_size() == 1
    assert kernel_cache.clears() == before + 1
    np.testing.assert_allclose(f(np.ones(3)), 2.0)  # recompiled on use


def test_shell_energy_hessians_are_the_same_after_a_clear(limit):
    """Two tube topologies with a limit of one: each switch clears the kernels, and the Hessians
    recompiled afterwards equal those before."""
    energies = []
    for size in ((6, 8), (7, 9)):
        shapes = np.stack([tube_vertices(*size, bend=b) for b in (0.3, -0.2)])
        energies.append(
            (ShellEnergy(Topology.from_faces(tube_faces(*size), len(shapes[0]))), shapes)
        )
    limit(1)
    first = [e.hess22(s[0], s[1]).toarray() for e, s in energies]
    before = kernel_cache.clears()
    again = [e.hess22(s[0], s[1]).toarray() for e, s in energies]
    assert kernel_cache.clears() == before + 2  # each switch
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("bad", [0, -1, 1.5])
def test_a_limit_must_be_a_positive_integer(bad, limit):
    with pytest.raises(ParameterError, match="positive integer"):
        limit(bad)


def test_the_environment_sets_the_limit(monkeypatch, limit):
    limit(None)
    monkeypatch.setenv("SHELLPGA_KERNEL_TOPOLOGIES", "3")
    assert kernel_cache.max_topologies() == 3
    limit(None)
    monkeypatch.setenv("SHELLPGA_KERNEL_TOPOLOGIES", "many")
    with pytest.raises(ParameterError, match="SHELLPGA_KERNEL_TOPOLOGIES"):
        kernel_cache.max_topologies()
    limit(None)
    monkeypatch.delenv("SHELLPGA_KERNEL_TOPOLOGIES")
    assert kernel_cache.max_topologies() == kernel_cache.DEFAULT_MAX_TOPOLOGIES
