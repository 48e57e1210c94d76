"""The `shellpga` command line, run as a user runs it (a subprocess of the installed script)."""

from __future__ import annotations

import gzip
import json
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import MODEL_TUBES, require_data, tube_family
from shellpga.core import (
    ShellEnergy,
    load_mesh,
    reference_length,
    save_mesh,
    tube_faces,
    tube_vertices,
)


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
    # GOAST's values are in the meshes' own units: length scale 1
    out = json.loads(
        run_cli("energy", root / "cactus0.ply", gz, "--length-scale", "1", "--json").stdout
    )
    assert out["energy"] == pytest.approx(3.3472197219e-2, rel=1e-9)
    assert out["membrane"] + out["bending"] == pytest.approx(out["energy"], rel=1e-14)
    assert out["bending"] == pytest.approx(6.626820e-4, rel=1e-6)


def test_energy_and_geodesic_do_not_depend_on_the_meshes_units(tube_files, tmp_path):
    """The same pair in units 100 times smaller: at the default unit (auto) the same energy and
    geodesic energy, the same Newton iterations (the unit moves with the meshes); in the meshes'
    own units (--length-scale 1) the energy changes with them."""
    a, b = tube_files
    mesh_a, mesh_b = load_mesh(a), load_mesh(b)
    small = tmp_path / "a_small.ply", tmp_path / "b_small.ply"
    for mesh, path in zip((mesh_a, mesh_b), small, strict=True):
        save_mesh(path, 0.01 * mesh.vertices, mesh.faces)
    runs = [
        json.loads(run_cli("geodesic", x, y, "--K", "2", "--json").stdout)
        for x, y in ((a, b), small)
    ]
    assert runs[1]["path_energy"] == pytest.approx(runs[0]["path_energy"], rel=1e-8)
    assert runs[1]["iterations"] == runs[0]["iterations"]
    energies = [
        json.loads(run_cli("energy", x, y, "--json", *extra).stdout)["energy"]
        for x, y in ((a, b), small)
        for extra in ((), ("--length-scale", "1"))
    ]
    assert energies[2] == pytest.approx(energies[0], rel=1e-10)
    assert abs(energies[3] - energies[1]) > 0.1 * energies[1]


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
    assert out["residual"] < 1e-8 and out["converged_by"] == "tolerance"
    written = sorted(tmp_path.glob("node_*.ply"))
    assert len(written) == 2
    assert load_mesh(written[0]).vertices.shape == load_mesh(a).vertices.shape
    assert out["coarse"] is None
    # coarse to fine: the same geodesic, and the coarse solve's summary
    fine = json.loads(run_cli("geodesic", a, b, "--K", 3, "--coarse", 96, "--json").stdout)
    assert fine["path_energy"] == pytest.approx(out["path_energy"], rel=1e-8)
    assert fine["coarse"]["vertices"] <= 96 and fine["coarse"]["iterations"] > 0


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
    proc = run_cli("geodesic", a, a, "--coarse", "2", check=False)
    assert proc.returncode == 2 and "coarse_vertices" in proc.stderr


def test_demo_runs(tmp_path):
    out = json.loads(run_cli("demo", "--n", 3, "--K", 2, "-o", tmp_path, "--json").stdout)
    assert out["path_energy"] <= out["linear_blend_path_energy"]
    assert out["residual"] < 1e-8
    assert (tmp_path / "extrapolated_1.25.ply").exists()


# --- models: build, info, export, mean -------------------------------------------------------------


@pytest.fixture(scope="module")
def tube_folder(tmp_path_factory):
    """The five `MODEL_TUBES` as files in one folder (names sort naturally: tube3 < tube10); the
    tube model's sizes, so the CLI finds its kernels in the compilation cache."""
    d = tmp_path_factory.mktemp("tube_set")
    energy, shapes = tube_family(*MODEL_TUBES)
    names = ("tube1.ply", "tube2.obj", "tube3.ply", "tube10.ply", "tube11.off")
    for i, name in enumerate(names):
        save_mesh(d / name, shapes[i], energy.topology.faces)
    return d, energy, shapes


@pytest.fixture(scope="module")
def built_model(tube_folder, tmp_path_factory):
    d, _, _ = tube_folder
    path = tmp_path_factory.mktemp("model") / "tubes.spga"
    out = json.loads(
        run_cli("build", d, "--K", 2, "--J", 2, "--coarse", 120, "-o", path, "--json").stdout
    )
    return path, out


def test_build_json_summary(built_model, tube_folder):
    path, out = built_model
    for key in ("n", "vertices", "coarse_vertices", "K", "J", "eigenvalues", "seconds", "energy"):
        assert key in out, key
    assert (out["n"], out["vertices"], out["coarse_vertices"], out["K"], out["J"]) == (
        5,
        192,
        120,
        2,
        2,
    )
    assert len(out["eigenvalues"]) == 2 and out["eigenvalues"][0] >= out["eigenvalues"][1] > 0
    assert out["arm_residual"] < 1e-8 and out["seconds"] > 0
    from shellpga.core import load_model

    model = load_model(path)
    _, _, shapes = tube_folder
    # natural order of the file names (text formats round-trip to the last bit only mostly)
    np.testing.assert_allclose(model.inputs, shapes, rtol=1e-15, atol=1e-15)
    assert model.name == "tubes"


def test_info_reads_the_model(built_model):
    path, built = built_model
    out = json.loads(run_cli("info", path, "--json").stdout)
    keys = ("n", "vertices", "coarse_vertices", "K", "J", "modes_by", "eigenvalues", "seconds")
    for key in keys + ("digest",):
        assert out[key] == built[key], key
    assert out["modes_by"] == "energy"
    human = run_cli("info", path).stdout
    assert "eigenvalues" in human and "coarse_vertices" in human


def test_build_with_vertex_ordered_modes(tube_folder, tmp_path):
    from shellpga.core import load_model

    d, _, _ = tube_folder
    path = tmp_path / "vertex.spga"
    args = ("build", d, "--K", 1, "--J", 1, "--coarse", 120, "--modes-by", "vertex", "-o", path)
    out = json.loads(run_cli(*args, "--json").stdout)
    assert out["modes_by"] == "vertex" == load_model(path).stats["modes_by"]
    bad = run_cli("build", d, "--modes-by", "euclid", "-o", tmp_path / "x.spga", check=False)
    assert bad.returncode == 2 and "--modes-by" in bad.stderr


def test_export_mean_and_principal_geodesic(built_model, tmp_path):
    from shellpga.core import load_model

    path, _ = built_model
    model = load_model(path)
    run_cli("export", path, "--what", "mean", "-o", tmp_path / "mean.ply")
    np.testing.assert_array_equal(load_mesh(tmp_path / "mean.ply").vertices, model.mean)
    run_cli("export", path, "--what", "variation", 2, "--t", -1, "-o", tmp_path / "r2.ply")
    np.testing.assert_array_equal(load_mesh(tmp_path / "r2.ply").vertices, model.reflections[1])
    out = json.loads(
        run_cli(
            "export", path, "--what", "variation", 1, "--t", 1.5, "-o", tmp_path / "v.ply", "--json"
        ).stdout
    )
    assert out["j"] == 1 and out["t"] == 1.5
    beyond = load_mesh(tmp_path / "v.ply").vertices
    assert np.all(np.isfinite(beyond)) and np.abs(beyond - model.variations[0]).max() > 0
    proc = run_cli("export", path, "--what", "variation", 3, "-o", tmp_path / "x.ply", check=False)
    assert proc.returncode == 2 and "variation index" in proc.stderr
    proc = run_cli("export", path, "--what", "median", "-o", tmp_path / "x.ply", check=False)
    assert proc.returncode == 2 and "--what" in proc.stderr


def test_damaged_model_file_exits_2(built_model, tmp_path):
    path, _ = built_model
    damaged = tmp_path / "damaged.spga"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    damaged.write_bytes(bytes(data))
    proc = run_cli("info", damaged, check=False)
    assert proc.returncode == 2 and "damaged.spga" in proc.stderr
    truncated = tmp_path / "truncated.spga"
    truncated.write_bytes(path.read_bytes()[:1000])
    proc = run_cli("info", truncated, check=False)
    assert proc.returncode == 2 and "truncated" in proc.stderr


def test_mean_energy_is_the_spider_functional(tube_folder, tmp_path):
    d, energy, shapes = tube_folder
    out = json.loads(run_cli("mean", d, "--K", 1, "-o", tmp_path / "m.ply", "--json").stdout)
    mean = load_mesh(tmp_path / "m.ply").vertices
    assert (out["n"], out["vertices"], out["coarse_vertices"], out["K"]) == (5, 192, 192, 1)
    # the default unit: sqrt of the shapes' mean area
    unit = reference_length(shapes, energy.topology.faces)
    assert out["length_scale"] == pytest.approx(unit, rel=1e-14)
    # K = 1: sum_i W[s_i, mean], unit weights
    W = ShellEnergy(energy.topology, length_scale=unit)
    assert out["energy"] == pytest.approx(sum(W.energy(s, mean) for s in shapes), rel=1e-10)
    proc = run_cli("mean", d / "tube1.ply", check=False)
    assert proc.returncode == 2 and "at least 2 shapes" in proc.stderr


def test_gzip_bomb_is_exit_2_naming_the_limit(tmp_path):
    """A .gz mesh that expands past SHELLPGA_MAX_DECOMPRESSED_BYTES (the server's setting, also
    read by the CLI; default 1 GiB): MeshTooLargeError, printed, exit code 2, at once."""
    import os

    from conftest import write_gzip_bomb

    bomb = write_gzip_bomb(tmp_path / "bomb.ply.gz", 256 << 20)
    plain = tmp_path / "b.ply"
    save_mesh(plain, tube_vertices(4, 6), tube_faces(4, 6))
    env = {**os.environ, "SHELLPGA_MAX_DECOMPRESSED_BYTES": "1000000"}
    proc = subprocess.run(
        [sys.executable, "-m", "shellpga.cli.main", "energy", str(bomb), str(plain)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 2, proc.stderr
    assert "bomb.ply.gz" in proc.stderr and "more than 1000000 bytes" in proc.stderr
    assert "Traceback" not in proc.stderr


# --- help texts and missing files ------------------------------------------------------------------


def test_top_level_help_names_commands_not_modules():
    text = run_cli("--help").stdout
    for internal in ("model_commands", "use_commands", "serve_command", "shellpga.cli"):
        assert internal not in text, internal
    for command in ("build", "project", "edit", "fit", "reconstruct", "serve"):
        assert command in text, command
    assert "Exit codes" in text


def _options(command: str, text: str | None = None) -> tuple[str, set[str]]:
    """(help text, the option strings it offers) of `shellpga COMMAND --help` (run in a fresh
    process unless the text is given)."""
    text = run_cli(command, "--help").stdout if text is None else text
    return text, set(re.findall(r"(?<![\w-])(--?[a-z][\w-]*)", text.split("options:", 1)[1]))


def test_every_positional_is_documented_and_options_mean_something():
    from shellpga.cli.main import NO_SUMMARY_COMMANDS, PROGRESS_COMMANDS, build_parser

    commands = build_parser()._subparsers._group_actions[0].choices
    for command, parser in commands.items():
        for action in parser._actions:
            if not action.option_strings:
                assert action.help, f"shellpga {command}: positional {action.dest} has no help"
    for command, parser in commands.items():  # in this process: 13 fresh ones take a minute
        _, options = _options(command, parser.format_help())
        assert ("--json" in options) == (command not in NO_SUMMARY_COMMANDS), command
        assert ("--quiet" in options) == (command in PROGRESS_COMMANDS), command
    # commands without the flags still read them (as False)
    args = build_parser().parse_args(["serve"])
    assert (args.json, args.quiet) == (False, False)
    assert build_parser().parse_args(["info", "m.spga"]).quiet is False
    for command in ("info", "export"):
        text, options = _options(command)
        assert "model file (.spga)" in text, command
        assert "--quiet" not in options and "-q" not in options, command
    text, options = _options("serve")
    assert not options & {"--json", "--quiet", "-q"}
    assert "shellpga.service" not in text and "shellpga.cli" not in text
    proc = run_cli("info", "x.spga", "-q", check=False)
    assert proc.returncode == 2 and "unrecognized arguments: -q" in proc.stderr


def test_missing_files_are_named_by_the_full_path_tried(tmp_path):
    import os

    cwd = os.getcwd()
    cases = [
        ("info", "absent.spga"),
        ("export", "absent.spga", "-o", tmp_path / "x.ply"),
        ("energy", "absent.ply", "absent2.ply"),
        ("project", "absent.spga", "absent.ply"),
        ("reconstruct", "absent.spga", "--alpha", "0,0", "-o", tmp_path / "x.ply"),
    ]
    for args in cases:
        proc = run_cli(*args, check=False)
        assert proc.returncode == 2, (args, proc.stderr)
        assert os.path.join(cwd, args[1]) in proc.stderr, (args, proc.stderr)


# --- edit ------------------------------------------------------------------------------------------

#: Three vertices of the tube's first ring held, three of its last ring lifted in z: a bend (12
#: vertices around, 16 rings along; vertex id = ring * 12 + position around).
HELD, LIFTED = [0, 4, 8], [180, 184, 188]


def _handles(model, lift: float) -> dict:
    ids = HELD + LIFTED
    targets = model.mean[ids].copy()
    targets[len(HELD) :, 2] += lift
    return {"handle_ids": ids, "handle_positions": targets.tolist()}


def test_edit_meets_the_handles_and_deforms(built_model, tmp_path):
    from shellpga.core import load_model

    path, _ = built_model
    model = load_model(path)
    handles = _handles(model, 0.5)
    (tmp_path / "h.json").write_text(json.dumps(handles))
    out_mesh, projected = tmp_path / "edited.ply", tmp_path / "p.ply"
    proc = run_cli(
        "edit", path, "--handles", tmp_path / "h.json", "-o", out_mesh,
        "--projected", projected, "--json",
    )  # fmt: skip
    out = json.loads(proc.stdout)
    for key in ("alpha", "rho", "residual", "rounds", "converged", "change_from_mean_rms"):
        assert key in out, key
    assert out["handles"] == 6 and out["level"] == "full" and out["vertices"] == 192
    assert out["written"] == str(out_mesh) and out["projected_written"] == str(projected)
    edited = load_mesh(out_mesh)
    np.testing.assert_array_equal(edited.faces, model.faces)
    # the handles are met (PLY stores float32 coordinates)
    np.testing.assert_allclose(
        edited.vertices[handles["handle_ids"]], handles["handle_positions"], atol=1e-6
    )
    # a real deformation: not the mean moved rigidly, and model coordinates away from the mean
    assert len(out["alpha"]) == 2 * model.J and sum(out["alpha"]) > 0.05, out["alpha"]
    assert out["change_from_mean_rms"] > 0.02, out
    assert load_mesh(projected).vertices.shape == (192, 3)
    # the human summary, and the coarse level (these handles are vertices the decimation kept)
    args = ("edit", path, "--handles", tmp_path / "h.json", "-o", out_mesh, "--level", "coarse")
    human = run_cli(*args).stdout
    assert re.search(r"level: coarse\n", human) and re.search(r"vertices: 120\n", human), human
    assert "alpha" in human and "change_from_mean_rms" in human
    assert load_mesh(out_mesh).vertices.shape == (120, 3)


def test_edit_bad_handle_files_exit_2(built_model, tmp_path):
    import os

    from shellpga.core import load_model

    path, _ = built_model
    model = load_model(path)
    out_mesh = tmp_path / "e.ply"

    def fails(body) -> str:
        f = tmp_path / "bad.json"
        f.write_text(body if isinstance(body, str) else json.dumps(body))
        proc = run_cli("edit", path, "--handles", f, "-o", out_mesh, check=False)
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.startswith("shellpga: error: ") and str(f) in proc.stderr
        assert "Traceback" not in proc.stderr and not out_mesh.exists()
        return proc.stderr

    handles = _handles(model, 0.5)
    out_of_range = {**handles, "handle_ids": [*handles["handle_ids"][:-1], 192]}
    assert "handle id 192 (handle 5) is out of range [0, 192)" in fails(out_of_range)
    assert "one point per handle id" in fails(
        {**handles, "handle_positions": handles["handle_positions"][:-1]}
    )
    assert "not valid JSON" in fails("{handle_ids: [0]")
    assert "handle_positions" in fails({"handle_ids": [0, 1, 2]})
    assert "unknown key 'ids'" in fails({**handles, "ids": [1]})
    assert "at least 3 handles" in fails(
        {"handle_ids": [0, 4], "handle_positions": handles["handle_positions"][:2]}
    )
    proc = run_cli("edit", path, "--handles", "absent.json", "-o", out_mesh, check=False)
    assert proc.returncode == 2 and os.path.abspath("absent.json") in proc.stderr


def test_a_build_error_names_the_files_of_the_inputs_it_names(tmp_path):
    """ "input shape i" in a build's error gets the user's own file name beside it."""
    from shellpga.cli.model_commands import _with_input_names
    from shellpga.core.errors import ConvergenceError

    paths = [tmp_path / f"pose{i}.ply" for i in range(3)]
    report = object()
    exc = ConvergenceError("arm 2 (from input shape 2), midpoint 1 of 1: no convergence", report)
    named = _with_input_names(exc, paths)
    assert str(named).endswith(f"(input shape 2 is {paths[2]})") and named.report is report
    plain = ConvergenceError("the elastic average from the medoid (K = 1): no convergence")
    assert _with_input_names(plain, paths) is plain


def test_a_full_resolution_geodesic_that_fails_suggests_coarse_to_fine(monkeypatch):
    """In-process (a subprocess adds nothing here): the hint names --coarse; with --coarse the
    error names the stage instead."""
    import argparse

    from shellpga.cli import main as cli_main
    from shellpga.core.errors import ConvergenceError

    energy, shapes = tube_family((0.0, 0.0), (0.8, 0.3))
    monkeypatch.setattr(cli_main, "AUTO_COARSE_VERTICES", 100)  # the tubes have 192
    args = argparse.Namespace(
        K=2, init="rotation", tol=1e-8, max_iter=1, solver=None, quiet=True, json=True, coarse=None
    )
    with pytest.raises(ConvergenceError, match="try coarse to fine: --coarse 100"):
        cli_main._solve_geodesic(energy, shapes[0], shapes[1], args, "test")
    args.coarse = 96
    with pytest.raises(ConvergenceError, match="the coarse geodesic") as info:
        cli_main._solve_geodesic(energy, shapes[0], shapes[1], args, "test")
    assert "--coarse" not in str(info.value)
