"""Training datasets: meshes of one connectivity, validated on upload, stored as .npz beside their
row in the datasets table (the file and the row in step)."""

from __future__ import annotations

import shutil

from sqlalchemy import select

from .db import DatasetRow, utcnow
from .deps import Services
from .errors import Conflict
from .meshes import read_mesh_uploads
from .operations import dataset_row
from .store import new_id


def create_dataset(services: Services, uploads, name: str | None) -> DatasetRow:
    """A new dataset from uploaded mesh files [(file name, file)], validated (one connectivity,
    finite, manifold, no degenerate faces) and stored; named after its first file by default."""
    settings = services.settings
    tmp = services.store.temp_dir()
    try:
        shapes, faces, labels = read_mesh_uploads(
            uploads,
            tmp,
            max_meshes=settings.max_dataset_meshes,
            max_bytes=settings.decompressed_limit,
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    dataset_id = new_id()
    size, sha = services.store.put_dataset(dataset_id, shapes, faces, labels)
    if not name:
        first = labels[0].split("[")[0]
        stem = first.split(".")[0] if "." in first else first
        name = (stem or "dataset")[:64]
    row = DatasetRow(
        id=dataset_id,
        name=name,
        n=int(shapes.shape[0]),
        vertices=int(shapes.shape[1]),
        faces=int(faces.shape[0]),
        files=labels,
        source="upload",
        bytes=size,
        sha256=sha,
        created=utcnow(),
    )
    try:
        with services.db.session() as s:
            s.add(row)
            s.commit()
    except BaseException:
        services.store.delete_dataset(dataset_id)  # no file without its row (a locked database)
        raise
    return row


def dataset_rows(services: Services) -> list[DatasetRow]:
    """Every dataset's row, oldest first."""
    with services.db.session() as s:
        return list(s.scalars(select(DatasetRow).order_by(DatasetRow.created)).all())


def remove_dataset(services: Services, ref: str) -> None:
    """Delete a dataset (id or unique name) and its file; refused while a job uses it. Models
    built from it stay."""
    dataset_id = dataset_row(services, ref).id
    active = services.jobs.active(dataset_id=dataset_id)
    if active:
        raise Conflict(
            f"dataset {dataset_id} is used by job {active[0]}, still queued or running; cancel "
            "it first"
        )
    services.store.delete_dataset(dataset_id)
    with services.db.session() as s:
        row = s.get(DatasetRow, dataset_id)
        if row is not None:
            s.delete(row)
            s.commit()
