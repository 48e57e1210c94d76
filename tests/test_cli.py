"""The `shellpga` command line, run as a user runs it (a subprocess of the installed script)."""

from __future__ import annotations

import gzip
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import require_data, tube_family
from shellpga.core import load_mesh, save_mesh
from shellpga.core.demo_shapes import tube_faces, tube_vertices


def run_cli(*args, check=True):
    proc = subprocess.run(
        [sys.executable, "-m", "shellpga.cli.main", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}: {proc.stderr}")
    return proc


@pytest.fixture(scope="module")
def tube_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("tubes")
    # TUBE_SIZE: the subprocesses find the other tests' kernels in the compilation cache.
    energy, shapes = tube_family((0.0, 0.0), (0.8, 0.3))
    a, b = d / "a.ply", d / "b.obj.gz"
    save_mesh(a, shapes[0], energy.topology.faces)
    save_mesh(b, shapes[1], energy.topology.faces)
    return a, b


def test_energy_json_matches_the_cactus_test_vector(tmp_path):
    root = require_data("goast/cactus")
    gz = tmp_path / "cactus1.ply.gz"
    gz.write_bytes(gzip.compress((root / "cactus1.ply").read_bytes()))
    out = json.loads(run_cli("energy", root / "cactus0.ply", gz, "--json").stdout)
    assert out["energy"] == pytest.approx(3.3472197219e-2, rel=1e-9)
    assert out["membrane"] + out["bending"] == pytest.approx(out["energy"], rel=1e-14)
    assert out["bending"] == pytest.approx(6.626820e-4, rel=1e-6)


def test_energy_parameters_change_the_parts(tube_files):
    a, b = tube_files
    base = json.loads(run_cli("energy", a, b, "--json").stdout)
    heavy = json.loads(run_cli("energy", a, b, "--json", "--eta", "2e-3").stdout)
    assert heavy["bending"] == pytest.approx(2 * base["bending"], rel=1e-12)
    assert heavy["membrane"] == pytest.approx(base["membrane"], rel=1e-14)


def test_geodesic_json_and_written_nodes(tube_files, tmp_path):
    a, b = tube_files
    out = json.loads(run_cli("geodesic", a, b, "--K", 3, "-o", tmp_path, "--json").stdout)
    for key in ("path_energy", "iterations", "residual", "seconds"):
        assert key in out
    assert out["residual"] < 1e-8
    written = sorted(tmp_path.glob("node_*.ply"))
    assert len(written) == 2
    assert load_mesh(written[0]).vertices.shape == load_mesh(a).vertices.shape


def test_interpolate_extrapolates(tube_files, tmp_path):
    a, b = tube_files
    target = tmp_path / "beyond.off"
    out = json.loads(
        run_cli("interpolate", a, b, "--t", 1.5, "--K", 2, "-o", target, "--json").stdout
    )
    beyond = load_mesh(target).vertices
    assert np.all(np.isfinite(beyond))
    assert out["energy_from_start"] > 0


def test_bad_input_exits_2_with_a_message(tube_files, tmp_path):
    a, _ = tube_files
    other = tmp_path / "small.ply"
    save_mesh(other, tube_vertices(8, 12), tube_faces(8, 12))
    proc = run_cli("energy", a, other, check=False)
    assert proc.returncode == 2
    assert "vertices" in proc.stderr
    bad = tmp_path / "mesh.xyz"
    shutil.copy(a, bad)
    proc = run_cli("energy", a, bad, check=False)
    assert proc.returncode == 2 and "unknown mesh format" in proc.stderr
    proc = run_cli("energy", a, a, "--mu", "-1", check=False)
    assert proc.returncode == 2 and "mu" in proc.stderr
    proc = run_cli("geodesic", a, a, "--K", "0", check=False)
    assert proc.returncode == 2 and "K must be" in proc.stderr


def test_demo_runs(tmp_path):
    out = json.loads(run_cli("demo", "--n", 3, "--K", 2, "-o", tmp_path, "--json").stdout)
    assert out["path_energy"] <= out["linear_blend_path_energy"]
    assert out["residual"] < 1e-8
    assert (tmp_path / "extrapolated_1.25.ply").exists()
