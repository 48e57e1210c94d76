"""The model catalog: store file + models row + registry entry, kept in step.

- `register_model` stores a model (content-addressed file), records its row and loads it into
  the registry; storing the same model twice changes nothing (same digest, first row kept).
- `load_models` runs at start: every row whose file is present and intact is loaded; a row
  without its file is dropped; a file without a row (a crash between writing it and recording
  it) is adopted as source "recovered"; a damaged file is moved aside to models/damaged/, and
  `/readyz` reports every file there (status degraded) until an operator removes it; a file
  filed under an earlier digest scheme is renamed to its digest now, and its row, jobs, fit
  sessions and build results follow (`_rekey_model`).
- `delete_model` removes the file first, then the row, so a crash in between cannot bring a
  deleted model back at the next start.
"""

from __future__ import annotations

import logging
import math
import os
import shutil

from shellpga.core import (
    FORMAT_VERSION,
    BuildReport,
    ModelSpace,
    ShapeModel,
    load_model,
    model_digest,
)
from shellpga.core.errors import ModelFileError, ShellPGAError
from sqlalchemy import func, select, update

from .db import FitSessionRow, JobRow, ModelRow, utcnow
from .errors import Conflict
from .store import spool_upload

log = logging.getLogger("shellpga.service")


def _finite(value):
    """JSON-safe copy: NaN and inf become None (a JSON response cannot carry them)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def describe(model: ShapeModel) -> dict:
    """The metadata fields of `api.schemas.ModelInfo` that come from the model itself."""
    report = BuildReport.of(model)
    energy = {k: float(model.energy_params.get(k, float("nan"))) for k in ("mu", "lam", "eta")}
    # models built before the energy had a unit of length are in their meshes' units
    energy["length_scale"] = float(model.energy_params.get("length_scale", 1.0))
    return _finite(
        {
            "faces": int(model.faces.shape[0]),
            "coarse_faces": int(model.coarse_faces.shape[0]),
            "eigenvalues": [float(v) for v in model.eigenvalues],
            "compactness": [float(c) for c in model.compactness],
            "energy_params": energy,
            "parameters": {
                "K": int(model.K),
                "J": int(model.J),
                "coarse_vertices_target": report.coarse_vertices_target,
                "fine_relaxation": report.fine_relaxation,
                "modes_by": report.modes_by,
                "tolerance": report.tolerance,
                **energy,
            },
            "stats": dict(model.stats),
            "format_version": FORMAT_VERSION,
        }
    )


def model_summary(row: ModelRow) -> dict:
    return {
        "id": row.id,
        "name": row.name,
        "n": row.n,
        "vertices": row.vertices,
        "coarse_vertices": row.coarse_vertices,
        "K": row.K,
        "J": row.J,
        "source": row.source,
        "dataset_id": row.dataset_id,
        "job_id": row.job_id,
        "bytes": row.bytes,
        "created": row.created,
    }


def model_info(row: ModelRow) -> dict:
    return {**model_summary(row), **row.info}


def _row(model: ShapeModel, digest: str, size: int, source: str, dataset_id, job_id) -> ModelRow:
    return ModelRow(
        id=digest,
        name=str(model.name),
        n=model.n,
        vertices=model.vertices,
        coarse_vertices=model.coarse_vertices,
        K=int(model.K),
        J=model.J,
        source=source,
        dataset_id=dataset_id,
        job_id=job_id,
        bytes=size,
        info=describe(model),
        created=utcnow(),
    )


def record_model(
    services,
    model: ShapeModel,
    digest: str,
    size: int,
    *,
    source: str,
    dataset_id=None,
    job_id=None,
) -> ModelRow:
    """Insert the row (unless the model is known) and load the model into the registry."""
    with services.db.session() as s:
        row = s.get(ModelRow, digest)
        if row is None:
            row = _row(model, digest, size, source, dataset_id, job_id)
            s.add(row)
            s.commit()
    if digest not in services.registry:
        services.registry.add(digest, model)
    services.metrics.models_loaded.set(len(services.registry))
    return row


def register_model(services, model: ShapeModel, *, source: str, dataset_id=None, job_id=None):
    """Store, record and load a model; returns its row."""
    digest, size = services.store.put_model(model)
    return record_model(
        services, model, digest, size, source=source, dataset_id=dataset_id, job_id=job_id
    )


def _quarantine(services, digest: str, reason: str) -> str:
    """Move a damaged model file to models/damaged/; returns the reason, logged."""
    path = services.store.model_path(digest)
    damaged = services.store.models_dir / "damaged"
    damaged.mkdir(exist_ok=True)
    try:
        os.replace(path, damaged / path.name)
    except FileNotFoundError:
        pass
    log.error("model %s: %s; file moved to %s", digest, reason, damaged)
    return reason


#: The reason given for a file found in models/damaged/ that an earlier start moved there.
EARLIER_QUARANTINE = "moved aside at an earlier start"


def quarantined_models(store, reasons: dict[str, str]) -> list[dict]:
    """Every file in models/damaged/ as {"id", "file", "reason"} (`reasons` by id: this start's),
    sorted by id: what `/readyz` reports until an operator removes them."""
    damaged = store.models_dir / "damaged"
    files = sorted(damaged.glob("*.spga")) if damaged.is_dir() else []
    return [
        {"id": f.stem, "file": str(f), "reason": reasons.get(f.stem, EARLIER_QUARANTINE)}
        for f in files
    ]


def load_models(services) -> dict[str, int]:
    """Fill the registry from the store and the models table (see the module docstring); sets
    `services.quarantined` (`quarantined_models`)."""
    summary = {"loaded": 0, "dropped": 0, "recovered": 0, "damaged": 0, "renamed": 0}
    reasons: dict[str, str] = {}
    on_disk = set(services.store.model_digests())
    with services.db.session() as s:
        rows = {r.id: r for r in s.scalars(select(ModelRow))}
        for digest, row in rows.items():
            if digest not in on_disk:
                log.warning(
                    "model %s (%s): file missing from the store; row dropped", digest, row.name
                )
                s.delete(row)
                summary["dropped"] += 1
        s.commit()
    for digest in sorted(on_disk):
        try:
            model = services.store.load_model(digest)
            ModelSpace(model)  # usable (J >= 1)
            current = model_digest(model)
            if current != digest:  # filed by an earlier digest scheme (one that covered stats)
                _rekey_model(services, digest, current)
                if digest in rows:
                    rows[current] = rows.pop(digest)
                summary["renamed"] += 1
                digest = current
            if digest in services.registry:  # both names were on disk (a crash mid-rename)
                continue
        except (ShellPGAError, OSError) as exc:
            reasons[digest] = _quarantine(services, digest, f"cannot be loaded ({exc})")
            with services.db.session() as s:
                row = s.get(ModelRow, digest)
                if row is not None:
                    s.delete(row)
                    s.commit()
            summary["damaged"] += 1
            continue
        if digest in rows:
            services.registry.add(digest, model)
            summary["loaded"] += 1
        else:
            size = services.store.model_path(digest).stat().st_size
            record_model(services, model, digest, size, source="recovered")
            summary["recovered"] += 1
    services.metrics.models_loaded.set(len(services.registry))
    services.quarantined = quarantined_models(services.store, reasons)
    log.info("models at start: %s", summary)
    return summary


def _rekey_model(services, old: str, new: str) -> None:
    """Move the model `old` (an intact file whose digest is now `new`) to its new id: its row,
    the jobs and fit sessions that name it and the build results that return it follow, in one
    transaction, before the old file goes (`Store.rename_model`). Where a model with id `new` is
    recorded already (the same content built twice), the old row goes and its references move.
    The new file name exists before the rows move and the old one goes after, so a crash at any
    point leaves what the next start completes."""
    services.store.link_model(old, new)
    with services.db.session() as s:
        old_row, new_row = s.get(ModelRow, old), s.get(ModelRow, new)
        if old_row is not None and new_row is None:
            s.execute(update(ModelRow).where(ModelRow.id == old).values(id=new))
        elif old_row is not None:
            s.delete(old_row)
        s.execute(update(JobRow).where(JobRow.model_id == old).values(model_id=new))
        s.execute(update(FitSessionRow).where(FitSessionRow.model_id == old).values(model_id=new))
        for job in s.scalars(select(JobRow).where(JobRow.result.is_not(None))):
            if isinstance(job.result, dict) and job.result.get("model_id") == old:
                job.result = {**job.result, "model_id": new}
        s.commit()
    services.store.delete_model(old)
    log.warning("model %s: renamed to %s (this release's digest leaves out build stats)", old, new)


def delete_model(services, digest: str) -> None:
    services.registry.remove(digest)
    services.store.delete_model(digest)
    with services.db.session() as s:
        row = s.get(ModelRow, digest)
        if row is not None:
            s.delete(row)
            s.commit()
    services.metrics.models_loaded.set(len(services.registry))


def adopt_model_upload(services, upload, name: str) -> ModelRow:
    """An uploaded model file (`upload`, file name `name`) read back completely (format
    version, every checksum; J >= 1), stored under its content digest and recorded."""
    tmp = services.store.temp_dir()
    try:
        path = tmp / "upload.spga"
        spool_upload(upload, path)
        try:
            model = load_model(path)
            ModelSpace(model)  # J >= 1: usable for projection and fitting
        except ModelFileError as exc:
            raise type(exc)(str(exc).replace(str(path), name)) from None
        digest = model_digest(model)
        size = services.store.adopt_model_file(path, digest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return record_model(services, model, digest, size, source="upload")


def remove_model_checked(services, ref: str, force: bool) -> None:
    """Delete a model (id or unique name); refused while fit sessions refer to it, unless
    `force`."""
    digest = services.registry.resolve(ref)
    with services.db.session() as s:
        sessions = s.scalar(
            select(func.count()).select_from(FitSessionRow).where(FitSessionRow.model_id == digest)
        )
    if sessions and not force:
        raise Conflict(
            f"model {digest} has {sessions} fit session(s); delete them first or pass force=true"
        )
    delete_model(services, digest)
