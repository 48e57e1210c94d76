"""Models: build (as a job), list, metadata, mean and principal-geodesic samples as meshes, the
.spga file down and up, delete.

`{model_id}` is the model's digest, or the name of exactly one model (`registry.resolve`).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, File, Header, Query, Response, UploadFile
from fastapi.responses import FileResponse, JSONResponse
from shellpga.api.schemas import (
    BuildRequest,
    JobAccepted,
    MeshFormat,
    ModelInfo,
    ModelList,
    ModelSummary,
    Scope,
)
from starlette.exceptions import HTTPException as StarletteHTTPException

from .. import builds
from ..catalog import adopt_model_upload, model_info, model_summary, remove_model_checked
from ..deps import Services, get_services
from ..errors import NotFound, problem_responses
from ..ids import ModelRef
from ..meshes import MESH_CONTENT, mesh_response, negotiate, safe_name
from ..operations import dataset_row, model_rows, variation_shape
from ..operations import model_entry as _entry
from ..operations import model_row as _row
from ..security import require

router = APIRouter(prefix="/v1/models", tags=["models"])

MODEL_MEDIA_TYPE = "application/vnd.shellpga.model+zip"


@router.post(
    "",
    status_code=202,
    response_model=JobAccepted,
    dependencies=[Depends(require(Scope.admin))],
    responses=problem_responses(401, 403, 404, 413, 422),
    summary="Build a model from a dataset (a background job)",
    description="Checks the parameters, then queues a build job and answers at once; follow it "
    "at `href` (poll) or `events` (Server-Sent Events). The job's `model_id` names the model.",
)
def build(request: BuildRequest, services: Services = Depends(get_services)) -> JSONResponse:
    dataset = dataset_row(services, request.dataset_id)
    params = builds.validate_build(request, dataset)
    info = services.jobs.submit(builds.KIND, params, dataset_id=dataset.id)
    href = f"/v1/jobs/{info['id']}"
    body = JobAccepted(job_id=info["id"], state=info["state"], href=href, events=f"{href}/events")
    return JSONResponse(body.model_dump(mode="json"), status_code=202, headers={"Location": href})


@router.get(
    "",
    response_model=ModelList,
    dependencies=[Depends(require(Scope.read))],
    responses=problem_responses(401, 403),
    summary="List models",
)
def list_models(services: Services = Depends(get_services)) -> ModelList:
    return ModelList(models=[ModelSummary(**model_summary(r)) for r in model_rows(services)])


@router.post(
    "/upload",
    status_code=201,
    response_model=ModelInfo,
    dependencies=[Depends(require(Scope.admin))],
    responses=problem_responses(401, 403, 413, 422, 507),
    summary="Upload a model file (.spga)",
    description="The file is read back completely (`shellpga.core.load_model`: format version, "
    "every checksum) before it is stored; its id is its content digest, so uploading a model "
    "the server has changes nothing.",
)
def upload_model(
    file: Annotated[UploadFile, File(description="a .spga model file")],
    services: Services = Depends(get_services),
) -> ModelInfo:
    row = adopt_model_upload(services, file.file, safe_name(file.filename, "model.spga"))
    return ModelInfo(**model_info(row))


@router.api_route(
    "/upload",
    methods=["GET", "DELETE"],
    include_in_schema=False,
    dependencies=[Depends(require(Scope.read))],  # authenticated first, as every route
)
def upload_takes_post_only():
    """`/v1/models/upload` takes POST only. Without this route a GET or DELETE there would reach
    `/{model_id}` as a model named "upload"; its 405 says Allow: POST (`errors.allowed_methods`
    reads the document, where this route is not)."""
    raise StarletteHTTPException(405)


@router.get(
    "/{model_id}",
    response_model=ModelInfo,
    dependencies=[Depends(require(Scope.read))],
    responses=problem_responses(401, 403, 404, 409, 422),
    summary="A model's metadata",
)
def get_model(model_id: ModelRef, services: Services = Depends(get_services)) -> ModelInfo:
    return ModelInfo(**model_info(_row(services, model_id)))


@router.delete(
    "/{model_id}",
    status_code=204,
    response_class=Response,
    dependencies=[Depends(require(Scope.admin))],
    responses=problem_responses(401, 403, 404, 409, 422),
    summary="Delete a model",
    description="Refused (409) while fit sessions refer to the model, unless `force` is set.",
)
def remove_model(
    model_id: ModelRef,
    force: bool = False,
    services: Services = Depends(get_services),
) -> Response:
    remove_model_checked(services, model_id, force)
    return Response(status_code=204)


@router.get(
    "/{model_id}/mean",
    response_class=Response,
    dependencies=[Depends(require(Scope.read))],
    responses={200: MESH_CONTENT, **problem_responses(401, 403, 404, 406, 409, 422)},
    summary="The model's mean shape as a mesh",
)
def get_mean(
    model_id: ModelRef,
    format: Annotated[MeshFormat | None, Query(description="default: by Accept, else ply")] = None,
    accept: Annotated[str | None, Header()] = None,
    services: Services = Depends(get_services),
) -> Response:
    fmt = negotiate(format, accept)
    entry = _entry(services, model_id)
    return mesh_response(entry.model.mean, entry.model.faces, fmt, f"{entry.name}-mean")


@router.get(
    "/{model_id}/variations/{j}",
    response_class=Response,
    dependencies=[Depends(require(Scope.read))],
    responses={200: MESH_CONTENT, **problem_responses(401, 403, 404, 406, 409, 422, 503)},
    summary="A shape on the j-th principal geodesic",
    description="t = 1: the principal variation p_j; t = -1: its reflection p_-j; t = 0: the "
    "mean; between nodes by eq. 24, beyond by geodesic shooting (solved on the coarse mesh and "
    "prolonged).",
)
def get_variation(
    model_id: ModelRef,
    j: int,
    t: Annotated[float, Query(ge=-10.0, le=10.0, allow_inf_nan=False)] = 1.0,
    format: Annotated[MeshFormat | None, Query(description="default: by Accept, else ply")] = None,
    accept: Annotated[str | None, Header()] = None,
    services: Services = Depends(get_services),
) -> Response:
    fmt = negotiate(format, accept)
    entry = _entry(services, model_id)
    shape = variation_shape(services, entry, j, t)
    return mesh_response(shape, entry.model.faces, fmt, f"{entry.name}-p{j}-t{t:g}")


@router.get(
    "/{model_id}/file",
    response_class=FileResponse,
    dependencies=[Depends(require(Scope.read))],
    responses={
        200: {"content": {MODEL_MEDIA_TYPE: {}}, "description": "The .spga model file"},
        **problem_responses(401, 403, 404, 409, 422),
    },
    summary="Download the model file (.spga)",
)
def get_model_file(model_id: ModelRef, services: Services = Depends(get_services)) -> FileResponse:
    entry = _entry(services, model_id)
    path = services.store.model_path(entry.id)
    if not path.exists():
        raise NotFound(f"model {entry.id}: its file is missing from the store")
    return FileResponse(
        path,
        media_type=MODEL_MEDIA_TYPE,
        filename=f"{safe_name(entry.name, 'model')}.spga",
        headers={"ETag": f'"{entry.id}"'},
    )
