"""The model catalog: store file + models row + registry entry, kept in step.

- `register_model` stores a model (content-addressed file), records its row and loads it into
  the registry; storing the same model twice changes nothing (same digest, first row kept).
- `load_models` runs at start: every row whose file is present and intact is loaded; a row
  without its file is dropped; a file without a row (a crash between writing it and recording
  it) is adopted as source "recovered"; a damaged file is moved aside to models/damaged/, and
  `/readyz` reports every file there (status degraded) until an operator removes it.
- `delete_model` removes the file first, then the row, so a crash in between cannot bring a
  deleted model back at the next start.
"""

from __future__ import annotations

import logging
import math
import os

from shellpga.core import FORMAT_VERSION, ModelSpace, ShapeModel, model_digest
from shellpga.core.errors import ShellPGAError
from sqlalchemy import select

from .db import ModelRow, utcnow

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
    stats = dict(model.stats)
    decimation = stats.get("decimation") if isinstance(stats.get("decimation"), dict) else {}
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
                "coarse_vertices_target": decimation.get("target"),
                "fine_relaxation": stats.get("fine_relaxation"),
                "modes_by": stats.get("modes_by", "energy"),
                "tolerance": stats.get("tolerance"),
                **energy,
            },
            "stats": stats,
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
    summary = {"loaded": 0, "dropped": 0, "recovered": 0, "damaged": 0}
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
            if model_digest(model) != digest:
                raise ShellPGAError("its content digest does not match its file name")
            ModelSpace(model)  # usable (J >= 1)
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


def delete_model(services, digest: str) -> None:
    services.registry.remove(digest)
    services.store.delete_model(digest)
    with services.db.session() as s:
        row = s.get(ModelRow, digest)
        if row is not None:
            s.delete(row)
            s.commit()
    services.metrics.models_loaded.set(len(services.registry))
