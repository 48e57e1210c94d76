"""The models in memory: digest -> `shellpga.core.ModelSpace`, shared by every request.

A `ModelSpace` caches a model's energies, polyhedron and resolution maps (built lazily, once), so
projection and fitting on a loaded model pay no set-up per request. The registry is thread-safe
(request threads, job threads); it is filled at start from the store and the models table and
kept in step by the routers and the build jobs.

Lookup: `get(ref)` takes a model id (the 64-hex digest) or the name of exactly one loaded model,
and raises `NotFound` (unknown), `InvalidId` (malformed) or `Conflict` (a name several models
share).
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass

from shellpga.core import ModelSpace, ShapeModel

from .errors import Conflict, InvalidId, NotFound
from .ids import DIGEST_REGEX, NAME_REGEX

_DIGEST = re.compile(DIGEST_REGEX)
_NAME = re.compile(NAME_REGEX)


@dataclass(frozen=True)
class Entry:
    id: str
    name: str
    space: ModelSpace

    @property
    def model(self) -> ShapeModel:
        return self.space.model


class ModelRegistry:
    def __init__(self):
        self._lock = threading.RLock()
        self._entries: dict[str, Entry] = {}

    def add(self, digest: str, model: ShapeModel) -> Entry:
        entry = Entry(digest, str(model.name), ModelSpace(model))
        with self._lock:
            self._entries[digest] = entry
        return entry

    def remove(self, digest: str) -> None:
        with self._lock:
            self._entries.pop(digest, None)

    def __contains__(self, digest: str) -> bool:
        with self._lock:
            return digest in self._entries

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def ids(self) -> list[str]:
        with self._lock:
            return list(self._entries)

    def resolve(self, ref: str) -> str:
        """The model id `ref` names: a digest, or the name of exactly one loaded model."""
        if _DIGEST.fullmatch(ref):
            with self._lock:
                if ref in self._entries:
                    return ref
            raise NotFound(f"no model with id {ref}")
        if not _NAME.fullmatch(ref):
            raise InvalidId(
                f"invalid model id {ref[:80]!r}: expected 64 hex digits (the model digest) or a "
                "model name (letters, digits, '.', '_', '-')"
            )
        with self._lock:
            hits = [e.id for e in self._entries.values() if e.name == ref]
        if not hits:
            raise NotFound(f"no model with id or name {ref!r}")
        if len(hits) > 1:
            raise Conflict(
                f"{len(hits)} models are named {ref!r}; use the id (GET /v1/models lists them)"
            )
        return hits[0]

    def entry(self, ref: str) -> Entry:
        digest = self.resolve(ref)
        with self._lock:
            entry = self._entries.get(digest)
        if entry is None:  # removed in between
            raise NotFound(f"no model with id {digest}")
        return entry

    def get(self, ref: str) -> ModelSpace:
        """The `ModelSpace` of a model id or unique name (see the module docstring)."""
        return self.entry(ref).space
