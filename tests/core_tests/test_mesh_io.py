"""Reading and writing meshes (core.mesh_io); bad ones rejected with the documented error class."""

from __future__ import annotations

import gzip
import io

import numpy as np
import pytest
import trimesh
from shellpga.core import errors
from shellpga.core.io.mesh_io import (
    MESH_FORMATS,
    load_mesh,
    load_mesh_set,
    mesh_from_arrays,
    save_mesh,
)

SUFFIXES = [*MESH_FORMATS, *(f"{k}.gz" for k in MESH_FORMATS)]
INDEXED_SUFFIXES = [s for s in SUFFIXES if not s.startswith("stl")]  # STL stores no shared vertices


@pytest.fixture
def exact_mesh():
    """Icosphere with perturbed vertices on a 1/256 grid.

    Such coordinates are exact in float32 (PLY, STL) and in 8 decimals (OBJ) and 10 (OFF), so every
    format must give them back bit for bit.
    """
    ico = trimesh.creation.icosphere(subdivisions=1)
    rng = np.random.default_rng(3)
    v = np.asarray(ico.vertices) + rng.normal(scale=0.02, size=ico.vertices.shape)
    return np.round(v * 256.0) / 256.0, np.asarray(ico.faces, dtype=np.int64)


@pytest.fixture
def float64_mesh(closed_mesh):
    vertices, topology = closed_mesh
    return vertices, np.asarray(topology.faces)


# --- round trips -------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", INDEXED_SUFFIXES)
def test_round_trip_exact(tmp_path, exact_mesh, suffix):
    v, f = exact_mesh
    path = tmp_path / f"mesh.{suffix}"
    save_mesh(path, v, f)
    if suffix.endswith(".gz"):
        assert path.read_bytes()[:2] == b"\x1f\x8b", "a .gz file must be gzip-compressed"
    mesh = load_mesh(path)
    assert mesh.vertices.dtype == np.float64
    np.testing.assert_array_equal(mesh.vertices, v)  # same order, same values
    np.testing.assert_array_equal(mesh.faces, f)
    assert mesh.topology.n_vertices == v.shape[0]
    assert mesh.topology.is_closed


# Precision of what save_mesh writes: PLY float64 (exact), OBJ/OFF 17 decimals, STL float32.
FORMAT_ATOL = {"ply": 0.0, "stl": 1e-7, "obj": 1e-15, "off": 1e-15}


@pytest.mark.parametrize("suffix", INDEXED_SUFFIXES)
def test_round_trip_float64_keeps_order(tmp_path, float64_mesh, suffix):
    """Arbitrary float64 coordinates come back in the same order, to the format's precision."""
    v, f = float64_mesh
    path = tmp_path / f"mesh.{suffix}"
    save_mesh(path, v, f)
    mesh = load_mesh(path)
    np.testing.assert_array_equal(mesh.faces, f)
    np.testing.assert_allclose(mesh.vertices, v, rtol=0, atol=FORMAT_ATOL[suffix.split(".")[0]])


@pytest.mark.parametrize("suffix", ["stl", "stl.gz"])
def test_stl_round_trip_geometry(tmp_path, exact_mesh, suffix):
    """STL has no vertex list: what must survive is every face's corners, in face order."""
    v, f = exact_mesh
    path = tmp_path / f"mesh.{suffix}"
    save_mesh(path, v, f)
    mesh = load_mesh(path)
    assert mesh.faces.shape == f.shape
    np.testing.assert_array_equal(mesh.vertices[mesh.faces], v[f])


def test_stl_loads_connected(tmp_path, exact_mesh):
    v, f = exact_mesh
    save_mesh(tmp_path / "mesh.stl", v, f)
    mesh = load_mesh(tmp_path / "mesh.stl")
    assert mesh.topology.n_vertices == v.shape[0]
    assert mesh.topology.is_closed
    assert mesh.topology.hinges.shape[0] == 3 * f.shape[0] // 2  # every edge interior


@pytest.mark.parametrize("suffix", ["ply", "obj.gz", "off"])
def test_load_from_file_object(tmp_path, exact_mesh, suffix):
    v, f = exact_mesh
    path = tmp_path / f"mesh.{suffix}"
    save_mesh(path, v, f)
    mesh = load_mesh(io.BytesIO(path.read_bytes()), file_type=suffix)
    np.testing.assert_array_equal(mesh.vertices, v)
    np.testing.assert_array_equal(mesh.faces, f)


def test_file_object_needs_file_type(tmp_path, exact_mesh):
    save_mesh(tmp_path / "mesh.ply", *exact_mesh)
    with pytest.raises(errors.MeshFormatError, match="file_type"):
        load_mesh(io.BytesIO((tmp_path / "mesh.ply").read_bytes()))


def test_suffix_is_case_insensitive(tmp_path, exact_mesh):
    save_mesh(tmp_path / "mesh.OBJ.GZ", *exact_mesh)
    np.testing.assert_array_equal(load_mesh(tmp_path / "mesh.OBJ.GZ").vertices, exact_mesh[0])


# --- real data ---------------------------------------------------------------------------------


def test_real_cactus_ply(data_path):
    path = data_path("goast/cactus/cactus0.ply")
    mesh = load_mesh(path)
    assert mesh.vertices.shape == (5261, 3)
    assert mesh.faces.shape == (10518, 3)
    assert mesh.topology.is_closed
    # The file declares `property float`: the values are float32 numbers, stored as float64.
    np.testing.assert_array_equal(
        mesh.vertices.astype(np.float32).astype(np.float64), mesh.vertices
    )
    # Vertex order is the file's: compare with the ascii lines right after the header.
    lines = path.read_text().splitlines()
    start = lines.index("end_header") + 1
    first = np.loadtxt(lines[start : start + 5261], dtype=np.float32)
    np.testing.assert_array_equal(mesh.vertices, first.astype(np.float64))
    faces = np.loadtxt(lines[start + 5261 : start + 5261 + 10518], dtype=np.int64)
    assert np.all(faces[:, 0] == 3)
    np.testing.assert_array_equal(mesh.faces, faces[:, 1:])


def test_real_horse_obj_gz(data_path):
    path = data_path("sumner-horse/poses/1.obj.gz")
    mesh = load_mesh(path)
    assert mesh.vertices.shape == (8431, 3)
    assert mesh.topology.boundary_edges.shape[0] == 19  # open at one hoof
    text = gzip.decompress(path.read_bytes()).decode()
    v = np.array(
        [ln.split()[1:4] for ln in text.splitlines() if ln.startswith("v ")], dtype=np.float64
    )
    np.testing.assert_array_equal(mesh.vertices, v)  # same order, parsed at full precision


def test_real_mesh_set(data_path):
    paths = [data_path(f"goast/cactus/cactus{i}.ply") for i in (0, 1, 5)]
    shapes, topology = load_mesh_set(paths)
    assert shapes.shape == (3, 5261, 3) and shapes.dtype == np.float64
    np.testing.assert_array_equal(shapes[1], load_mesh(paths[1]).vertices)
    assert topology.n_faces == 10518
    assert not np.array_equal(shapes[0], shapes[1])


# --- mesh sets ---------------------------------------------------------------------------------


def test_mesh_set_round_trip(tmp_path, exact_mesh):
    v, f = exact_mesh
    paths = []
    for k, suffix in enumerate(("ply", "obj.gz", "off")):
        paths.append(tmp_path / f"m{k}.{suffix}")
        save_mesh(paths[-1], v + k / 64.0, f)
    shapes, topology = load_mesh_set(paths)
    assert shapes.shape == (3, *v.shape)
    for k in range(3):
        np.testing.assert_array_equal(shapes[k], v + k / 64.0)
    np.testing.assert_array_equal(topology.faces, f)


def test_mesh_set_vertex_count_mismatch(tmp_path, exact_mesh):
    v, f = exact_mesh
    big = trimesh.creation.icosphere(subdivisions=2)
    save_mesh(tmp_path / "a.ply", v, f)
    save_mesh(tmp_path / "b.ply", big.vertices, big.faces)
    with pytest.raises(errors.TopologyMismatchError, match="vertices"):
        load_mesh_set([tmp_path / "a.ply", tmp_path / "b.ply"])


def test_mesh_set_face_mismatch(tmp_path, exact_mesh):
    v, f = exact_mesh
    save_mesh(tmp_path / "a.ply", v, f)
    save_mesh(tmp_path / "b.ply", v, np.roll(f, 1, axis=0))  # same faces, another order
    with pytest.raises(errors.TopologyMismatchError, match="face array differs"):
        load_mesh_set([tmp_path / "a.ply", tmp_path / "b.ply"])
    # Same faces but relabelled vertices (a permutation): also a different connectivity.
    perm = np.random.default_rng(0).permutation(v.shape[0])
    inverse = np.argsort(perm)
    save_mesh(tmp_path / "c.ply", v[perm], inverse[f])
    with pytest.raises(errors.TopologyMismatchError, match="c.ply"):
        load_mesh_set([tmp_path / "a.ply", tmp_path / "c.ply"])


def test_mesh_set_empty():
    with pytest.raises(errors.MeshFormatError, match="no meshes"):
        load_mesh_set([])


# --- bad input ---------------------------------------------------------------------------------

QUAD = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"

# name, file text (OBJ unless the name says otherwise), error class, words the message must contain
BAD_FILES = [
    (
        "non_manifold.obj",
        QUAD + "v 0 0 1\nf 1 2 3\nf 2 1 4\nf 1 2 5\n",
        errors.NonManifoldError,
        "non-manifold",
    ),
    ("orientation.obj", QUAD + "f 1 2 3\nf 1 2 4\n", errors.NonManifoldError, "orientation"),
    (
        "zero_area.obj",
        "v 0 0 0\nv 1 0 0\nv 2 0 0\nv 0 1 0\nf 1 2 3\nf 1 4 2\n",
        errors.DegenerateFaceError,
        "zero area",
    ),
    ("repeated.obj", QUAD + "f 1 2 3\nf 1 1 4\n", errors.DegenerateFaceError, "repeat a vertex"),
    (
        "repeated.off",
        "OFF\n4 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n3 0 0 3\n",
        errors.DegenerateFaceError,
        "repeat a vertex",
    ),
    ("nan.obj", "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", errors.NonFiniteError, "NaN"),
    ("nan.off", "OFF\n3 1 0\n0 0 0\n1 0 0\nnan 1 0\n3 0 1 2\n", errors.NonFiniteError, "NaN"),
    ("inf.obj", "v 0 0 0\nv 1 0 0\nv inf 1 0\nf 1 2 3\n", errors.NonFiniteError, "inf"),
    ("inf.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n-inf 1 0\n3 0 1 2\n", errors.NonFiniteError, "inf"),
    ("no_faces.obj", QUAD, errors.EmptyMeshError, "no faces"),
    ("no_faces.off", "OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n", errors.EmptyMeshError, "no faces"),
    ("isolated.obj", QUAD + "f 1 2 3\n", errors.IsolatedVertexError, "belong to no face"),
    (
        "isolated.off",
        "OFF\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n",
        errors.IsolatedVertexError,
        "belong to no face",
    ),
    ("out_of_range.obj", QUAD + "f 1 2 3\nf 1 3 9\n", errors.MeshFormatError, "out of bounds"),
    (
        "out_of_range.off",
        "OFF\n4 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n3 0 2 9\n",
        errors.MeshError,
        "must lie in",
    ),
    ("unknown.xyz", QUAD, errors.MeshFormatError, "unknown mesh format"),
    ("no_suffix", QUAD, errors.MeshFormatError, "unknown mesh format"),
    ("unknown.obj.zip", QUAD, errors.MeshFormatError, "unknown mesh format"),
    (
        "corrupt.ply",
        b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\n"
        b"end_header\n\x00\x01garbage",
        errors.MeshFormatError,
        "cannot parse as PLY",
    ),
    ("empty.ply", b"", errors.MeshFormatError, "cannot parse as PLY"),
    ("corrupt.off", "OFF\nthis is not a mesh\n", errors.MeshFormatError, "cannot parse as OFF"),
    ("corrupt.obj", b"\x00\xff\xfe garbage \x89PNG", errors.MeshFormatError, "cannot parse as OBJ"),
    ("corrupt.ply.gz", b"not gzip at all", errors.MeshFormatError, "not a valid gzip file"),
    ("truncated.obj.gz", gzip.compress(QUAD.encode())[:20], errors.MeshFormatError, "gzip"),
]


@pytest.mark.parametrize(
    ("name", "content", "error", "words"), BAD_FILES, ids=[b[0] for b in BAD_FILES]
)
def test_bad_file_rejected(tmp_path, name, content, error, words):
    path = tmp_path / name
    if isinstance(content, str):
        path.write_text(content)
    else:
        path.write_bytes(content)
    with pytest.raises(error) as info:
        load_mesh(path)
    assert words.lower() in str(info.value).lower(), str(info.value)
    # Every rejection is a MeshError (and a ValueError), so callers can map it to a 4xx.
    assert isinstance(info.value, errors.MeshError)
    assert isinstance(info.value, ValueError)


def test_missing_file(tmp_path, monkeypatch):
    with pytest.raises(errors.MeshFormatError, match="cannot read"):
        load_mesh(tmp_path / "absent.ply")
    # a relative path: the message names the full path tried
    monkeypatch.chdir(tmp_path)
    with pytest.raises(errors.MeshFormatError) as info:
        load_mesh("sub/absent.ply")
    assert str(info.value).startswith("absent.ply: cannot read file (")
    assert str(tmp_path / "sub" / "absent.ply") in str(info.value)


def _square():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


BAD_ARRAYS = [
    (
        "non_manifold",
        None,
        [[0, 1, 2], [1, 0, 3], [0, 1, 4]],
        errors.NonManifoldError,
        "non-manifold",
    ),
    (
        "orientation",
        None,
        [[0, 1, 2], [0, 1, 3], [0, 3, 4]],
        errors.NonManifoldError,
        "orientation",
    ),
    ("repeated", None, [[0, 1, 2], [0, 2, 2], [0, 3, 4]], errors.DegenerateFaceError, "repeat"),
    ("isolated", None, [[0, 1, 2], [0, 2, 3]], errors.IsolatedVertexError, "no face"),
    ("out_of_range", None, [[0, 1, 2], [0, 2, 5]], errors.MeshError, "must lie in"),
    ("negative_index", None, [[0, 1, 2], [0, 2, -1]], errors.MeshError, "must lie in"),
    ("zero_faces", None, np.zeros((0, 3), int), errors.EmptyMeshError, "no faces"),
    ("quads", None, [[0, 1, 2, 3]], errors.MeshError, "(F, 3)"),
    ("fractional_index", None, [[0, 1, 2.5]], errors.MeshError, "integer"),
    ("nan", "nan", [[0, 1, 2], [0, 2, 3], [0, 3, 4]], errors.NonFiniteError, "NaN"),
    ("inf", "inf", [[0, 1, 2], [0, 2, 3], [0, 3, 4]], errors.NonFiniteError, "inf"),
    (
        "zero_area",
        "collinear",
        [[0, 1, 2], [0, 2, 3], [0, 3, 4]],
        errors.DegenerateFaceError,
        "zero area",
    ),
    ("2d_vertices", "2d", [[0, 1, 2]], errors.MeshError, "(M, 3)"),
]


@pytest.mark.parametrize(
    ("name", "vertex_defect", "faces", "error", "words"), BAD_ARRAYS, ids=[b[0] for b in BAD_ARRAYS]
)
def test_bad_arrays_rejected(name, vertex_defect, faces, error, words):
    v, _ = _square()
    if vertex_defect == "nan":
        v[3, 1] = np.nan
    elif vertex_defect == "inf":
        v[2, 0] = np.inf
    elif vertex_defect == "collinear":
        v[3] = 0.5 * (v[0] + v[2])  # face (0, 2, 3) collapses onto its edge (0, 2)
    elif vertex_defect == "2d":
        v = v[:, :2]
    with pytest.raises(error) as info:
        mesh_from_arrays(v, np.asarray(faces), name="probe")
    assert words.lower() in str(info.value).lower(), str(info.value)


def test_good_arrays_accepted():
    v, _ = _square()
    mesh = mesh_from_arrays(v, [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])
    assert mesh.topology.n_faces == 4
    assert mesh.topology.hinges.shape == (4, 4)
    assert mesh.topology.boundary_edges.shape == (4, 2)
