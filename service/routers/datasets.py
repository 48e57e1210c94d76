"""Datasets: training meshes of one connectivity, validated on upload, stored as .npz."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, File, Form, Header, Query, Response, UploadFile
from shellpga.api.schemas import NAME_PATTERN, DatasetInfo, DatasetList, MeshFormat, Scope

from ..datasets import create_dataset, dataset_rows, remove_dataset
from ..db import DatasetRow
from ..deps import Services, get_services
from ..errors import NotFound, problem_responses
from ..ids import DatasetRef
from ..meshes import MESH_CONTENT, mesh_response, negotiate
from ..operations import dataset_row
from ..security import require

router = APIRouter(prefix="/v1/datasets", tags=["datasets"])


def dataset_info(row: DatasetRow) -> DatasetInfo:
    return DatasetInfo(
        id=row.id,
        name=row.name,
        n=row.n,
        vertices=row.vertices,
        faces=row.faces,
        files=list(row.files or []),
        source=row.source,
        bytes=row.bytes,
        created=row.created,
    )


@router.post(
    "",
    status_code=201,
    response_model=DatasetInfo,
    dependencies=[Depends(require(Scope.admin))],
    responses=problem_responses(401, 403, 413, 422, 503, 507),
    summary="Upload training meshes (one connectivity)",
    description="Multipart field `files`: one or more mesh files (PLY, OBJ, OFF, STL, optionally "
    ".gz; the format from the file name) sharing one connectivity, or a single .npz with "
    "`vertices` (n, M, 3) and `faces` (F, 3). Validated: same connectivity, finite coordinates, "
    "manifold, no degenerate faces.",
)
def upload_dataset(
    files: Annotated[
        list[UploadFile],
        File(description="mesh files, or one .npz", json_schema_extra={"minItems": 1}),
    ],
    name: Annotated[str | None, Form(pattern=NAME_PATTERN)] = None,
    services: Services = Depends(get_services),
) -> DatasetInfo:
    row = create_dataset(services, [(f.filename, f.file) for f in files], name)
    return dataset_info(row)


@router.get(
    "",
    response_model=DatasetList,
    dependencies=[Depends(require(Scope.read))],
    responses=problem_responses(401, 403),
    summary="List datasets",
)
def list_datasets(services: Services = Depends(get_services)) -> DatasetList:
    return DatasetList(datasets=[dataset_info(r) for r in dataset_rows(services)])


@router.get(
    "/{dataset_id}",
    response_model=DatasetInfo,
    dependencies=[Depends(require(Scope.read))],
    responses=problem_responses(401, 403, 404, 409, 422),
    summary="A dataset's metadata (by id or unique name)",
)
def get_dataset(dataset_id: DatasetRef, services: Services = Depends(get_services)) -> DatasetInfo:
    return dataset_info(dataset_row(services, dataset_id))


@router.get(
    "/{dataset_id}/meshes/{index}",
    dependencies=[Depends(require(Scope.read))],
    response_class=Response,
    responses={200: MESH_CONTENT, **problem_responses(401, 403, 404, 406, 409, 422)},
    summary="One mesh of a dataset (by id or unique name; index from 0)",
)
def get_dataset_mesh(
    dataset_id: DatasetRef,
    index: int,
    format: Annotated[MeshFormat | None, Query(description="default: by Accept, else ply")] = None,
    accept: Annotated[str | None, Header()] = None,
    services: Services = Depends(get_services),
) -> Response:
    row = dataset_row(services, dataset_id)
    if not 0 <= index < row.n:
        raise NotFound(f"dataset {row.id} has meshes 0..{row.n - 1}, not {index}")
    fmt = negotiate(format, accept)
    shapes, faces = services.store.load_dataset(row.id)
    return mesh_response(shapes[index], faces, fmt, f"{row.name}-{index}")


@router.delete(
    "/{dataset_id}",
    status_code=204,
    response_class=Response,
    dependencies=[Depends(require(Scope.admin))],
    responses=problem_responses(401, 403, 404, 409, 422),
    summary="Delete a dataset (models built from it stay)",
)
def delete_dataset(dataset_id: DatasetRef, services: Services = Depends(get_services)) -> Response:
    remove_dataset(services, dataset_id)
    return Response(status_code=204)
