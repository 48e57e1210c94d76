"""Meshes at the edge: reading uploaded mesh files (validated by core), and mesh responses.

Reading (`read_mesh_uploads`): mesh files in any format `shellpga.core.load_mesh` reads (PLY, OBJ,
OFF, STL, each optionally .gz; the format from the file name), checked by `load_mesh_set` (one
connectivity, finite, manifold, no degenerate faces); or a single .npz holding `vertices` (n, M,
3) (or (M, 3)) and `faces` (F, 3), checked by `mesh_from_arrays` / `check_vertices`. Every error
is a `shellpga.core` MeshError naming the file (-> 422); compressed data (.gz, .npz entries) is
read through a limit on its expanded size (`max_decompressed_bytes`, -> 413 past it).

Writing (`mesh_response`): ply (binary, float64, bit-exact), obj / off (17 digits), stl, glb
(binary glTF, through trimesh) or json (`api.schemas.MeshJSON`); chosen by a `format` parameter,
else by the Accept header (`negotiate`).

JSON arrays (`rows_array`): nested [x, y, z] rows (vertices, handle positions, marker frames) as
float64 arrays, a ragged or mis-shaped list an InvalidInput naming the field.
"""

from __future__ import annotations

import io
import re
import tempfile
import zipfile
from pathlib import Path, PurePosixPath, PureWindowsPath

import numpy as np
from fastapi.responses import JSONResponse, Response
from shellpga.api.schemas import MeshFormat, MeshJSON
from shellpga.core import (
    Topology,
    check_vertices,
    load_mesh_set,
    mesh_from_arrays,
    read_npy,
    save_mesh,
)
from shellpga.core.errors import MeshFormatError, MeshTooLargeError

from .errors import InvalidInput, NotAcceptable, PayloadTooLarge
from .store import spool_upload

MEDIA_TYPES: dict[MeshFormat, str] = {
    MeshFormat.ply: "application/ply",
    MeshFormat.obj: "model/obj",
    MeshFormat.off: "model/off",
    MeshFormat.stl: "model/stl",
    MeshFormat.glb: "model/gltf-binary",
    MeshFormat.json: "application/json",
}

_ACCEPT: dict[str, MeshFormat] = {
    **{v: k for k, v in MEDIA_TYPES.items()},
    "model/ply": MeshFormat.ply,
    "application/x-ply": MeshFormat.ply,
    "text/x-obj": MeshFormat.obj,
    "application/x-tgif": MeshFormat.obj,
    "application/off": MeshFormat.off,
    "application/sla": MeshFormat.stl,
    "application/vnd.ms-pki.stl": MeshFormat.stl,
    "model/x.stl-binary": MeshFormat.stl,
    "*/*": MeshFormat.ply,
    "model/*": MeshFormat.ply,
    "application/*": MeshFormat.ply,
}

#: The OpenAPI description of a mesh response (`responses={200: MESH_CONTENT}`).
MESH_CONTENT = {
    "model": MeshJSON,
    "content": {MEDIA_TYPES[f]: {} for f in MeshFormat if f is not MeshFormat.json},
    "description": "The mesh, in the requested format (?format= or the Accept header)",
}

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def safe_name(filename: str | None, fallback: str) -> str:
    """The base name of a client's file name, reduced to harmless characters (for messages and
    Content-Disposition only; never used as a path)."""
    if not filename:
        return fallback
    base = PureWindowsPath(PurePosixPath(filename).name).name
    base = _SAFE.sub("_", base).strip("._")[:128]
    return base or fallback


def negotiate(fmt: MeshFormat | None, accept: str | None) -> MeshFormat:
    """The response format: `fmt` if given, else the best match of the Accept header (ply when
    there is none)."""
    if fmt is not None:
        return fmt
    if not accept or not accept.strip():
        return MeshFormat.ply
    offers = []
    for i, part in enumerate(accept.split(",")):
        media, *params = (p.strip() for p in part.split(";"))
        q = 1.0
        for p in params:
            if p.startswith("q="):
                try:
                    q = float(p[2:])
                except ValueError:
                    q = 0.0
        if q > 0:
            offers.append((-q, i, media.lower()))
    for _, _, media in sorted(offers):
        if media in _ACCEPT:
            return _ACCEPT[media]
    raise NotAcceptable(
        f"cannot send a mesh as any of: {accept[:200]}; available: "
        + ", ".join(MEDIA_TYPES.values())
        + " (or ?format=ply|obj|off|stl|glb|json)"
    )


def encode_mesh(vertices: np.ndarray, faces: np.ndarray, fmt: MeshFormat) -> bytes:
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if fmt is MeshFormat.glb:
        import trimesh

        return trimesh.Trimesh(vertices, faces, process=False).export(file_type="glb")
    with tempfile.TemporaryDirectory(prefix="shellpga-mesh-") as d:
        path = Path(d) / f"mesh.{fmt.value}"
        save_mesh(path, vertices, faces)
        return path.read_bytes()


def mesh_response(vertices, faces, fmt: MeshFormat, stem: str) -> Response:
    """The mesh as an HTTP response in `fmt` (named `stem`.<ext> for downloads)."""
    headers = {"Vary": "Accept"}
    if fmt is MeshFormat.json:
        body = {
            "vertices": np.asarray(vertices, dtype=np.float64).tolist(),
            "faces": np.asarray(faces, dtype=np.int64).tolist(),
        }
        return JSONResponse(body, headers=headers)
    name = safe_name(stem, "mesh")
    headers["Content-Disposition"] = f'inline; filename="{name}.{fmt.value}"'
    return Response(encode_mesh(vertices, faces, fmt), media_type=MEDIA_TYPES[fmt], headers=headers)


# --- reading -------------------------------------------------------------------------------------


#: Named in the message of a 413 for compressed data past the limit.
LIMIT_SETTING = "SHELLPGA_MAX_DECOMPRESSED_BYTES"


def _too_large(detail: str) -> PayloadTooLarge:
    return PayloadTooLarge(f"{detail} ({LIMIT_SETTING})")


def _read_npz(data: bytes, name: str, max_bytes: int):
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            expanded = sum(i.file_size for i in zf.infolist())
            if expanded > max_bytes:
                raise _too_large(
                    f"{name}: the .npz expands to {expanded} bytes, over the limit of {max_bytes}"
                )
            keys = {n[:-4] for n in zf.namelist() if n.endswith(".npy")}
            missing = [k for k in ("vertices", "faces") if k not in keys]
            if missing:
                raise MeshFormatError(
                    f"{name}: the .npz lacks {' and '.join(repr(k) for k in missing)} (it holds "
                    f"{', '.join(sorted(keys)) or 'nothing'}); expected vertices (n, M, 3) and "
                    "faces (F, 3)"
                )
            # zipfile stops each entry at its declared size (summed above); read_npy checks the
            # header's shape against the bytes before it allocates, and never unpickles
            try:
                vertices = read_npy(zf.read("vertices.npy"), "fiu")
                faces = read_npy(zf.read("faces.npy"), "fiu")
            except ValueError as exc:  # object arrays, forged headers
                raise MeshFormatError(f"{name}: cannot read the .npz ({exc})") from None
            except Exception as exc:  # corrupt members: CRC, zlib errors, ...
                raise MeshFormatError(f"{name}: cannot read the .npz ({exc})") from None
    except zipfile.BadZipFile:
        raise MeshFormatError(f"{name}: not a valid .npz file (not a zip archive)") from None
    if vertices.dtype.kind not in "fiu":
        raise MeshFormatError(f"{name}: vertices have dtype {vertices.dtype}, not numbers")
    if faces.dtype.kind not in "iu":
        raise MeshFormatError(f"{name}: faces have dtype {faces.dtype}, not integers")
    if vertices.ndim == 2:
        vertices = vertices[None]
    if vertices.ndim != 3 or vertices.shape[2] != 3 or vertices.shape[0] < 1:
        raise MeshFormatError(
            f"{name}: vertices must be (n, M, 3) (or (M, 3)), got shape {vertices.shape}"
        )
    first = mesh_from_arrays(vertices[0], faces, name=f"{name}: shape 0")
    topology: Topology = first.topology
    shapes = [first.vertices] + [
        check_vertices(vertices[i], topology, name=f"{name}: shape {i}")
        for i in range(1, vertices.shape[0])
    ]
    n = len(shapes)
    return np.stack(shapes), topology.faces, [f"{name}[{i}]" for i in range(n)]


def read_mesh_uploads(uploads, tmp_dir: Path, *, max_meshes: int, max_bytes: int):
    """(shapes (n, M, 3), faces (F, 3), names) from uploaded files [(file name, binary file)].

    `max_bytes` (the `max_decompressed_bytes` setting) bounds what the upload's .gz files expand
    to together, and an .npz's entries. Raises MeshError subclasses (422) naming the offending
    file, InvalidInput for an empty or mixed upload, PayloadTooLarge (413, naming the limit) for
    compressed data past `max_bytes`, at once."""
    if not uploads:
        raise InvalidInput("no files: send one or more mesh files as the multipart field 'files'")
    if len(uploads) > max_meshes:
        raise InvalidInput(f"{len(uploads)} files; a dataset holds at most {max_meshes} meshes")
    names = [safe_name(filename, f"file{i}") for i, (filename, _) in enumerate(uploads)]
    npz = [n for n in names if n.lower().endswith(".npz")]
    if npz:
        if len(uploads) > 1:
            raise InvalidInput(
                f"{npz[0]}: an .npz dataset must be the only file of the upload "
                f"({len(uploads)} files sent)"
            )
        shapes, faces, labels = _read_npz(uploads[0][1].read(), names[0], max_bytes)
        if shapes.shape[0] > max_meshes:
            raise InvalidInput(
                f"{names[0]}: {shapes.shape[0]} shapes; a dataset holds at most {max_meshes}"
            )
        return shapes, faces, labels
    paths = []
    for i, ((_, f), name) in enumerate(zip(uploads, names, strict=True)):
        d = tmp_dir / str(i)
        d.mkdir()
        path = d / name
        spool_upload(f, path)
        paths.append(path)
    try:
        shapes, topology = load_mesh_set(paths, max_decompressed_bytes=max_bytes)
    except MeshTooLargeError as exc:
        raise _too_large(str(exc)) from None
    return shapes, topology.faces, names


def rows_array(rows, what: str, *, depth: int = 2) -> np.ndarray:
    """Nested JSON lists of [x, y, z] rows as a float64 array ((N, 3), or (F, L, 3) with depth 3);
    a ragged or mis-shaped list is an InvalidInput naming `what`."""

    def ok(v, d):
        if d == 1:
            return len(v) == 3
        return all(isinstance(r, list | tuple) and ok(r, d - 1) for r in v)

    if not ok(rows, depth) or (depth == 3 and len({len(f) for f in rows}) > 1):
        shape = "(N, 3)" if depth == 2 else "(frames, L, 3)"
        raise InvalidInput(f"{what} must be a {shape} array of [x, y, z] rows")
    a = np.asarray(rows, dtype=np.float64)
    return a.reshape((-1, 3) if depth == 2 else (len(rows), -1, 3))
