"""Bounded reading of mesh files (core.mesh_io): a limit on what .gz files expand to, and parsers
whose memory is a bounded multiple of the text they read (issue 27, item 1)."""

from __future__ import annotations

import gzip
import io
import os
import time
import tracemalloc

import numpy as np
import pytest
import trimesh
from conftest import BOMB_HEADER, grid_faces, write_gzip_bomb
from shellpga.core import errors, load_mesh, load_mesh_set
from shellpga.core.io.mesh_io import DEFAULT_MAX_DECOMPRESSED_BYTES, _parse, gunzip_limited

MiB = 1 << 20


def peak_bytes(fn):
    """(fn(), or the exception it raised; the peak of memory traced while it ran)."""
    tracemalloc.start()
    try:
        try:
            result = fn()
        except Exception as exc:  # noqa: BLE001 (the callers check which)
            result = exc
        return result, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


# --- gunzip_limited ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "data",
    [b"", b"x", os.urandom(3 * MiB), b"a" * (5 * MiB) + os.urandom(MiB), b" " * (40 * MiB)],
    ids=["empty", "one byte", "random", "mixed", "spaces"],
)
def test_gunzip_limited_reads_what_gzip_reads(data):
    for level in (1, 9):
        packed = gzip.compress(data, level)
        assert gunzip_limited(packed, DEFAULT_MAX_DECOMPRESSED_BYTES) == data
        assert gunzip_limited(io.BytesIO(packed), len(data)) == data  # exactly at the limit
        if data:
            with pytest.raises(errors.MeshTooLargeError) as info:
                gunzip_limited(io.BytesIO(packed), len(data) - 1, name="m.ply.gz")
            assert info.value.limit == len(data) - 1
            assert f"more than {len(data) - 1} bytes" in str(info.value)
            assert "m.ply.gz" in str(info.value)


def test_gunzip_limited_members_padding_and_damage():
    tail = os.urandom(2 * MiB)
    multi = gzip.compress(b"abc") + gzip.compress(tail) + b"\0" * 5
    assert gunzip_limited(multi, 10 * MiB) == gzip.decompress(multi) == b"abc" + tail
    packed = gzip.compress(tail)
    for cut in (5, 30, len(packed) // 2, len(packed) - 4):
        with pytest.raises(errors.MeshFormatError, match="gzip") as info:
            gunzip_limited(packed[:cut], 10 * MiB)
        assert not isinstance(info.value, errors.MeshTooLargeError)
    for bad in (b"not gzip at all", gzip.compress(b"abc") + b"junk"):
        with pytest.raises(errors.MeshFormatError, match="not a valid gzip file"):
            gunzip_limited(bad, 10 * MiB)


# --- bombs -------------------------------------------------------------------------------------


def test_gzip_bomb_refused_at_the_limit_fast_and_small(tmp_path):
    """The issue's bomb: a valid PLY header, then 3 GB of spaces, a 3 MB file."""
    bomb = write_gzip_bomb(tmp_path / "bomb.ply.gz", 3 * 1024 * MiB)
    assert bomb.stat().st_size < 4 * MiB
    limit = 8 * MiB
    start = time.perf_counter()
    result, peak = peak_bytes(lambda: load_mesh(bomb, max_decompressed_bytes=limit))
    seconds = time.perf_counter() - start
    assert isinstance(result, errors.MeshTooLargeError), result
    assert isinstance(result, errors.MeshFormatError)  # a MeshError: callers map it to 4xx
    assert result.limit == limit and str(limit) in str(result) and "bomb.ply.gz" in str(result)
    assert seconds < 1.0, seconds
    assert peak < limit + 4 * MiB, peak  # the output up to the limit, and one piece more
    # the same through a file object, and as one file of a set
    with open(bomb, "rb") as f, pytest.raises(errors.MeshTooLargeError):
        load_mesh(f, "ply.gz", max_decompressed_bytes=limit)
    with pytest.raises(errors.MeshTooLargeError):
        load_mesh_set([bomb, bomb], max_decompressed_bytes=limit)


def test_bomb_of_newlines_within_the_limit_is_refused_small(tmp_path):
    """Under the limit, a body of newlines was trimesh's worst case (a list entry and an array
    per line: 176 bytes per byte); now it is a parse error with memory about the text's."""
    bomb = write_gzip_bomb(tmp_path / "lines.ply.gz", 6 * MiB, fill=b"\n")
    result, peak = peak_bytes(lambda: load_mesh(bomb, max_decompressed_bytes=8 * MiB))
    assert isinstance(result, errors.MeshFormatError) and "cannot parse as PLY" in str(result)
    assert not isinstance(result, errors.MeshTooLargeError)
    assert peak < 3 * 8 * MiB, peak


def test_default_limit_applies(tmp_path):
    assert DEFAULT_MAX_DECOMPRESSED_BYTES == 1 << 30
    bomb = write_gzip_bomb(tmp_path / "b.obj.gz", 1, head=b"v 0 0 0\n")
    with pytest.raises(errors.MeshError):  # small: no faces, not a size error
        load_mesh(bomb)


# --- real meshes within the limit --------------------------------------------------------------


@pytest.mark.parametrize("relpath", ["goast/cactus/cactus0.ply", "sumner-horse/poses/1.obj.gz"])
def test_real_gz_within_the_limit_loads(tmp_path, data_path, relpath):
    src = data_path(relpath)
    raw = gzip.decompress(src.read_bytes()) if src.suffix == ".gz" else src.read_bytes()
    kind = relpath.split(".")[1]
    plain = tmp_path / f"m.{kind}"
    plain.write_bytes(raw)
    packed = tmp_path / f"m.{kind}.gz"
    packed.write_bytes(gzip.compress(raw))
    expected = load_mesh(plain)
    got = load_mesh(packed, max_decompressed_bytes=len(raw))  # exactly at the limit
    np.testing.assert_array_equal(got.vertices, expected.vertices)
    np.testing.assert_array_equal(got.faces, expected.faces)
    with pytest.raises(errors.MeshTooLargeError, match=str(len(raw) - 1)):
        load_mesh(packed, max_decompressed_bytes=len(raw) - 1)


def test_mesh_set_shares_one_budget(tmp_path, data_path):
    raw = gzip.decompress(data_path("sumner-horse/poses/1.obj.gz").read_bytes())
    paths = []
    for i in range(3):
        paths.append(tmp_path / f"h{i}.obj.gz")
        paths[-1].write_bytes(gzip.compress(raw, 1))
    shapes, _ = load_mesh_set(paths, max_decompressed_bytes=3 * len(raw))
    assert shapes.shape[0] == 3
    with pytest.raises(errors.MeshTooLargeError, match="together") as info:
        load_mesh_set(paths, max_decompressed_bytes=3 * len(raw) - 1)
    assert info.value.limit == 3 * len(raw) - 1 and "h2.obj.gz" in str(info.value)


# --- parsing memory ------------------------------------------------------------------------------

SIZE = 1_500_000
PLY_HEAD = BOMB_HEADER.replace(b"vertex 3", b"vertex 200000").replace(b"face 1", b"face 100000")


def _ascii_ply(n: int = 140) -> bytes:
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    v = np.column_stack([x.ravel(), y.ravel(), np.sin(x.ravel() * y.ravel())])
    f = grid_faces(n)
    head = BOMB_HEADER.replace(b"vertex 3", f"vertex {len(v)}".encode())
    head = head.replace(b"face 1", f"face {len(f)}".encode())
    rows = "\n".join(f"{a:.6f} {b:.6f} {c:.6f}" for a, b, c in v)
    faces = "\n".join(f"3 {a} {b} {c}" for a, b, c in f)
    return head + (rows + "\n" + faces + "\n").encode()


def _fill(head: bytes, unit: bytes) -> bytes:
    return head + unit * ((SIZE - len(head)) // len(unit))


#: (case, format, bytes, the most bytes held per byte of the file while it is parsed: the lean
#: readers (ASCII PLY, OFF) and trimesh's numpy readers (STL) a few; trimesh's OBJ reader ~40)
HOSTILE = [
    ("ply: newlines", "ply", _fill(BOMB_HEADER, b"\n"), 6),
    ("ply: spaces", "ply", _fill(BOMB_HEADER, b" "), 6),
    ("ply: short rows, many declared", "ply", _fill(PLY_HEAD, b"1\n"), 12),
    ("ply: comment lines", "ply", _fill(BOMB_HEADER, b"#\n"), 6),
    ("ply: valid, 19600 vertices", "ply", _ascii_ply(), 8),
    ("off: comment lines", "off", _fill(b"OFF\n3 1 0\n", b"#\n"), 6),
    ("off: blank lines", "off", _fill(b"OFF\n3 1 0\n", b" \n"), 6),
    ("off: short rows", "off", _fill(b"OFF\n200000 100000 0\n", b"1 2 3\n"), 8),
    ("obj: vertex lines", "obj", _fill(b"", b"v 0 0 0\n"), 48),  # trimesh's reader
    ("obj: face lines", "obj", _fill(b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", b"f 1 2 3\n"), 48),
    ("obj: comment lines", "obj", _fill(b"", b"#\n"), 48),
    ("stl: facets", "stl", _fill(b"solid x\n", b"facet normal 0 0 1\n"), 8),
]


@pytest.mark.parametrize(("case", "kind", "data", "factor"), HOSTILE, ids=[h[0] for h in HOSTILE])
def test_parsing_holds_a_bounded_multiple_of_the_text(case, kind, data, factor):
    result, peak = peak_bytes(lambda: _parse(data, kind, case))
    assert isinstance(result, (errors.MeshError, tuple)), result
    assert peak <= factor * len(data), (case, peak / len(data))


def test_declared_counts_past_the_text_are_refused_without_allocating():
    for head in (PLY_HEAD.replace(b"200000", b"1000000000000"), b"OFF\n1000000000000 1 0\n"):
        data = head + b"0 0 0\n" * 10
        kind = "ply" if head.startswith(b"ply") else "off"
        start = time.perf_counter()
        result, peak = peak_bytes(lambda d=data, k=kind: load_mesh(io.BytesIO(d), k))
        assert isinstance(result, errors.MeshFormatError), result
        assert time.perf_counter() - start < 0.5 and peak < MiB


# --- the lean readers read what trimesh reads ----------------------------------------------------


def _trimesh(data: bytes, kind: str):
    m = trimesh.load(io.BytesIO(data), file_type=kind, process=False, maintain_order=True)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def test_ascii_ply_reader_matches_trimesh_on_real_files(shared_data):
    paths = sorted(shared_data.rglob("*.ply"))
    assert paths
    for path in paths:
        data = path.read_bytes()
        vertices, faces = _parse(data, "ply", path.name)
        ref_v, ref_f = _trimesh(data, "ply")
        np.testing.assert_array_equal(vertices, ref_v, err_msg=str(path))
        np.testing.assert_array_equal(faces, ref_f, err_msg=str(path))


FIVE = "0 0 0\n1 0 0\n1 1 0\n0 1 0\n0.5 0.5 1\n"


def _ply(body: str, faces: int, vertex_props="property double x\nproperty double y\n"
         "property double z\n", face_props="property list uchar int vertex_indices\n") -> bytes:  # fmt: skip
    return (
        f"ply\nformat ascii 1.0\ncomment test\nelement vertex 5\n{vertex_props}"
        f"element face {faces}\n{face_props}end_header\n{body}"
    ).encode()


LEAN_CASES = [
    ("ply", _ply(FIVE + "3 0 1 4\n3 1 2 4\n", 2)),
    ("ply", _ply(FIVE + "4 0 1 2 3\n3 0 1 4\n", 2)),  # mixed triangles and quads
    ("ply", _ply(FIVE + "4 0 1 2 3\n4 1 2 4 0\n", 2)),  # quads only
    ("ply", _ply(FIVE + "5 0 1 2 3 4\n3 0 1 4\n", 2)),  # a pentagon
    ("ply", _ply(FIVE.replace("\n", " 0.1 0.2 0.3\n") + "3 0 1 4 7\n", 1,
                 vertex_props="property float z\nproperty float y\nproperty float x\n"
                 "property float nx\nproperty float ny\nproperty float nz\n",
                 face_props="property list uchar uint vertex_index\nproperty int flags\n")),
    ("off", ("OFF\n5 2 0\n" + FIVE + "4 0 1 2 3\n3 0 1 4\n").encode()),
    ("off", ("OFF # c\n# x\n5 1 0\n" + FIVE.replace("\n", " 1 1 1\n") + "\n3 0 1 4 255 0 0\n").encode()),
    ("off", ("COFF\n5 1\n" + FIVE + "3 0 1 4\n").encode()),
]  # fmt: skip


@pytest.mark.parametrize(("kind", "data"), LEAN_CASES)
def test_lean_readers_match_trimesh(kind, data):
    vertices, faces = _parse(data, kind, "case")
    ref_v, ref_f = _trimesh(data, kind)
    np.testing.assert_array_equal(vertices, ref_v)
    np.testing.assert_array_equal(faces, ref_f)


@pytest.mark.parametrize(
    ("data", "words"),
    [
        (_ply(FIVE + "3 0 1 x\n", 1), "'x' is not a number"),
        (_ply(FIVE + "3 0 1\n", 1), "ends inside element 'face'"),
        (_ply(FIVE + "3 0 1 2.5\n", 1), "not all integers"),
        (_ply(FIVE[:10], 1), "ends inside element 'vertex'"),
        (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty blob x\nend_header\n", "header line"),
        (b"ply\nformat ascii 1.0\nelement vertex 3\n", "no end_header"),
        (b"not a ply\n", "no 'ply' magic"),
        (_ply(FIVE + "3 0 1 4\n", 1, vertex_props="property float x\n"), "x, y or z"),
    ],
)
def test_ascii_ply_errors_name_the_problem(data, words):
    with pytest.raises(errors.MeshFormatError) as info:
        load_mesh(io.BytesIO(data), "ply", name="bad.ply")
    assert words in str(info.value) and "bad.ply" in str(info.value)
