"""`shellpga markers`: marker frames taken from meshes' vertices (no model, no solve), in every
output format, read back by what `fit` and the REST batch read."""

from __future__ import annotations

import json

import numpy as np
import pytest
from shellpga.cli.main import EXIT_INPUT, main
from shellpga.core import (
    DEMO_GRID,
    DEMO_TUBES,
    MarkerLayout,
    load_marker_frames,
    save_mesh,
    tube_faces,
    tube_vertices,
)

IDS = [0, 40, 81, 122, 163, 190]


def run(capsys, *args):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    """Three demo tubes as PLY files, their vertices (3, M, 3) and a vertex layout file."""
    d = tmp_path_factory.mktemp("markers")
    faces = tube_faces(*DEMO_GRID)
    shapes = np.stack([tube_vertices(*DEMO_GRID, bend=b, twist=t) for b, t in DEMO_TUBES[:3]])
    paths = []
    for i, v in enumerate(shapes):
        paths.append(d / f"tube{i}.ply")
        save_mesh(paths[-1], v, faces)
    layout = d / "layout.json"
    layout.write_text(json.dumps({"vertex_ids": IDS}))
    return d, paths, shapes, faces, layout


def test_one_frame_per_mesh_in_every_format(meshes, capsys):
    d, paths, shapes, faces, layout = meshes
    expected = shapes[:, IDS]
    for suffix in ("npy", "csv", "json"):
        out = d / f"m.{suffix}"
        code, stdout, err = run(capsys, "markers", *paths, "--layout", layout, "-o", out, "--json")
        assert code == 0, err
        summary = json.loads(stdout)
        assert (summary["frames"], summary["markers"], summary["meshes"]) == (3, 6, 3)
        if suffix == "json":  # the body of POST /v1/fits/{id}/frames
            got = np.asarray(json.loads(out.read_text())["frames"])
        else:  # what `shellpga fit` and the recording endpoint read
            got = load_marker_frames(out).positions
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)  # PLY coordinates
    # a folder stands for its meshes in natural order; a barycentric layout works too
    bary = d / "bary.json"
    bary.write_text(json.dumps({"face_ids": [0, 7], "barycentric": [[1, 0, 0], [0.2, 0.3, 0.5]]}))
    code, _, err = run(capsys, "markers", d, "--layout", bary, "-o", d / "b.npy")
    assert code == 0, err
    want = MarkerLayout.from_json(bary).positions(shapes, faces)
    np.testing.assert_allclose(np.load(d / "b.npy"), want, atol=1e-6)


def test_steps_and_noise(meshes, capsys):
    d, paths, shapes, _, layout = meshes
    out = d / "steps.npy"
    args = ("markers", *paths, "--layout", layout, "-o", out)
    assert run(capsys, *args, "--steps", "4")[0] == 0
    frames = np.load(out)
    assert frames.shape == (9, 6, 3)  # 4 per interval, and the last mesh
    np.testing.assert_allclose(frames[::4], shapes[:, IDS], atol=1e-6)
    np.testing.assert_allclose(frames[2], 0.5 * (frames[0] + frames[4]), atol=1e-12)
    assert run(capsys, *args, "--noise", "0.01", "--seed", "3")[0] == 0
    noisy = np.load(out)
    delta = noisy - shapes[:, IDS]
    assert 0.005 < delta.std() < 0.02
    assert run(capsys, *args, "--noise", "0.01", "--seed", "3")[0] == 0
    np.testing.assert_array_equal(np.load(out), noisy)  # seeded: the same file again


def test_bad_input(meshes, capsys, tmp_path):
    d, paths, _, _, layout = meshes
    out = tmp_path / "m.npy"
    cases = [
        ((*paths, "--layout", layout, "-o", tmp_path / "m.txt"), "unknown marker file format"),
        ((*paths, "--layout", layout, "-o", out, "--noise", "-1"), "--noise"),
        ((*paths, "--layout", layout, "-o", out, "--steps", "0"), "--steps"),
        ((*paths, "--layout", tmp_path / "none.json", "-o", out), str(tmp_path / "none.json")),
        ((tmp_path / "none.ply", "--layout", layout, "-o", out), str(tmp_path / "none.ply")),
    ]
    far = tmp_path / "far.json"
    far.write_text(json.dumps({"vertex_ids": [0, 5000]}))
    cases.append(((*paths, "--layout", far, "-o", out), "5000"))
    for args, needle in cases:
        code, stdout, err = run(capsys, "markers", *args)
        assert code == EXIT_INPUT, (args, err)
        assert stdout == "" and "shellpga: error: " in err and needle in err, (args, err)
    assert not out.exists()
