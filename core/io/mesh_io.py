"""Reading and writing triangle meshes through trimesh, keeping vertex order (process=False).

Formats: PLY, OBJ, OFF, STL (and each of them gzipped, `.ply.gz` etc.). Coordinates are read at the
precision the file declares (a PLY `float` property is 32-bit, as GOAST/OpenMesh read it too: the
GOAST test vectors depend on it) and computed with in float64 from then on.
"""

from __future__ import annotations

import codecs
import gzip
import io
import os
import re
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from ..errors import (
    EmptyMeshError,
    MeshError,
    MeshFormatError,
    MeshTooLargeError,
    TopologyMismatchError,
)
from ..mesh.topology import Topology, check_vertices

MESH_FORMATS = ("ply", "obj", "off", "stl")


@dataclass(frozen=True)
class Mesh:
    """Vertices (M, 3) float64 and their checked topology."""

    vertices: np.ndarray
    topology: Topology

    @property
    def faces(self) -> np.ndarray:
        return self.topology.faces


def mesh_from_arrays(vertices, faces, *, name: str = "mesh") -> Mesh:
    """Build and validate a mesh from arrays; raises a `MeshError` subclass naming the problem."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshFormatError(f"{name}: vertices must be (M, 3), got shape {v.shape}")
    try:
        topology = Topology.from_faces(faces, v.shape[0])
    except MeshError as exc:
        raise type(exc)(f"{name}: {exc}") from exc
    return Mesh(check_vertices(v, topology, name=name), topology)


def _merge_duplicate_vertices(vertices: np.ndarray, faces: np.ndarray):
    """Weld exactly coincident vertices (STL stores a triangle soup), numbered by first use."""
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return vertices[first[order]], rank[inverse.ravel()][faces]


def _file_type(path: Path) -> tuple[str, bool]:
    suffixes = [s.lower().lstrip(".") for s in path.suffixes]
    gz = bool(suffixes) and suffixes[-1] == "gz"
    if gz:
        suffixes = suffixes[:-1]
    kind = suffixes[-1] if suffixes else ""
    if kind not in MESH_FORMATS:
        raise MeshFormatError(
            f"{path.name}: unknown mesh format '{kind or '(none)'}'; "
            f"use one of {', '.join(MESH_FORMATS)} (optionally .gz)"
        )
    return kind, gz


#: The default bound on what the compressed mesh files of one read (one file, or one
#: `load_mesh_set`) may expand to: 1 GiB. The service passes its own (`max_decompressed_bytes`).
DEFAULT_MAX_DECOMPRESSED_BYTES = 1 << 30

_IN_CHUNK = 1 << 20  # compressed bytes read at a time
_OUT_CHUNK = 16 << 20  # decompressed bytes asked of zlib at a time
_MAX_HEADER_BYTES = 1 << 20  # a PLY header (element and property lines) longer than this is refused


def _too_large(name: str, limit: int) -> MeshTooLargeError:
    return MeshTooLargeError(
        f"{name}: decompresses to more than {limit} bytes, the limit on decompressed mesh data",
        limit,
    )


def gunzip_limited(source, limit: int, *, name: str = "upload") -> bytes:
    """The decompressed content of gzip data (`bytes`, or a binary file object read in 1 MiB
    pieces), at most `limit` bytes of it.

    Concatenated gzip members are one stream and zero padding after the last is ignored, as
    `gzip.decompress` does. Raises `MeshTooLargeError` as soon as the output passes `limit`
    (nothing more is decompressed, so memory grows by about `limit` at most), `MeshFormatError`
    for data that is not gzip or ends early.
    """
    if isinstance(source, (bytes, bytearray, memoryview)):
        buffer = io.BytesIO(source)
        read = buffer.read
    else:
        read = source.read
    chunks: list[bytes] = []
    total = 0
    d = None  # the decompressor of the current member; None between members
    pending = b""
    starved = True  # zlib has used up its input (and its pending output): read more
    at_end = False
    while True:
        if starved and not pending and not at_end:
            pending = read(_IN_CHUNK)
            at_end = not pending
        if d is None:
            pending = pending.lstrip(b"\0")
            if not pending:
                if at_end:
                    break
                continue
            d = zlib.decompressobj(wbits=16 + zlib.MAX_WBITS)
        if not pending and at_end and starved:
            raise MeshFormatError(f"{name}: not a valid gzip file (truncated)")
        want = min(_OUT_CHUNK, limit - total + 1)
        try:
            piece = d.decompress(pending, want)
        except zlib.error as exc:
            raise MeshFormatError(f"{name}: not a valid gzip file ({exc})") from None
        total += len(piece)
        if total > limit:
            raise _too_large(name, limit)
        if piece:
            chunks.append(piece)
        if d.eof:
            pending, d, starved = d.unused_data, None, True
        else:
            pending = d.unconsumed_tail
            starved = not pending and len(piece) < want
    data = b"".join(chunks)
    del chunks
    return data


# --- lean parsers of the text formats ------------------------------------------------------------
#
# trimesh reads ASCII PLY and OFF line by line into Python lists (a str and a numpy array per
# line: up to ~180 bytes per line, 90 times the size of a file of short lines). These read the
# numbers into one flat float64 array instead: at most 4 bytes per byte of text (8 per number, every
# number at least one digit and a separator), then the mesh's own arrays (as many again at most).

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_NUMBER = re.compile(rb"\S+")


def _numbers(text: bytes, name: str, kind: str) -> np.ndarray:
    """Every whitespace-separated number of `text`, as float64 (NaN and inf included)."""
    if _NUMBER.search(text) is None:  # numpy reads whitespace alone as [-1.0]
        return np.zeros(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # numpy: "could not be read to its end"
        try:
            return np.fromstring(text, dtype=np.float64, sep=" ")
        except (DeprecationWarning, ValueError):
            pass
    for match in _NUMBER.finditer(text):  # find the offending word for the message
        try:
            float(match.group())
        except ValueError:
            word = match.group()[:40].decode("ascii", "replace")
            raise MeshFormatError(
                f"{name}: cannot parse as {kind} ({word!r} is not a number)"
            ) from None
    raise MeshFormatError(f"{name}: cannot parse as {kind} (malformed numbers)")


def _integers(values: np.ndarray, name: str, what: str) -> np.ndarray:
    if values.size and not (np.isfinite(values).all() and (values == np.round(values)).all()):
        raise MeshFormatError(f"{name}: cannot parse as PLY ({what} are not all integers)")
    return values.astype(np.int64)


def _ply_header(data: bytes, name: str):
    """(format, [(element, count, [(prop, dtype) or (prop, count dtype, item dtype)])], body)."""
    end = data.find(b"end_header", 0, _MAX_HEADER_BYTES)
    if not data.startswith(b"ply") or end < 0:
        why = "no 'ply' magic" if not data.startswith(b"ply") else "no end_header"
        raise MeshFormatError(f"{name}: cannot parse as PLY ({why})")
    newline = data.find(b"\n", end)
    body_start = len(data) if newline < 0 else newline + 1
    fmt, elements = None, []
    for raw in data[:end].decode("ascii", "replace").splitlines()[1:]:
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append((words[1], int(words[2]), []))
                if elements[-1][1] < 0:
                    raise ValueError
            elif words[0] == "property" and words[1] == "list":
                elements[-1][2].append((words[4], _PLY_TYPES[words[2]], _PLY_TYPES[words[3]]))
            elif words[0] == "property":
                elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise ValueError
        except (IndexError, KeyError, ValueError):
            raise MeshFormatError(
                f"{name}: cannot parse as PLY (header line {raw[:80]!r})"
            ) from None
    if fmt is None:
        raise MeshFormatError(f"{name}: cannot parse as PLY (no format line)")
    return fmt, elements, data[body_start:]


def _ply_element(tokens, pos: int, count: int, props, name: str, element: str):
    """The columns of one element ({prop: array, or list of arrays for a ragged list}) read from
    `tokens` at `pos`; and the position after it."""
    short = MeshFormatError(
        f"{name}: cannot parse as PLY (the body ends inside element '{element}', {count} declared)"
    )
    lists = [i for i, p in enumerate(props) if len(p) == 3]
    if len(lists) <= 1:
        # all rows alike: a list's length read from the first row, checked on every row
        k = 0
        if lists and count:
            if pos + lists[0] >= tokens.size:
                raise short
            first = tokens[pos + lists[0]]
            k = int(first) if np.isfinite(first) and 0 <= first == int(first) else -1
        width = len(props) + k
        if k >= 0 and tokens.size - pos >= count * width:
            block = tokens[pos : pos + count * width].reshape(count, width)
            if not lists or (block[:, lists[0]] == k).all():
                columns, col = {}, 0
                for p in props:
                    if len(p) == 3:
                        columns[p[0]] = block[:, col + 1 : col + 1 + k]
                        col += 1 + k
                    else:
                        columns[p[0]] = block[:, col]
                        col += 1
                return columns, pos + count * width
        elif not lists:
            raise short
    # ragged lists: row by row (memory: the rows' arrays; the time is linear in the rows)
    if count > tokens.size - pos:
        raise short
    columns = {p[0]: [] for p in props}
    for _ in range(count):
        for p in props:
            if pos >= tokens.size:
                raise short
            if len(p) == 3:
                n = tokens[pos]
                if not (np.isfinite(n) and 0 <= n == int(n)):
                    raise MeshFormatError(f"{name}: cannot parse as PLY (bad list length {n})")
                if n > tokens.size - pos - 1:
                    raise short
                columns[p[0]].append(tokens[pos + 1 : pos + 1 + int(n)])
                pos += 1 + int(n)
            else:
                columns[p[0]].append(tokens[pos])
                pos += 1
    return {k: (v if any(len(p) == 3 and p[0] == k for p in props) else np.asarray(v))
            for k, v in columns.items()}, pos  # fmt: skip


def _read_ply_ascii(data: bytes, name: str):
    """(vertices, faces) of an ASCII PLY file, as trimesh reads them (each property at its
    declared precision; quads and polygons split as `trimesh.geometry.triangulate_quads` does);
    None for a binary PLY (trimesh reads those into numpy arrays at once)."""
    fmt, elements, body = _ply_header(data, name)
    if fmt != "ascii":
        return None
    tokens = _numbers(body, name, "PLY")
    del body
    pos, found = 0, {}
    for element, count, props in elements:
        columns, pos = _ply_element(tokens, pos, count, props, name, element)
        found[element] = (columns, props)
    if "vertex" not in found or "face" not in found:
        raise MeshFormatError(f"{name}: cannot parse as PLY (no vertex or no face element)")
    columns, props = found["vertex"]
    types = {p[0]: p[1] for p in props if len(p) == 2}
    if not {"x", "y", "z"} <= set(types):
        raise MeshFormatError(f"{name}: cannot parse as PLY (vertices lack x, y or z)")
    vertices = np.empty((len(columns["x"]), 3))
    for i, c in enumerate("xyz"):  # at the declared precision, as trimesh reads it
        vertices[:, i] = np.asarray(columns[c]).astype(types[c])
    columns, props = found["face"]
    index = next((p[0] for p in props if len(p) == 3 and p[0] in _FACE_LISTS), None)
    if index is None:
        raise MeshFormatError(f"{name}: cannot parse as PLY (faces lack vertex_indices)")
    faces = columns[index]
    if min((len(f) for f in faces) if isinstance(faces, list) else [faces.shape[1]]) < 3:
        raise MeshFormatError(f"{name}: cannot parse as PLY (a face has fewer than 3 vertices)")
    if isinstance(faces, list):  # ragged: triangles and quads (or other polygons)
        faces = [_integers(f, name, "face indices") for f in faces]
    else:
        faces = _integers(faces, name, "face indices")
    return vertices, faces


_FACE_LISTS = ("vertex_indices", "vertex_index")


def _read_off(data: bytes, name: str):
    """(vertices, faces) of an OFF file, read as trimesh reads it (comments dropped; the counts
    line, then one vertex per line (its first 3 numbers), then one face per line, `n` and n
    indices), but line by line into arrays rather than into lists of strings."""

    def content():  # the lines after the OFF keyword, comments dropped, blank lines skipped
        header = False
        for line in io.BytesIO(data):
            line = line.split(b"#", 1)[0]
            if not header:
                match = re.search(rb"C?OFF", line)
                if match is None:
                    continue
                header, line = True, line[match.end() :]
            if line.strip():
                yield line
        if not header:
            raise MeshFormatError(f"{name}: cannot parse as OFF (no OFF header)")

    lines = content()
    try:
        nv, nf = (int(w) for w in next(lines).split()[:2])
        if nv < 0 or nf < 0:
            raise ValueError
        # every vertex and face needs a line of at least 6 bytes: no allocation past the text
        if (nv + nf) * 6 > len(data):
            raise MeshFormatError(
                f"{name}: cannot parse as OFF ({nv} vertices and {nf} faces declared, the file "
                f"has {len(data)} bytes)"
            )
        vertices = np.empty((nv, 3))
        for i in range(nv):
            words = next(lines).split()[:3]
            if len(words) < 3:
                raise ValueError(f"vertex {i} has {len(words)} coordinates")
            vertices[i] = [float(w) for w in words]
        triangles = np.empty((nf, 3), dtype=np.int64)
        polygons, ragged = [], False
        for i in range(nf):
            words = next(lines).split()
            row = [int(w) for w in words[1 : int(words[0]) + 1]]
            if len(row) < 3 or len(row) != int(words[0]):
                raise ValueError(f"face {i} lists {len(row)} of {words[0]} vertices")
            if len(row) == 3 and not ragged:
                triangles[i] = row
            else:
                if not ragged:
                    polygons, ragged = [list(t) for t in triangles[:i]], True
                polygons.append(row)
    except StopIteration:
        raise MeshFormatError(f"{name}: cannot parse as OFF (fewer lines than declared)") from None
    except (ValueError, IndexError, TypeError) as exc:
        if isinstance(exc, MeshFormatError):
            raise
        raise MeshFormatError(f"{name}: cannot parse as OFF ({exc})") from None
    return vertices, (polygons if ragged else triangles)


def _check_utf8(data: bytes, name: str, chunk: int = 1 << 20) -> None:
    """MeshFormatError unless `data` is UTF-8 text; checked in chunks, so that no decoded copy
    of the whole file is made (trimesh decodes it again as it parses)."""
    decoder = codecs.getincrementaldecoder("utf-8")()
    try:
        for start in range(0, len(data), chunk):
            decoder.decode(data[start : start + chunk])
        decoder.decode(b"", final=True)
    except UnicodeDecodeError as exc:
        raise MeshFormatError(f"{name}: cannot parse as OBJ (not a text file?)") from exc


def _parse(data: bytes, kind: str, name: str):
    """(vertices, faces) of a mesh file's bytes: ASCII PLY and OFF by the lean readers above,
    binary PLY, OBJ and STL by trimesh (numpy arrays from the bytes for binary PLY and STL; its
    OBJ reader holds up to ~40 bytes per byte of text)."""
    if kind == "ply":
        read = _read_ply_ascii(data, name)
    elif kind == "off":
        read = _read_off(data, name)
    else:
        read = None
    if read is not None:
        vertices, faces = read
        if len(faces) == 0:
            raise EmptyMeshError(f"{name}: the file holds no faces")
        if (
            isinstance(faces, list) or faces.shape[1] != 3
        ):  # quads, polygons: as trimesh splits them
            faces = trimesh.geometry.triangulate_quads(faces)
        return vertices, np.asarray(faces, dtype=np.int64)
    if kind == "obj":
        # OBJ is text: UTF-8 (ASCII) or nothing. Given other bytes, trimesh would guess another
        # encoding where charset_normalizer is installed, and read binary junk as an empty mesh.
        _check_utf8(data, name)
    try:
        loaded = trimesh.load(
            io.BytesIO(data), file_type=kind, process=False, maintain_order=True, force="mesh"
        )
    except (UnicodeDecodeError, ImportError) as exc:
        raise MeshFormatError(f"{name}: cannot parse as {kind.upper()} (not a text file?)") from exc
    except Exception as exc:  # trimesh raises many types for malformed files
        raise MeshFormatError(f"{name}: cannot parse as {kind.upper()} ({exc})") from exc
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshFormatError(f"{name}: no triangle mesh found in the file")
    if loaded.faces is None or len(loaded.faces) == 0:
        raise EmptyMeshError(f"{name}: the file holds no faces")
    return np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces, dtype=np.int64)


def _load(source, file_type, name, budget: int) -> tuple[Mesh, int]:
    """`load_mesh`, with `budget` decompressed bytes left; (mesh, decompressed bytes used)."""
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        name = name or path.name
        kind, gz = _file_type(path if file_type is None else Path("x." + file_type))
        try:
            with open(path, "rb") as f:
                data = gunzip_limited(f, budget, name=name) if gz else f.read()
        except OSError as exc:
            # the full path tried: a relative one is not always obvious
            raise MeshFormatError(
                f"{name}: cannot read file ({exc.strerror}: {os.path.abspath(path)})"
            ) from exc
    else:
        if file_type is None:
            raise MeshFormatError("file_type is required when reading from a file object")
        name = name or "upload"
        kind, gz = _file_type(Path("x." + file_type))
        data = gunzip_limited(source, budget, name=name) if gz else source.read()
    used = len(data) if gz else 0
    vertices, faces = _parse(data, kind, name)
    del data
    if kind == "stl":
        vertices, faces = _merge_duplicate_vertices(vertices, faces)
    return mesh_from_arrays(vertices, faces, name=name), used


def load_mesh(
    source,
    file_type: str | None = None,
    *,
    name: str | None = None,
    max_decompressed_bytes: int = DEFAULT_MAX_DECOMPRESSED_BYTES,
) -> Mesh:
    """Read one mesh from a path (or a binary file object with `file_type`), validated.

    `file_type` is e.g. "ply", "obj.gz"; for paths it is taken from the suffix. A .gz file is
    decompressed through `gunzip_limited`: past `max_decompressed_bytes` it raises
    `MeshTooLargeError` at once. Parsing holds a bounded multiple of the decompressed size: at most
    ~10 bytes per byte for ASCII PLY and OFF, ~40 for OBJ (trimesh's reader).
    """
    return _load(source, file_type, name, max_decompressed_bytes)[0]


def load_mesh_set(
    sources, *, max_decompressed_bytes: int = DEFAULT_MAX_DECOMPRESSED_BYTES
) -> tuple[np.ndarray, Topology]:
    """Read meshes that must share one connectivity: (n, M, 3) float64 and the common topology.

    `max_decompressed_bytes` bounds the .gz files of the set together (`MeshTooLargeError`)."""
    meshes, budget = [], max_decompressed_bytes
    for s in sources:
        try:
            mesh, used = _load(s, None, None, budget)
        except MeshTooLargeError as exc:
            if budget == max_decompressed_bytes:
                raise
            raise MeshTooLargeError(
                f"{exc}: the compressed files of this set together expand to more than "
                f"{max_decompressed_bytes} bytes",
                max_decompressed_bytes,
            ) from None
        meshes.append(mesh)
        budget -= used
    if not meshes:
        raise MeshFormatError("no meshes given")
    first = meshes[0]
    for src, m in zip(sources[1:], meshes[1:], strict=True):
        if m.vertices.shape[0] != first.vertices.shape[0]:
            raise TopologyMismatchError(
                f"{Path(str(src)).name}: {m.vertices.shape[0]} vertices, "
                f"the first mesh has {first.vertices.shape[0]}"
            )
        if not m.topology.same_as(first.topology):
            raise TopologyMismatchError(
                f"{Path(str(src)).name}: face array differs from the first mesh's"
            )
    return np.stack([m.vertices for m in meshes]), first.topology


def _binary_ply_double(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """Binary little-endian PLY with float64 coordinates (trimesh writes float32 only)."""
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by shellpga\n"
        f"element vertex {vertices.shape[0]}\n"
        "property double x\nproperty double y\nproperty double z\n"
        f"element face {faces.shape[0]}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    face_rows = np.zeros(faces.shape[0], dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face_rows["n"], face_rows["v"] = 3, faces
    return header.encode() + vertices.astype("<f8").tobytes() + face_rows.tobytes()


def save_mesh(path, vertices, faces) -> None:
    """Write a mesh; the format follows the suffix (ply, obj, off, stl; .gz to compress).

    PLY is written as binary float64 (bit for bit), OBJ and OFF with 17 decimals (to ~1e-16); STL
    stores float32 triangle soup by definition.
    """
    path = Path(path)
    kind, gz = _file_type(path)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if kind == "ply":
        data = _binary_ply_double(vertices, faces)
    else:
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        data = mesh.export(file_type=kind, **({"digits": 17} if kind in ("obj", "off") else {}))
    if isinstance(data, str):
        data = data.encode()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(gzip.compress(data) if gz else data)
