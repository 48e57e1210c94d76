"""MarkerLayout: the JSON contract, validation errors, and the marker matrix B with X = B V."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.sparse as sp
from shellpga.core import MarkerError, MarkerLayout, ShellPGAError, match_labels


@pytest.fixture(scope="module")
def mesh(closed_mesh):
    vertices, topology = closed_mesh
    return vertices, np.asarray(topology.faces)


def random_bary(rng, n):
    b = rng.uniform(0.05, 1.0, size=(n, 3))
    return b / b.sum(axis=1, keepdims=True)


# --- the marker matrix ---------------------------------------------------------------------------


def test_matrix_is_the_barycentric_combination(mesh):
    vertices, faces = mesh
    rng = np.random.default_rng(0)
    face_ids = rng.choice(faces.shape[0], size=12, replace=False)
    bary = random_bary(rng, 12)
    layout = MarkerLayout.from_barycentric(face_ids, bary)
    B = layout.matrix(vertices.shape[0], faces)
    assert sp.issparse(B) and B.format == "csr" and B.shape == (12, vertices.shape[0])
    assert B.dtype == np.float64
    expected = np.einsum("lk,lkd->ld", bary, vertices[faces[face_ids]])
    np.testing.assert_allclose(B @ vertices, expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(layout.positions(vertices, faces), expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(B.sum(axis=1)).ravel(), 1.0, rtol=0, atol=1e-15)
    # The markers lie in their faces' planes: inside the triangle, never at a vertex.
    assert not np.any(np.isclose(expected[:, None], vertices[None]).all(axis=2))


def test_positions_of_a_batch_of_shapes(mesh):
    vertices, faces = mesh
    layout = MarkerLayout.from_barycentric([0, 5, 9], random_bary(np.random.default_rng(1), 3))
    shapes = np.stack([vertices, 2.0 * vertices + 1.0, -vertices])
    batch = layout.positions(shapes, faces)
    assert batch.shape == (3, 3, 3)
    for s, x in zip(shapes, batch, strict=True):
        np.testing.assert_allclose(x, layout.positions(s, faces), rtol=0, atol=1e-15)


def test_vertex_layout_equals_its_barycentric_twin(mesh):
    vertices, faces = mesh
    ids = [0, 7, 41, 13]
    layout = MarkerLayout.from_vertex_ids(ids, names=["a", "b", "c", "d"])
    np.testing.assert_array_equal(layout.positions(vertices), vertices[ids])
    twin = layout.to_barycentric(faces)
    assert twin.kind == "barycentric" and twin.names == layout.names
    # Each twin marker sits on a face containing its vertex, with weight 1 at that corner.
    for v, f, b in zip(ids, twin.face_ids, twin.barycentric, strict=True):
        assert faces[f][np.argmax(b)] == v and sorted(b) == [0.0, 0.0, 1.0]
    B1 = layout.matrix(vertices.shape[0], faces)
    B2 = twin.matrix(vertices.shape[0], faces)
    assert (B1 != B2).nnz == 0
    # A hand-built twin through another face of the same vertex gives the same matrix too.
    f = int(np.flatnonzero((faces == 7).any(axis=1))[-1])
    corner = int(np.flatnonzero(faces[f] == 7)[0])
    one = MarkerLayout.from_barycentric([f], [np.eye(3)[corner]])
    assert (one.matrix(42, faces) != MarkerLayout.from_vertex_ids([7]).matrix(42)).nnz == 0


# --- JSON ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "obj",
    [
        {"vertex_ids": [3, 1, 2]},
        {"vertex_ids": [0, 41], "names": ["Male:LFWT", "RFWT"]},
        {"face_ids": [4, 2], "barycentric": [[0.1, 0.2, 0.7], [1 / 3, 1 / 3, 1 / 3]]},
        {
            "face_ids": [0],
            "barycentric": [[0.30000000000000004, 0.1, 0.6]],
            "names": ["x"],
        },
    ],
)
def test_json_round_trip_is_exact(obj, tmp_path):
    layout = MarkerLayout.from_json(obj)
    assert layout.to_json() == obj
    # Through text and a file, too (the CLI's path).
    assert json.loads(json.dumps(layout.to_json())) == obj
    path = tmp_path / "layout.json"
    path.write_text(json.dumps(obj))
    again = MarkerLayout.from_json(path)
    assert again == layout and again.to_json() == obj
    assert MarkerLayout.from_json(str(path)).to_json() == obj
    assert MarkerLayout.from_json(layout) is layout
    assert layout.kind == ("vertex" if "vertex_ids" in obj else "barycentric")
    assert layout.L == len(layout) == len(obj.get("vertex_ids", obj.get("face_ids")))


def test_numpy_inputs_give_the_same_layout():
    a = MarkerLayout.from_vertex_ids(np.array([5, 2], dtype=np.int32))
    assert a == MarkerLayout.from_vertex_ids([5, 2]) and a.vertex_ids.dtype == np.int64
    assert a.to_json() == {"vertex_ids": [5, 2]} and type(a.to_json()["vertex_ids"][0]) is int
    with pytest.raises(AttributeError):
        a.names = ["x", "y"]
    with pytest.raises(ValueError):
        a.vertex_ids[0] = 1  # read-only


# --- bad input -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("obj", "message"),
    [
        ({"vertex_ids": []}, "empty"),
        ({"face_ids": [], "barycentric": []}, "empty"),
        ({"vertex_ids": [0, 1.5]}, "marker 1: vertex id 1.5 is not an integer"),
        ({"vertex_ids": [0, 2.0]}, "marker 1: vertex id 2.0 is not an integer"),
        ({"vertex_ids": [True]}, "marker 0: vertex id True is not an integer"),
        ({"vertex_ids": ["3"]}, "marker 0: vertex id '3' is not an integer"),
        ({"vertex_ids": [4, -1]}, "marker 1: vertex id -1 is negative"),
        ({"vertex_ids": 3}, "list of integers"),
        ({"vertex_ids": [1, 2, 1]}, "marker 2 duplicates marker 0"),
        ({"face_ids": [0, -2], "barycentric": [[1, 0, 0]] * 2}, "marker 1: face id -2 is negative"),
        (
            {"face_ids": [0, 1], "barycentric": [[1, 0, 0], [0.5, 0.5]]},
            "marker 1: barycentric row has 2",
        ),
        (
            {"face_ids": [0], "barycentric": [[0.2, 0.2, 0.2, 0.4]]},
            "marker 0: barycentric row has 4",
        ),
        ({"face_ids": [0, 1], "barycentric": [[1, 0, 0]]}, "barycentric has 1 rows"),
        (
            {"face_ids": [0], "barycentric": [[float("nan"), 0.5, 0.5]]},
            "marker 0: barycentric weights",
        ),
        ({"face_ids": [0], "barycentric": [[float("inf"), 0, 0]]}, "not finite"),
        ({"face_ids": [0], "barycentric": [[1.1, -0.1, 0.0]]}, "negative entry"),
        (
            {"face_ids": [0, 1], "barycentric": [[1, 0, 0], [0.5, 0.4, 0.0]]},
            "marker 1: barycentric weights",
        ),
        ({"face_ids": [0], "barycentric": [["a", 0, 1]]}, "'a' is not a number"),
        (
            {"face_ids": [3, 3], "barycentric": [[0.2, 0.3, 0.5]] * 2},
            "marker 1 duplicates marker 0",
        ),
        ({"face_ids": [0]}, "no barycentric"),
        ({"barycentric": [[1, 0, 0]]}, "neither vertex_ids nor face_ids"),
        ({"vertex_ids": [0], "face_ids": [0]}, "not both"),
        ({"vertex_ids": [0], "barycentric": [[1, 0, 0]]}, "unknown field(s) 'barycentric'"),
        ({"vertex_id": [0]}, "unknown field(s) 'vertex_id'"),
        ({"vertex_ids": [0, 1], "names": ["a"]}, "names has 1 entries for 2 markers"),
        ({"vertex_ids": [0, 1], "names": ["a", "a"]}, "marker 1: name 'a' repeats marker 0's"),
        ({"vertex_ids": [0, 1], "names": ["a", ""]}, "marker 1: name ''"),
        ({"vertex_ids": [0, 1], "names": ["a", 7]}, "marker 1: name 7"),
        ([0, 1, 2], "JSON object"),
    ],
)
def test_bad_layouts_are_rejected_by_name(obj, message):
    with pytest.raises(MarkerError) as info:
        MarkerLayout.from_json(obj)
    assert message in str(info.value)
    assert isinstance(info.value, ShellPGAError) and isinstance(info.value, ValueError)


def test_barycentric_tolerances():
    ok = MarkerLayout.from_barycentric([0], [[1.0 + 5e-10, -5e-10, 0.0]])
    assert ok.barycentric[0, 1] == -5e-10  # kept as given
    MarkerLayout.from_barycentric([0], [[0.5, 0.5 + 9e-7, 0.0]])
    with pytest.raises(MarkerError, match="negative entry"):
        MarkerLayout.from_barycentric([0], [[1.0 + 2e-9, -2e-9, 0.0]])
    with pytest.raises(MarkerError, match="sum to"):
        MarkerLayout.from_barycentric([0], [[0.5, 0.5 + 2e-6, 0.0]])


def test_validation_against_the_mesh(mesh, tmp_path):
    vertices, faces = mesh
    n, F = vertices.shape[0], faces.shape[0]
    layout = MarkerLayout.from_vertex_ids([0, n - 1])
    assert layout.validate(n, faces) is layout and layout.validate(n) is layout
    with pytest.raises(
        MarkerError, match=rf"marker 1: vertex id {n} is out of range .*{n} vertices"
    ):
        MarkerLayout.from_vertex_ids([0, n, 3]).validate(n, faces)
    bary = MarkerLayout.from_barycentric([0, F], [[1, 0, 0], [0, 1, 0]])
    with pytest.raises(MarkerError, match=rf"marker 1: face id {F} is out of range .*{F} faces"):
        bary.validate(n, faces)
    with pytest.raises(MarkerError, match="needs the mesh faces"):
        MarkerLayout.from_barycentric([0], [[1, 0, 0]]).validate(n)
    with pytest.raises(MarkerError, match=r"faces must be an \(F, 3\) array"):
        MarkerLayout.from_barycentric([0], [[1, 0, 0]]).validate(n, faces[:, :2])
    with pytest.raises(MarkerError, match="out of range"):
        layout.positions(vertices[:10])  # a mesh of another size
    # The same vertex through two faces; the same edge midpoint through the two faces beside it.
    v = 5
    f0, f1 = np.flatnonzero((faces == v).any(axis=1))[:2]
    c0, c1 = (int(np.flatnonzero(faces[f] == v)[0]) for f in (f0, f1))
    same_vertex = MarkerLayout.from_barycentric(
        [f0, 3, f1], [np.eye(3)[c0], [0.2, 0.3, 0.5], np.eye(3)[c1]]
    )
    with pytest.raises(MarkerError, match="marker 2 duplicates marker 0 .same point on the mesh"):
        same_vertex.validate(n, faces)
    with pytest.raises(MarkerError, match="duplicates"):
        same_vertex.matrix(n, faces)
    a, b = faces[0, 0], faces[0, 1]
    other = next(f for f in range(F) if f != 0 and {a, b} <= set(faces[f].tolist()))
    w = [0.5 if x in (a, b) else 0.0 for x in faces[other]]
    midpoints = MarkerLayout.from_barycentric([0, other], [[0.5, 0.5, 0.0], w])
    with pytest.raises(MarkerError, match="marker 1 duplicates marker 0"):
        midpoints.validate(n, faces)
    with pytest.raises(MarkerError, match="belongs to no face"):
        MarkerLayout.from_vertex_ids([0, 99]).to_barycentric(faces)


def test_unreadable_layout_files(tmp_path):
    with pytest.raises(MarkerError, match="cannot read marker layout"):
        MarkerLayout.from_json(tmp_path / "absent.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{'vertex_ids': [1]}")
    with pytest.raises(MarkerError, match="bad.json: marker layout is not valid JSON"):
        MarkerLayout.from_json(bad)
    bad.write_text('{"vertex_ids": [1, 1]}')
    with pytest.raises(MarkerError, match="bad.json: marker 1 duplicates marker 0"):
        MarkerLayout.from_json(bad)


# --- matching a marker file's labels -------------------------------------------------------------


def test_select_columns_by_name():
    labels = ["Male:LFWT", "Male:RFWT", "C7", "Male:LBWT", "T10", "extra"]
    layout = MarkerLayout.from_vertex_ids([4, 1, 8], names=["T10", "LFWT", "Male:LBWT"])
    cols = layout.select_columns(labels)
    assert cols.tolist() == [4, 0, 3]
    frames = np.arange(2 * 6 * 3, dtype=float).reshape(2, 6, 3)
    np.testing.assert_array_equal(frames[:, cols][:, 1], frames[:, 0])
    with pytest.raises(MarkerError, match=r"lacks 'LKNE', 'RKNE' \(its labels: 'Male:LFWT'"):
        MarkerLayout.from_vertex_ids([0, 1, 2], names=["LKNE", "C7", "RKNE"]).select_columns(labels)
    with pytest.raises(MarkerError, match="has no names"):
        MarkerLayout.from_vertex_ids([0]).select_columns(labels)
    # An exact label wins over a prefixed one; two prefixed ones are ambiguous.
    assert match_labels(["LFWT"], ["A:LFWT", "LFWT"]).tolist() == [1]
    with pytest.raises(MarkerError, match=r"several columns for 'LFWT' \('A:LFWT', 'B:LFWT'\)"):
        match_labels(["LFWT"], ["A:LFWT", "B:LFWT"])
    with pytest.raises(MarkerError, match="several columns"):
        match_labels(["C7"], ["C7", "C7"])
