"""`shellpga project | fit | reconstruct` on conftest's tube model, run in-process through
`main(argv)` (the model build and the compiled kernels are shared with the other tests)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from conftest import HELD_OUT_TUBE, tube_family
from shellpga.cli.main import EXIT_INPUT, main
from shellpga.core import (
    MarkerLayout,
    align_rigidly,
    load_mesh,
    load_sequence,
    random_rigid_motion,
    save_mesh,
    save_model,
    save_sequence,
    tube_faces,
    tube_vertices,
)

#: Markers at 20 vertices of the input mesh (192 vertices), fixed.
MARKER_IDS = np.random.default_rng(0).choice(192, 20, replace=False)


def run(capsys, *args):
    """(exit code, stdout, stderr) of `shellpga args...`."""
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def run_json(capsys, *args) -> dict:
    code, out, err = run(capsys, *args, "--json")
    assert code == 0, err
    return json.loads(out)


def fails(capsys, *args) -> str:
    """stderr of a run that must exit with EXIT_INPUT and a `shellpga: error:` message."""
    code, out, err = run(capsys, *args)
    assert code == EXIT_INPUT, (code, err)
    assert out == "" and "shellpga: error: " in err, err
    return err[err.index("shellpga: error: ") :]


def rms(a, b) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


@pytest.fixture(scope="module")
def files(tube_model, tmp_path_factory):
    """The model file, the held-out tube as a mesh, a 3-frame marker recording (the held-out
    tube and two neighbours, each moved rigidly) as .npy, and its layout."""
    d = tmp_path_factory.mktemp("use")
    model = d / "tubes.spga"
    save_model(tube_model, model)
    energy, shapes = tube_family(HELD_OUT_TUBE, (0.9, 0.0), (0.7, 0.2))
    faces = energy.topology.faces
    mesh = d / "held_out.ply"
    save_mesh(mesh, shapes[0], faces)
    rng = np.random.default_rng(3)
    moved = []
    for x in shapes:
        R, b = random_rigid_motion(rng, scale=0.5)
        moved.append(x @ R.T + b)
    layout = MarkerLayout.from_vertex_ids(MARKER_IDS)
    (d / "layout.json").write_text(json.dumps(layout.to_json()))
    markers = layout.positions(np.stack(moved))
    np.save(d / "markers.npy", markers)
    return {
        "dir": d,
        "model": model,
        "mesh": mesh,
        "shape": shapes[0],
        "layout": d / "layout.json",
        "npy": d / "markers.npy",
        "markers": markers,
    }


@pytest.fixture(scope="module")
def fitted(files, tmp_path_factory):
    """`shellpga fit` of the .npy recording: (its JSON, the sequence file)."""
    out = tmp_path_factory.mktemp("fit") / "seq.npz"
    code = main(
        [
            *map(str, ("fit", files["model"], files["npy"], "--markers", files["layout"])),
            *("-o", str(out), "--json"),
        ]
    )
    assert code == 0
    return out


def test_project_json_and_the_aligned_mesh(files, tube_model, tmp_path, capsys):
    target = tmp_path / "p.ply"
    out = run_json(capsys, "project", files["model"], files["mesh"], "-o", target)
    for key in (
        "alpha",
        "rho",
        "residual",
        "mean_residual",
        "seconds",
        "iterations",
        "fell_back_to_mean",
        "message",
        "written",
    ):
        assert key in out, key
    assert len(out["alpha"]) == 2 * tube_model.J and 0 < out["rho"] <= 1
    assert 0 <= out["residual"] <= out["mean_residual"]
    assert out["seconds"] > 0 and out["written"] == str(target)
    written = load_mesh(target)
    assert written.vertices.shape == files["shape"].shape
    np.testing.assert_array_equal(written.faces, tube_model.faces)
    # placed onto the input: closer to it than the (rigidly aligned) mean
    mean = align_rigidly(tube_model.mean, files["shape"], tube_model.faces)
    assert rms(written.vertices, files["shape"]) < 0.5 * rms(mean, files["shape"])


def test_project_in_the_vertex_metric(files, tube_model, capsys):
    energy = run_json(capsys, "project", files["model"], files["mesh"])
    out = run_json(capsys, "project", files["model"], files["mesh"], "--metric", "vertex")
    assert energy["metric"] == "energy" and "vertex_distance" not in energy
    assert out["metric"] == "vertex" and len(out["alpha"]) == 2 * tube_model.J
    assert 0 <= out["vertex_distance"] < out["mean_vertex_distance"]


def test_project_fine_level_and_human_output(files, tube_model, tmp_path, capsys):
    target = tmp_path / "fine.obj"
    code, out, err = run(
        capsys, "project", files["model"], files["mesh"], "-o", target, "--level", "fine"
    )
    assert code == 0, err
    assert "residual" in out and "mean_residual" in out and "fine" in out
    fine = load_mesh(target).vertices
    mean = align_rigidly(tube_model.mean, files["shape"], tube_model.faces)
    assert rms(fine, files["shape"]) < 0.5 * rms(mean, files["shape"])


def test_fit_npy_writes_the_sequence(files, fitted, tube_model):
    seq = load_sequence(fitted)
    assert seq.frames == 3 and seq.alpha.shape == (3, 2 * tube_model.J)
    assert seq.layout == MarkerLayout.from_vertex_ids(MARKER_IDS)
    # the error of the mean at the markers (rigidly placed on them), frame by frame
    layout = seq.layout
    mean_points = layout.positions(tube_model.mean)
    mean_error = np.array([rms(align_rigidly(mean_points, x), x) for x in files["markers"]])
    assert seq.marker_rms.mean() < 0.25 * mean_error.mean()  # about 0.1 here
    assert np.all(seq.marker_rms < 0.5 * mean_error)


def test_fit_json_statistics(files, tmp_path, capsys):
    """Two frames (the recording's first two) through --json; every statistic present."""
    two = tmp_path / "two_mm.npy"
    np.save(two, 1000 * files["markers"][:2])  # recorded in mm; the model is in m
    out = run_json(
        capsys,
        *("fit", files["model"], two, "--markers", files["layout"]),
        *("-o", tmp_path / "sub" / "two.npz", "--gamma", "0.5"),
        *("--source-units", "mm", "--units", "m"),
    )
    for key in ("frames", "seconds_per_frame", "marker_rms", "marker_rms_max", "seconds"):
        assert key in out, key
    assert out["frames"] == 2 and out["gamma"] == 0.5 and out["missing_samples"] == 0
    assert (out["frames_tracked"], out["frames_exact"]) == (0, 2)  # no --tracking: all exact
    assert (out["units"], out["source_units"]) == ("m", "mm") and "warning" not in out
    assert out["marker_rms"] <= out["marker_rms_max"] < 0.05
    seq = load_sequence(tmp_path / "sub" / "two.npz")
    assert out["marker_rms"] == pytest.approx(float(np.mean(seq.marker_rms)), rel=1e-12)
    assert out["seconds_per_frame"] == pytest.approx(float(np.mean(seq.seconds)), rel=1e-12)


def test_fit_with_tracking(files, tmp_path, capsys):
    """--tracking: a smooth recording's frames after the first on the linearisation; the
    sequence names the radius and fits its markers as well as the exact fit does."""
    bend, twist = HELD_OUT_TUBE
    shapes = tube_family(*[(bend + 0.02 * k, twist - 0.01 * k) for k in range(4)])[1]
    smooth = tmp_path / "smooth.npy"
    np.save(smooth, MarkerLayout.from_vertex_ids(MARKER_IDS).positions(shapes))
    common = ("fit", files["model"], smooth, "--markers", files["layout"])
    exact = run_json(capsys, *common, "-o", tmp_path / "exact.npz")
    tracked = run_json(capsys, *common, "-o", tmp_path / "tracked.npz", "--tracking", "0.01")
    assert exact["tracking_radius"] is None and tracked["tracking_radius"] == 0.01
    seq = load_sequence(tmp_path / "tracked.npz")
    assert seq.options["tracking_radius"] == 0.01 and seq.frames == 4
    assert tracked["marker_rms"] == pytest.approx(exact["marker_rms"], rel=0.02)
    # the summaries say how the frames were solved: the first is always fitted exactly
    assert (exact["frames_tracked"], exact["frames_exact"]) == (0, 4)
    assert tracked["frames_tracked"] >= 1 and tracked["frames_exact"] >= 1
    assert tracked["frames_tracked"] + tracked["frames_exact"] == 4
    code, human, _ = run(capsys, *common, "-o", tmp_path / "human.npz", "--tracking", "0.01")
    assert code == 0
    counts = {k: int(v) for k, v in re.findall(r"(frames_tracked|frames_exact): (\d+)", human)}
    assert counts == {k: tracked[k] for k in ("frames_tracked", "frames_exact")}, human


def test_fit_csv_with_labels_and_a_gap(files, tmp_path, capsys):
    """A two-frame .csv with a header row, the layout naming (and reordering) its columns, and an
    empty cell: a gap, left out of its frame."""
    L = MARKER_IDS.size
    labels = [f"M{l}" for l in range(L)]
    rows = [",".join(["frame"] + [f"{n}_{a}" for n in labels for a in "xyz"])]
    for k, x in enumerate(files["markers"][1:]):
        cells = [f"{v:.17g}" for v in x.ravel()]
        if k == 1:
            cells[3 * 5 + 1] = ""  # marker M5: missing y -> the whole sample is a gap
        rows.append(",".join([str(k), *cells]))
    csv = tmp_path / "frames.csv"
    csv.write_text("\n".join(rows) + "\n")
    order = np.random.default_rng(5).permutation(L)
    layout = tmp_path / "named.json"
    layout.write_text(
        json.dumps({"vertex_ids": MARKER_IDS[order].tolist(), "names": [labels[i] for i in order]})
    )
    seq_path = tmp_path / "csv.npz"
    out = run_json(capsys, "fit", files["model"], csv, "--markers", layout, "-o", seq_path)
    assert out["frames"] == 2 and out["missing_samples"] == 1
    assert out["marker_rms_max"] < 0.05
    assert load_sequence(seq_path).frames == 2


def test_reconstruct_frame_sits_on_its_markers(files, fitted, tube_model, tmp_path, capsys):
    seq = load_sequence(fitted)
    target = tmp_path / "frame1.ply"
    out = run_json(capsys, "reconstruct", files["model"], fitted, "--frame", 1, "-o", target)
    assert out["frame"] == 1 and out["frames"] == 3
    assert out["marker_rms"] == pytest.approx(float(seq.marker_rms[1]), rel=1e-12)
    mesh = load_mesh(target).vertices
    assert mesh.shape == (tube_model.vertices, 3)
    error = rms(seq.layout.positions(mesh), files["markers"][1])
    assert error <= 3 * seq.marker_rms[1] + 1e-9


def test_reconstruct_from_alpha_and_rho(files, tube_model, tmp_path, capsys):
    from shellpga.core import ModelSpace

    target = tmp_path / "mean.ply"
    out = run_json(
        capsys, "reconstruct", files["model"], "--alpha", "0,0,0,0", "--rho", "1", "-o", target
    )
    assert out["alpha"] == [0.0] * 4 and out["rho"] == 1.0
    mean = ModelSpace(tube_model).prolong(tube_model.mean_coarse)
    np.testing.assert_allclose(load_mesh(target).vertices, mean, atol=1e-9)
    err = fails(capsys, "reconstruct", files["model"], "--alpha", "0.1,0.2", "-o", target)
    assert "2J = 4" in err
    err = fails(capsys, "reconstruct", files["model"], "--alpha", "0.1,x,0,0", "-o", target)
    assert "--alpha" in err and "'x'" in err
    err = fails(capsys, "reconstruct", files["model"], "--alpha", "0.5,0.6,0,0", "-o", target)
    assert "sum to at most 1" in err
    err = fails(
        capsys, "reconstruct", files["model"], "--alpha", "0,0,0,0", "--rho", "0", "-o", target
    )
    assert "rho" in err


def test_bad_input_of_project(files, tmp_path, capsys):
    model, mesh = files["model"], files["mesh"]
    err = fails(capsys, "project", tmp_path / "none.spga", mesh)
    assert "none.spga" in err and "cannot read model file" in err
    err = fails(capsys, "project", model, tmp_path / "none.ply")
    assert "none.ply" in err and "cannot read" in err
    small = tmp_path / "small.ply"
    save_mesh(small, tube_vertices(8, 12), tube_faces(8, 12))
    err = fails(capsys, "project", model, small)
    assert "small.ply" in err and "96 vertices" in err and "192" in err
    shuffled = tmp_path / "shuffled.ply"
    energy, shapes = tube_family(HELD_OUT_TUBE)
    save_mesh(shuffled, shapes[0], energy.topology.faces[:, [1, 2, 0]][::-1])
    err = fails(capsys, "project", model, shuffled)
    assert "face array differs" in err
    err = fails(capsys, "project", model, mesh, "-o", tmp_path / "p.xyz")
    assert "unknown mesh format" in err
    not_a_model = tmp_path / "mesh.spga"
    not_a_model.write_bytes(mesh.read_bytes())
    err = fails(capsys, "project", not_a_model, mesh)
    assert "mesh.spga" in err


def test_bad_input_of_fit(files, tmp_path, capsys):
    model, npy, layout = files["model"], files["npy"], files["layout"]
    out = tmp_path / "seq.npz"
    for gamma in ("0", "-1"):
        err = fails(capsys, "fit", model, npy, "--markers", layout, "-o", out, "--gamma", gamma)
        assert "gamma must be a positive number" in err
    err = fails(capsys, "fit", model, npy, "--markers", layout, "-o", out, "--tracking", "0")
    assert "tracking_radius must be a positive number" in err
    args = ("--tracking", "0.01", "--level", "full")
    err = fails(capsys, "fit", model, npy, "--markers", layout, "-o", out, *args)
    assert "coarse" in err
    err = fails(capsys, "fit", model, tmp_path / "none.npy", "--markers", layout, "-o", out)
    assert "none.npy" in err
    err = fails(capsys, "fit", model, npy, "--markers", tmp_path / "none.json", "-o", out)
    assert "none.json" in err and "marker layout" in err
    far = tmp_path / "far.json"
    far.write_text(json.dumps({"vertex_ids": [0, 1, 2, 500]}))
    err = fails(capsys, "fit", model, npy, "--markers", far, "-o", out)
    assert "out of range" in err and "500" in err
    err = fails(capsys, "fit", model, npy, "--markers", layout, "-o", tmp_path)
    assert "is a folder" in err
    short = tmp_path / "short.npy"
    np.save(short, files["markers"][:, :-1])
    err = fails(capsys, "fit", model, short, "--markers", layout, "-o", out)
    assert "19 markers per frame" in err and "20" in err
    holed = tmp_path / "holed.npy"
    x = files["markers"][:2].copy()
    x[1, 4] = np.nan
    np.save(holed, x)
    err = fails(capsys, "fit", model, holed, "--markers", layout, "-o", out, "--no-gaps")
    assert "holed.npy: frame 1, marker 4 is missing" in err and "--no-gaps" in err
    x[1, 2:] = np.nan  # 2 markers left: they cannot place the mesh
    np.save(holed, x)
    err = fails(capsys, "fit", model, holed, "--markers", layout, "-o", out)
    assert "frame 1 has 2 markers present" in err and "at least 3" in err
    line = files["markers"][:2].copy()
    line[0, 3:] = np.nan  # 3 markers left, on one line: the core's check, naming the frame
    line[0, 2] = 2 * line[0, 1] - line[0, 0]
    np.save(holed, line)
    err = fails(capsys, "fit", model, holed, "--markers", layout, "-o", out)
    assert "holed.npy: frame 0: " in err and "not on one line" in err
    # markers in mm against a model in m: a warning (before the fit), then here the same error
    np.save(holed, 1000 * line)
    code, _, err = run(capsys, "fit", model, holed, "--markers", layout, "-o", out, "-q")
    assert code == EXIT_INPUT and "warning: the markers span 1." in err and "e+03 times" in err
    assert "--units" in err
    assert not out.exists()


def test_bad_input_of_reconstruct(files, fitted, tmp_path, capsys):
    model = files["model"]
    out = tmp_path / "r.ply"
    err = fails(capsys, "reconstruct", model, fitted, "--frame", 3, "-o", out)
    assert "frame 3 is out of range" in err and "3" in err
    err = fails(capsys, "reconstruct", model, fitted, "--frame", -1, "-o", out)
    assert "out of range" in err
    err = fails(capsys, "reconstruct", model, fitted, "-o", out)
    assert "--frame" in err
    err = fails(capsys, "reconstruct", model, "-o", out)
    assert "--alpha" in err and "--frame" in err
    err = fails(capsys, "reconstruct", model, fitted, "--frame", 0, "--alpha", "0,0,0,0", "-o", out)
    assert "not both" in err
    err = fails(capsys, "reconstruct", model, tmp_path / "none.npz", "--frame", 0, "-o", out)
    assert "none.npz" in err and "cannot read sequence file" in err
    other = load_sequence(fitted)
    other.model_id = "0" * 64
    foreign = tmp_path / "foreign.npz"
    save_sequence(other, foreign)
    err = fails(capsys, "reconstruct", model, foreign, "--frame", 0, "-o", out)
    assert "fitted to model 000000000000" in err
    assert not out.exists()
