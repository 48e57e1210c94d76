"""The kernels' executable store: a later process loads what an earlier one compiled, with the
same results to the bit; an entry that does not load is compiled again and replaced; with the
compilation cache off every process compiles."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[2] / "src"

#: energies and gradients of a small strip (the light kernels: quick to compile), in a process
#: of its own whose compilation cache is argv[1] ("off" or a folder)
CHILD = r"""
import hashlib, json, sys
import numpy as np
from shellpga.core import ShellEnergy, Topology, enable_compilation_cache
from shellpga.core.energy.element_kernels import KERNELS

enable_compilation_cache(sys.argv[1])
n = 12
i, j = np.meshgrid(np.arange(n - 1), np.arange(3), indexing="ij")
v = (i * 4 + j).ravel()
faces = np.concatenate([np.stack([v, v + 4, v + 5], 1), np.stack([v, v + 5, v + 1], 1)])
x, y = np.meshgrid(np.linspace(0, 3, n), np.linspace(0, 1, 4), indexing="ij")
s = np.stack([x.ravel(), y.ravel(), np.zeros(4 * n)], 1)
t = s + 0.05 * np.sin(np.arange(s.size)).reshape(s.shape)
W = ShellEnergy(Topology.from_faces(faces, 4 * n))
values = [np.float64(W.energy(s, t)), W.grad1(s, t), W.grad2(s, t)]
kernels = [k for kinds in KERNELS.values() for k in kinds.values()]
print(json.dumps({
    "digest": hashlib.sha256(b"".join(np.asarray(a).tobytes() for a in values)).hexdigest(),
    "compiled": sum(k.compiled for k in kernels),
    "loaded": sum(k.loaded for k in kernels),
}))
"""


def run_child(cache: str) -> dict:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(SRC)}
    out = subprocess.run(
        [sys.executable, "-c", CHILD, cache], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A compilation cache folder filled by a first process: (folder, its report)."""
    folder = tmp_path_factory.mktemp("jax-cache")
    return folder, run_child(str(folder))


def test_a_later_process_loads_every_executable_with_the_same_results(store):
    folder, first = store
    assert first["compiled"] > 0 and first["loaded"] == 0
    entries = sorted((folder / "shellpga-executables").glob("*.xla"))
    assert len(entries) == first["compiled"]
    stamps = [p.stat().st_mtime_ns for p in entries]
    second = run_child(str(folder))
    assert second == {**first, "compiled": 0, "loaded": first["compiled"]}
    assert [p.stat().st_mtime_ns for p in entries] == stamps  # nothing rewritten


def test_an_entry_that_does_not_load_is_compiled_again_and_replaced(store):
    folder, first = store
    entry = sorted((folder / "shellpga-executables").glob("*.xla"))[0]
    entry.write_bytes(entry.read_bytes()[:100])  # truncated, as by a crash of another writer
    again = run_child(str(folder))
    assert again["digest"] == first["digest"]
    assert again["compiled"] == 1 and again["loaded"] == first["compiled"] - 1
    assert entry.stat().st_size > 100
    assert not list(entry.parent.glob(".tmp-*"))


def test_an_entry_that_loads_but_does_not_run_is_compiled_again(store):
    """Another kernel's executable under a face energy's name (two arguments where four are
    passed): it deserializes, fails when run, and is compiled again with the same results."""
    folder, first = store
    entries = folder / "shellpga-executables"
    target = sorted(entries.glob("face_energy-*.xla"))[0]
    target.write_bytes(sorted(entries.glob("hinge_energy-*.xla"))[0].read_bytes())
    again = run_child(str(folder))
    assert again["digest"] == first["digest"]
    assert again["compiled"] == 1


def test_another_versions_old_files_are_removed_when_this_one_writes(tmp_path):
    """Files of the same kernel from another environment (another version) go once they are
    two weeks old; recent ones stay (a version still in use beside this one)."""
    entries = tmp_path / "shellpga-executables"
    entries.mkdir()
    old = entries / f"face_energy-{'0' * 16}-{'a' * 24}.xla"
    recent = entries / f"face_energy-{'1' * 16}-{'b' * 24}.xla"
    for path in (old, recent):
        path.write_bytes(b"an executable of another version")
    month = time.time() - 30 * 24 * 3600
    os.utime(old, (month, month))
    report = run_child(str(tmp_path))
    assert report["compiled"] > 0
    assert not old.exists() and recent.exists()
    assert len(list(entries.glob("face_energy-*.xla"))) > 1  # this version's, and the recent one


def test_with_the_cache_off_every_process_compiles(store):
    _, first = store
    off = run_child("off")
    assert off == {**first, "loaded": 0}
