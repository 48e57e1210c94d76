"""Projection, reconstruction and editing on a loaded model.

- `POST /v1/models/{id}/project`: a mesh at the model's input resolution (multipart `file`, any
  format the datasets take, or JSON `{"vertices"}`) -> (alpha, rho), the residual W[s, P[s]] and,
  with `return_mesh`, P[s] placed onto the input.
- `POST /v1/models/{id}/reconstruct`: (alpha, rho) -> the mesh, in the model's frame (format by
  `?format=` or Accept, as the mean).
- `POST /v1/models/{id}/edit`: handle vertex ids and positions -> the edited mesh (handles met
  exactly), its projection and (alpha, rho).

The solves run in worker threads, never on the event loop, through the admission of solves
(`admission.py`): past its queue bound a request gets 503 overloaded with Retry-After.
"""

from __future__ import annotations

import shutil
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Header, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from shellpga.api.schemas import (
    EditRequest,
    EditResult,
    MeshFormat,
    ProjectionResult,
    ProjectRequest,
    ReconstructRequest,
    Scope,
)
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from ..deps import Services, get_services
from ..errors import BadRequest, InvalidInput, problem_responses
from ..ids import ModelRef
from ..meshes import MESH_CONTENT, mesh_response, negotiate, read_mesh_uploads, rows_array
from ..operations import check_connectivity, edit_shape, project_vertices, reconstruct_shape
from ..registry import Entry
from ..security import require

router = APIRouter(prefix="/v1/models", tags=["projection"])

_PROJECT_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": ProjectRequest.model_json_schema()},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {
                            "type": "string",
                            "format": "binary",
                            "description": "a mesh file (PLY, OBJ, OFF, STL, .gz, or .npz)",
                        },
                        "return_mesh": {"type": "boolean"},
                    },
                }
            },
        },
    }
}


async def _read_shape(request: Request, services: Services, entry: Entry):
    """(vertices (M, 3), return_mesh) from a multipart upload or a JSON body."""
    ctype = request.headers.get("content-type", "").lower()
    if ctype.startswith("multipart/form-data"):
        form = await request.form()
        upload = form.get("file")
        if not isinstance(upload, UploadFile):
            raise InvalidInput("no mesh: send it as the multipart field 'file' (or JSON vertices)")
        flag = str(form.get("return_mesh", "false")).strip().lower()
        if flag not in ("true", "false", "1", "0", "yes", "no", "on", "off", ""):
            raise InvalidInput(f"return_mesh must be true or false, got {flag[:20]!r}")
        tmp = services.store.temp_dir()
        try:
            shapes, faces, names = await run_in_threadpool(
                read_mesh_uploads,
                [(upload.filename, upload.file)],
                tmp,
                max_meshes=1,
                max_bytes=services.settings.decompressed_limit,
            )
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        if shapes.shape[0] != 1:
            raise InvalidInput(f"{names[0]}: holds {shapes.shape[0]} shapes; send one mesh")
        check_connectivity(entry, shapes[0], faces, names[0])
        return shapes[0], flag in ("true", "1", "yes", "on")
    if ctype.startswith("application/json") or not ctype:
        body = await request.body()
        try:
            req = ProjectRequest.model_validate_json(body or b"null")
        except ValidationError as exc:
            raise RequestValidationError(
                [{**e, "loc": ("body", *e.get("loc", ()))} for e in exc.errors()]
            ) from None
        x = rows_array(req.vertices, "vertices")
        check_connectivity(entry, x, None, "the mesh")
        return x, req.return_mesh
    raise BadRequest(
        f"unsupported content type {ctype[:80]!r}: send multipart/form-data with a 'file', or "
        "application/json with 'vertices'"
    )


@router.post(
    "/{model_id}/project",
    response_model=ProjectionResult,
    dependencies=[Depends(require(Scope.fit))],
    responses=problem_responses(400, 401, 403, 404, 409, 413, 422, 503, 507),
    openapi_extra=_PROJECT_BODY,
    summary="Project a mesh onto the model: (alpha, rho) and the residual",
    description="The mesh (at the model's input resolution, its connectivity) as the multipart "
    "field `file` (PLY, OBJ, OFF, STL, .gz, or an .npz of vertices and faces) or JSON "
    '`{"vertices": [[x, y, z], ...]}`. `return_mesh` (query, form field or JSON) adds P[s] '
    "placed onto the input; `rigid` maps the model-frame reconstruction onto the input; "
    "`metric=vertex` (query) minimises the vertex distance instead of W.",
)
async def project_mesh(
    model_id: ModelRef,
    request: Request,
    return_mesh: Annotated[bool | None, Query(description="also send the projected mesh")] = None,
    metric: Annotated[
        Literal["energy", "vertex"],
        Query(
            description="what the local projection minimises: energy (W, the paper's) or vertex "
            "(the vertex distance after rigid alignment: closer in vertex terms, more elastic "
            "energy)"
        ),
    ] = "energy",
    services: Services = Depends(get_services),
) -> ProjectionResult:
    entry = services.registry.entry(model_id)
    vertices, body_flag = await _read_shape(request, services, entry)
    want_mesh = body_flag if return_mesh is None else return_mesh
    return await run_in_threadpool(project_vertices, services, entry, vertices, want_mesh, metric)


@router.post(
    "/{model_id}/reconstruct",
    response_class=Response,
    dependencies=[Depends(require(Scope.fit))],
    responses={200: MESH_CONTENT, **problem_responses(401, 403, 404, 406, 409, 413, 422, 503)},
    summary="The mesh named by (alpha, rho)",
    description="In the model's frame; `level` full (default: the input mesh), coarse or fine. "
    "The format by `?format=` or the Accept header, as for the mean.",
)
def reconstruct_mesh(
    model_id: ModelRef,
    body: ReconstructRequest,
    format: Annotated[MeshFormat | None, Query(description="default: by Accept, else ply")] = None,
    accept: Annotated[str | None, Header()] = None,
    services: Services = Depends(get_services),
) -> Response:
    fmt = negotiate(format, accept)
    entry = services.registry.entry(model_id)
    shape, faces = reconstruct_shape(services, entry, body.alpha, body.rho, body.level)
    return mesh_response(shape, faces, fmt, f"{entry.name}-reconstruction")


@router.post(
    "/{model_id}/edit",
    response_model=EditResult,
    dependencies=[Depends(require(Scope.fit))],
    responses=problem_responses(401, 403, 404, 409, 413, 422, 503),
    summary="Edit with handles: the shape nearest the model that meets them (eq. 21)",
    description="`handle_ids` index the model's input vertices (at least 3, not on one line); "
    "`handle_positions` are where they go. Returns the edited mesh, its projection P[s] placed "
    "onto it, and (alpha, rho).",
)
def edit_mesh(
    model_id: ModelRef, body: EditRequest, services: Services = Depends(get_services)
) -> EditResult:
    entry = services.registry.entry(model_id)
    positions = rows_array(body.handle_positions, "handle_positions")
    return edit_shape(services, entry, body.handle_ids, positions, body.level)
