r"""The versioned model file `.spga`: one `ShapeModel` in one self-checking file.

Layout (format version 1). A zip archive, entries stored uncompressed (so `numpy.load` reads it as
an `.npz`):

  metadata.json            UTF-8 JSON, see below
  <field>.npy              one per array field of `ShapeModel` (faces, mean, ...)
  prolongation/<key>.npy   one per entry of `ShapeModel.prolongation`, in dict order

and the archive comment `shellpga-sha256:<64 hex>`, the SHA-256 of every byte of the file before
those 64 hex digits: it catches damage the per-entry checks cannot see (zip headers).

metadata.json holds `format` ("shellpga-model"), `format_version`, `shellpga_version` (of the
writer), `created` (UTC, ISO 8601), `name`, `K`, `energy_params`, `stats`, `arrays` (entry name ->
`field`, `key` (prolongation key or null), `shape`, `dtype`, `sha256` of the array's C-order bytes)
and `content_sha256`, the metadata's checksum: the SHA-256 of a canonical JSON of name, K,
energy_params, stats and the `arrays` table.

The model digest (`model_digest`, the service's model id) is the SHA-256 of a canonical JSON of
name, K, energy_params and the `arrays` table: the model's content and what it is called, not
how long its build took or what its solver reported (`stats`), nor the writer version or creation
time. Two builds of the same data with the same settings and the same result share it. It is
computed from the metadata (the arrays enter through their checksums), so it is not stored.

`energy_params` and `stats` are stored as JSON: numpy scalars and arrays become Python numbers and
lists, tuples become lists, non-string keys become strings; a loaded model holds the JSON values.
Index arrays (faces, coarse_faces, kept) are written as int64; other arrays keep their dtype. Arrays
are never pickled: object dtypes are refused on save, and loading never unpickles.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import functools
import hashlib
import json
import os
import re
import zipfile
from pathlib import Path

import numpy as np

from ..errors import ModelFileError, ModelVersionError
from ..io.safe_files import read_npy, write_atomically
from ..io.zip_container import (
    ZIP_DATE,
    array_sha256,
    corrupted,
    describe,
    json_default,
    read_entry,
    shellpga_version,
)
from .model import FORMAT_VERSION, ShapeModel

#: Value of `format` in metadata.json.
FORMAT_NAME = "shellpga-model"
#: Conventional suffix of a model file (not enforced).
MODEL_SUFFIX = ".spga"

_METADATA = "metadata.json"
_PROLONGATION = "prolongation/"
_DIGEST_SCHEME = "shellpga-model-digest/1"
_TRAILER_PREFIX = b"shellpga-sha256:"
_TRAILER_HEX = 64
# Far above any real stats dict; guards against a forged entry size making us read gigabytes.
_MAX_METADATA_BYTES = 64 << 20
# Fixed entry timestamps: the file's bytes then depend on the model and `created` only.
_INDEX_FIELDS = ("faces", "coarse_faces", "kept")
# Plain numeric dtypes only: their .npy headers are always format 1.0/2.0, and never need pickle.
_DTYPE_KINDS = "biufc"
# The metadata fields its checksum covers (creation time and writer version are not content).
_DIGESTED = ("name", "K", "energy_params", "stats", "arrays")
# The fields the model digest covers: not stats (build timings, solver reports).
_IDENTITY_SCHEME = "shellpga-model-id/2"
_IDENTIFIED = ("name", "K", "energy_params", "arrays")
_SCALAR_FIELDS = ("energy_params", "K", "name", "stats", "prolongation")
_ARRAY_FIELDS = tuple(
    f.name for f in dataclasses.fields(ShapeModel) if f.name not in _SCALAR_FIELDS
)
_KEY_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*")

__all__ = [
    "FORMAT_NAME",
    "MODEL_SUFFIX",
    "earlier_model_digest",
    "load_model",
    "model_digest",
    "read_model_metadata",
    "save_model",
]


# --- encoding ---------------------------------------------------------------------------------


def _to_json(value, what: str):
    """`value` as it comes back from JSON (the form stored, digested and loaded)."""
    try:
        return json.loads(json.dumps(value, default=json_default))
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"cannot write model: {what} is not JSON-serialisable: {exc}") from exc


def _canonical(value) -> bytes:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()


def _content_digest(fields: dict) -> str:
    """The metadata checksum `content_sha256`."""
    content = {"digest": _DIGEST_SCHEME, **{k: fields[k] for k in _DIGESTED}}
    return hashlib.sha256(_canonical(content)).hexdigest()


def _identity_digest(fields: dict) -> str:
    """The model digest: over `_IDENTIFIED` of the metadata fields."""
    content = {"digest": _IDENTITY_SCHEME, **{k: fields[k] for k in _IDENTIFIED}}
    return hashlib.sha256(_canonical(content)).hexdigest()


def _prepare(model: ShapeModel) -> tuple[dict, dict[str, np.ndarray]]:
    """The digested metadata fields and the arrays by entry name, validated for writing."""
    if not isinstance(model, ShapeModel):
        raise TypeError(f"expected a ShapeModel, got {type(model).__name__}")
    arrays: dict[str, np.ndarray] = {}
    table: dict[str, dict] = {}

    def add(entry: str, field: str, key, value) -> None:
        a = np.asarray(value)
        label = f"prolongation[{key!r}]" if key is not None else field
        if a.dtype.kind not in _DTYPE_KINDS or a.dtype.hasobject:
            raise ModelFileError(
                f"cannot write model: {label} has dtype {a.dtype}; only bool and numeric arrays "
                "are stored (never pickled)"
            )
        if field in _INDEX_FIELDS:
            if a.dtype.kind not in "iu":
                raise ModelFileError(
                    f"cannot write model: {label} has dtype {a.dtype}, not integer"
                )
            if a.dtype == np.uint64 and a.size and a.max() > np.iinfo(np.int64).max:
                raise ModelFileError(f"cannot write model: {label} has indices beyond int64")
            a = a.astype(np.int64, copy=False)
        a = np.ascontiguousarray(a)
        arrays[entry] = a
        table[entry] = {
            "field": field,
            "key": key,
            "shape": list(a.shape),
            "dtype": a.dtype.str,
            "sha256": array_sha256(a),
        }

    for field in _ARRAY_FIELDS:
        add(f"{field}.npy", field, None, getattr(model, field))
    for key, value in dict(model.prolongation).items():
        if not isinstance(key, str) or not _KEY_RE.fullmatch(key):
            raise ModelFileError(
                f"cannot write model: prolongation key {key!r} is not a plain name "
                "(letters, digits, '_', '.', '-')"
            )
        add(f"{_PROLONGATION}{key}.npy", "prolongation", key, value)

    if isinstance(model.K, bool) or not isinstance(model.K, int | np.integer):
        raise ModelFileError(f"cannot write model: K must be an integer, got {model.K!r}")
    fields = {
        "name": str(model.name),
        "K": int(model.K),
        "energy_params": _to_json(dict(model.energy_params), "energy_params"),
        "stats": _to_json(dict(model.stats), "stats"),
        "arrays": table,
    }
    return fields, arrays


def earlier_model_digest(model: ShapeModel) -> str:
    """The digest releases before the current scheme gave `model` (name, K, energy_params, stats
    and the arrays: the metadata checksum's fields): what older files, servers and sequences
    call it."""
    fields, _ = _prepare(model)
    return _content_digest(fields)


def model_digest(model: ShapeModel) -> str:
    """The model digest (hex SHA-256) `save_model` returns for `model`, without writing a file:
    its name, K, energy parameters and arrays, not its stats (see the module docstring)."""
    fields, _ = _prepare(model)
    return _identity_digest(fields)


# --- writing ----------------------------------------------------------------------------------


def _write_container(path: Path, metadata: dict, arrays: dict[str, np.ndarray]) -> None:
    """Write the zip atomically (`safe_files.write_atomically`), its trailer digest last."""

    def write(f):
        with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            info = zipfile.ZipInfo(_METADATA, date_time=ZIP_DATE)
            text = json.dumps(metadata, indent=2, ensure_ascii=False) + "\n"
            zf.writestr(info, text.encode("utf-8"))
            for entry, a in arrays.items():
                info = zipfile.ZipInfo(entry, date_time=ZIP_DATE)
                # zipfile cannot switch to zip64 mid-entry; decide from the size up front.
                with zf.open(info, "w", force_zip64=a.nbytes > (1 << 30)) as out:
                    np.lib.format.write_array(out, a, allow_pickle=False)
            # Placeholder of the final length; its digits are filled in once the rest is known.
            zf.comment = _TRAILER_PREFIX + b"0" * _TRAILER_HEX
        f.flush()
        size = f.seek(0, os.SEEK_END)
        f.seek(0)
        digest = _hash_prefix(f, size - _TRAILER_HEX)
        f.seek(size - _TRAILER_HEX)
        f.write(digest.encode("ascii"))

    write_atomically(path, write)


def _hash_prefix(f, length: int) -> str:
    h = hashlib.sha256()
    remaining = length
    while remaining > 0:
        chunk = f.read(min(remaining, 1 << 20))
        if not chunk:
            break
        h.update(chunk)
        remaining -= len(chunk)
    return h.hexdigest()


def save_model(model: ShapeModel, path: str | os.PathLike) -> str:
    """Write `model` to `path` (conventionally `*.spga`) atomically; return the model digest.

    An existing file at `path` is replaced only once the new one is complete and synced; if the
    save fails, it is left as it was. Raises `ModelFileError` for a model that cannot be stored
    (object arrays, non-JSON metadata, prolongation keys that are not plain names), `OSError` for
    I/O failures: `StorageFullError` (an OSError) for a full disk, the old file kept and no
    temporary file left.
    """
    path = Path(path)
    fields, arrays = _prepare(model)
    metadata = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "shellpga_version": shellpga_version(),
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        **fields,
        "content_sha256": _content_digest(fields),
    }
    _write_container(path, metadata, arrays)
    return _identity_digest(fields)


# --- reading ----------------------------------------------------------------------------------


_corrupted = functools.partial(corrupted, kind="model", error=ModelFileError)
_read_entry = functools.partial(read_entry, kind="model", error=ModelFileError, stored_only=True)


def _open_zip(path: Path, f) -> zipfile.ZipFile:
    head = f.read(4)
    f.seek(0)
    try:
        return zipfile.ZipFile(f, "r")
    # Damage surfaces from zipfile's internals as many exception types (struct, Unicode, ...).
    except Exception as exc:
        if head != b"PK\x03\x04":
            raise ModelFileError(f"{path}: not a shellpga model file (not a zip archive)") from exc
        raise _corrupted(path, describe(exc)) from exc


def _read_metadata(path: Path, zf: zipfile.ZipFile) -> dict:
    """metadata.json, checked for format name, version and its own digest."""
    if _METADATA not in zf.namelist():
        raise ModelFileError(f"{path}: not a shellpga model file (no {_METADATA})")
    raw = _read_entry(path, zf, _METADATA, _MAX_METADATA_BYTES)
    try:
        meta = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _corrupted(path, f"{_METADATA} is not valid JSON: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise ModelFileError(
            f"{path}: not a shellpga model file ({_METADATA} lacks the format tag)"
        )
    version = meta.get("format_version")
    if type(version) is not int:
        raise ModelFileError(f"{path}: format_version is {version!r}, not an integer")
    if version != FORMAT_VERSION:
        hint = (
            "written by a newer shellpga; upgrade to read it"
            if version > FORMAT_VERSION
            else "written by an older shellpga; rebuild the model with this release"
        )
        raise ModelVersionError(
            f"{path}: model file has format version {version}; this release "
            f"(shellpga {shellpga_version()}) reads format version {FORMAT_VERSION} ({hint})"
        )
    missing = [k for k in (*_DIGESTED, "content_sha256") if k not in meta]
    if missing:
        raise ModelFileError(f"{path}: {_METADATA} lacks {', '.join(missing)}")
    if not isinstance(meta["arrays"], dict) or not all(
        isinstance(v, dict) for v in meta["arrays"].values()
    ):
        raise ModelFileError(f"{path}: {_METADATA} has a malformed arrays table")
    if _content_digest(meta) != meta["content_sha256"]:
        raise ModelFileError(f"{path}: checksum mismatch in entry {_METADATA!r}")
    return meta


def read_model_metadata(path: str | os.PathLike) -> dict:
    """The metadata.json of a model file (format, version, name, K, arrays table, ...), cheaply.

    Reads only that entry: checks the format, the version (`ModelVersionError`) and the metadata's
    own checksum, but not the arrays; `load_model` checks everything.
    """
    path = Path(path)
    with open(path, "rb") as f, _open_zip(path, f) as zf:
        return _read_metadata(path, zf)


def _read_array(path: Path, zf: zipfile.ZipFile, entry: str, spec: dict) -> np.ndarray:
    try:
        a = read_npy(_read_entry(path, zf, entry), _DTYPE_KINDS)
    except ValueError as exc:
        raise _corrupted(path, f"entry {entry!r}: {describe(exc)}") from exc
    if a.dtype.str != spec.get("dtype") or list(a.shape) != spec.get("shape"):
        raise ModelFileError(
            f"{path}: entry {entry!r} holds {a.dtype.str} {list(a.shape)}, metadata says "
            f"{spec.get('dtype')} {spec.get('shape')}"
        )
    if array_sha256(a) != spec.get("sha256"):
        raise ModelFileError(f"{path}: checksum mismatch in entry {entry!r}")
    return a


def _check_trailer(path: Path, f) -> None:
    size = f.seek(0, os.SEEK_END)
    tail = len(_TRAILER_PREFIX) + _TRAILER_HEX
    if size < tail:
        raise _corrupted(path, "file checksum missing")
    f.seek(size - tail)
    trailer = f.read(tail)
    if not trailer.startswith(_TRAILER_PREFIX):
        raise _corrupted(path, "file checksum missing")
    f.seek(0)
    if _hash_prefix(f, size - _TRAILER_HEX).encode("ascii") != trailer[len(_TRAILER_PREFIX) :]:
        raise ModelFileError(f"{path}: checksum mismatch over the whole file (zip structure)")


def load_model(path: str | os.PathLike) -> ShapeModel:
    """Read a model written by `save_model`, bit for bit.

    Raises `ModelVersionError` for another format version, `ModelFileError` for anything that is
    not an intact shellpga model (not a zip, no metadata, missing or unexpected entries, truncated,
    any checksum mismatch). A missing file raises `FileNotFoundError` (other `OSError`s pass too).
    """
    path = Path(path)
    with open(path, "rb") as f:
        with _open_zip(path, f) as zf:
            meta = _read_metadata(path, zf)
            table = meta["arrays"]
            unexpected = sorted(set(zf.namelist()) - {_METADATA, *table})
            if unexpected:
                raise ModelFileError(f"{path}: unexpected entries {unexpected}")
            values: dict = {}
            prolongation: dict[str, np.ndarray] = {}
            for entry, spec in table.items():
                field, key = spec.get("field"), spec.get("key")
                if field == "prolongation" and isinstance(key, str):
                    if entry != f"{_PROLONGATION}{key}.npy" or key in prolongation:
                        raise ModelFileError(f"{path}: malformed arrays table at {entry!r}")
                    prolongation[key] = _read_array(path, zf, entry, spec)
                elif field in _ARRAY_FIELDS and key is None and entry == f"{field}.npy":
                    values[field] = _read_array(path, zf, entry, spec)
                else:
                    raise ModelFileError(f"{path}: malformed arrays table at {entry!r}")
            missing = [name for name in _ARRAY_FIELDS if name not in values]
            if missing:
                raise ModelFileError(f"{path}: model file is missing arrays {missing}")
            for name in _INDEX_FIELDS:
                if values[name].dtype != np.int64:
                    raise ModelFileError(
                        f"{path}: {name} has dtype {values[name].dtype}, not int64"
                    )
        # Last: damage the entry checks cannot see (zip headers); the specific errors come first.
        _check_trailer(path, f)
    if type(meta["K"]) is not int or not isinstance(meta["name"], str):
        raise ModelFileError(f"{path}: {_METADATA} has a malformed K or name")
    if not isinstance(meta["energy_params"], dict) or not isinstance(meta["stats"], dict):
        raise ModelFileError(f"{path}: {_METADATA} has malformed energy_params or stats")
    return ShapeModel(
        **values,
        energy_params=meta["energy_params"],
        K=meta["K"],
        prolongation=prolongation,
        name=meta["name"],
        stats=meta["stats"],
    )
