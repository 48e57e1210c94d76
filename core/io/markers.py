r"""Marker layouts: where L markers sit on a mesh of the model's input (full) resolution.

A layout has one of two forms, kept as given (its JSON form is a contract of the CLI and the API):

  {"vertex_ids": [v_0, ...]}                                      marker l is vertex v_l
  {"face_ids": [f_0, ...], "barycentric": [[b0, b1, b2], ...]}    marker l is b0 p_a + b1 p_b + b2 p_c
                                                                  for face f_l = (a, b, c)

each optionally with `"names": [...]`, one label per marker, to match the labels of a marker file
(a C3D file's POINT:LABELS). Marker positions are linear in the vertices, X = B @ V with the sparse
(L, M) matrix `matrix`: every fitting term on markers is a least-squares term in V.

Checks that need no mesh (types, integer ids, barycentric rows of 3 finite weights, >= -1e-9 and
summing to 1 within 1e-6, names, exact duplicates) run on construction; `validate` adds the ones that
need it (ids in range, markers that coincide on the mesh). Errors are `MarkerError`, naming the
problem and the offending marker index.
"""

from __future__ import annotations

import json
import math
import numbers
import os
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..errors import MarkerError

__all__ = ["MarkerLayout", "match_labels"]

#: Barycentric weights may be this negative (a point a rounding error outside its face).
BARYCENTRIC_NEGATIVE_TOL = 1e-9
#: |b0 + b1 + b2 - 1| allowed.
BARYCENTRIC_SUM_TOL = 1e-6

_VERTEX_KEYS = frozenset({"vertex_ids", "names"})
_FACE_KEYS = frozenset({"face_ids", "barycentric", "names"})


def _int_ids(values, what: str) -> np.ndarray:
    """`values` as an int64 (L,) array; every entry must be an integer (not bool, not float)."""
    one = what[:-4] + " id"  # "vertex_ids" -> "vertex id"
    if isinstance(values, np.ndarray):
        if values.ndim != 1:
            raise MarkerError(f"{what} must be a flat list, got an array of shape {values.shape}")
        if values.dtype.kind in "iu":
            if values.dtype == np.uint64 and values.size and values.max() > np.iinfo(np.int64).max:
                bad = int(np.argmax(values > np.iinfo(np.int64).max))
                raise MarkerError(f"marker {bad}: {one} {values[bad]} is out of range")
            return values.astype(np.int64)
        values = values.tolist()
    if isinstance(values, (str, bytes, dict)) or not hasattr(values, "__iter__"):
        raise MarkerError(f"{what} must be a list of integers, got {type(values).__name__}")
    out = []
    for l, v in enumerate(values):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Integral):
            raise MarkerError(f"marker {l}: {one} {v!r} is not an integer")
        v = int(v)
        if not np.iinfo(np.int64).min <= v <= np.iinfo(np.int64).max:
            raise MarkerError(f"marker {l}: {one} {v} is out of range")
        out.append(v)
    return np.asarray(out, dtype=np.int64).reshape(-1)


def _barycentric(values, L: int) -> np.ndarray:
    """`values` as a float64 (L, 3) array of admissible barycentric rows."""
    if isinstance(values, (str, bytes, dict)) or not hasattr(values, "__len__"):
        raise MarkerError(
            f"barycentric must be a list of [b0, b1, b2] rows, got {type(values).__name__}"
        )
    if len(values) != L:
        raise MarkerError(f"barycentric has {len(values)} rows, face_ids has {L} entries")
    rows = []
    for l, row in enumerate(values):
        if isinstance(row, (str, bytes, dict)) or not hasattr(row, "__len__"):
            raise MarkerError(f"marker {l}: barycentric row {row!r} is not a list of 3 numbers")
        if len(row) != 3:
            raise MarkerError(
                f"marker {l}: barycentric row has {len(row)} entries, needs 3 (one per face corner)"
            )
        for b in row:
            if isinstance(b, (bool, np.bool_)) or not isinstance(b, numbers.Real):
                raise MarkerError(f"marker {l}: barycentric weight {b!r} is not a number")
        rows.append([float(b) for b in row])
    bary = np.asarray(rows, dtype=np.float64).reshape(L, 3)
    for l, row in enumerate(bary):
        if not np.all(np.isfinite(row)):
            raise MarkerError(f"marker {l}: barycentric weights {row.tolist()} are not finite")
        if row.min() < -BARYCENTRIC_NEGATIVE_TOL:
            raise MarkerError(
                f"marker {l}: barycentric weights {row.tolist()} have a negative entry "
                f"(the point lies outside its face)"
            )
        if abs(math.fsum(row) - 1.0) > BARYCENTRIC_SUM_TOL:
            raise MarkerError(
                f"marker {l}: barycentric weights {row.tolist()} sum to {math.fsum(row)!r}, not 1 "
                f"(within {BARYCENTRIC_SUM_TOL:g})"
            )
    return bary


def _names(values, L: int) -> tuple[str, ...] | None:
    if values is None:
        return None
    if isinstance(values, (str, bytes, dict)) or not hasattr(values, "__len__"):
        raise MarkerError(f"names must be a list of strings, got {type(values).__name__}")
    if len(values) != L:
        raise MarkerError(f"names has {len(values)} entries for {L} markers")
    first: dict[str, int] = {}
    for l, name in enumerate(values):
        if not isinstance(name, str) or not name.strip():
            raise MarkerError(f"marker {l}: name {name!r} is not a non-empty string")
        if name in first:
            raise MarkerError(f"marker {l}: name {name!r} repeats marker {first[name]}'s")
        first[name] = l
    return tuple(values)


def match_labels(wanted, labels, *, what: str = "marker file") -> np.ndarray:
    """For each name in `wanted`, its column index in `labels` (int64 (len(wanted),)).

    A name matches a label equal to it; failing that, a label whose part after the last ':' equals
    it (C3D writers prefix a subject, "Male:LFWT" for "LFWT"), when exactly one does. Raises
    `MarkerError` listing every name that matches no label (or several).
    """
    labels = [str(s) for s in labels]
    exact: dict[str, list[int]] = {}
    short: dict[str, list[int]] = {}
    for i, label in enumerate(labels):
        exact.setdefault(label, []).append(i)
        if ":" in label:
            short.setdefault(label.rsplit(":", 1)[1], []).append(i)
    columns, missing, ambiguous = [], [], []
    for name in wanted:
        hits = exact.get(name) or short.get(name) or []
        if len(hits) == 1:
            columns.append(hits[0])
        elif hits:
            ambiguous.append(f"{name!r} ({', '.join(repr(labels[i]) for i in hits)})")
        else:
            missing.append(repr(name))
    if missing or ambiguous:
        parts = []
        if missing:
            parts.append(f"lacks {', '.join(missing)}")
        if ambiguous:
            parts.append(f"has several columns for {'; '.join(ambiguous)}")
        shown = ", ".join(repr(s) for s in labels[:12]) + (", ..." if len(labels) > 12 else "")
        raise MarkerError(f"{what} {' and '.join(parts)} (its labels: {shown or 'none'})")
    return np.asarray(columns, dtype=np.int64)


class MarkerLayout:
    """L markers on a mesh: vertex ids, or faces with barycentric weights; optional names.

    Build with `from_vertex_ids`, `from_barycentric` or `from_json`. The arrays are read-only.
    Equality compares the JSON forms (so a vertex layout never equals its barycentric twin; compare
    `matrix` for that).
    """

    __slots__ = ("vertex_ids", "face_ids", "barycentric", "names")
    __hash__ = None

    def __init__(self, *, vertex_ids=None, face_ids=None, barycentric=None, names=None):
        if (vertex_ids is None) == (face_ids is None):
            raise MarkerError(
                "a marker layout has either vertex_ids or face_ids (with barycentric)"
            )
        if vertex_ids is not None:
            if barycentric is not None:
                raise MarkerError("barycentric goes with face_ids, not with vertex_ids")
            ids = _int_ids(vertex_ids, "vertex_ids")
            bary = None
            self._check_nonempty(ids)
            keys = [(int(v),) for v in ids]
        else:
            if barycentric is None:
                raise MarkerError("face_ids need barycentric weights (one [b0, b1, b2] per marker)")
            ids = _int_ids(face_ids, "face_ids")
            self._check_nonempty(ids)
            bary = _barycentric(barycentric, ids.size)
            keys = [(int(f), *row) for f, row in zip(ids, bary.tolist(), strict=True)]
        for l, v in enumerate(ids):
            if v < 0:
                kind = "vertex id" if bary is None else "face id"
                raise MarkerError(f"marker {l}: {kind} {v} is negative")
        first: dict[tuple, int] = {}
        for l, key in enumerate(keys):
            if key in first:
                raise MarkerError(f"marker {l} duplicates marker {first[key]} (same place)")
            first[key] = l
        label_names = _names(names, ids.size)
        ids.setflags(write=False)
        if bary is not None:
            bary.setflags(write=False)
        object.__setattr__(self, "vertex_ids", ids if bary is None else None)
        object.__setattr__(self, "face_ids", ids if bary is not None else None)
        object.__setattr__(self, "barycentric", bary)
        object.__setattr__(self, "names", label_names)

    def __setattr__(self, name, value):
        raise AttributeError("MarkerLayout is immutable")

    @staticmethod
    def _check_nonempty(ids: np.ndarray) -> None:
        if ids.size == 0:
            raise MarkerError("marker layout is empty (no markers)")

    # --- construction ---------------------------------------------------------------------------

    @classmethod
    def from_vertex_ids(cls, ids, names=None) -> MarkerLayout:
        """Markers at mesh vertices `ids` (L,)."""
        return cls(vertex_ids=ids, names=names)

    @classmethod
    def from_barycentric(cls, face_ids, barycentric, names=None) -> MarkerLayout:
        """Markers inside faces `face_ids` (L,) at barycentric weights `barycentric` (L, 3)."""
        return cls(face_ids=face_ids, barycentric=barycentric, names=names)

    @classmethod
    def from_json(cls, source) -> MarkerLayout:
        """A layout from its JSON form: a dict (parsed JSON) or the path of a JSON file.

        A `MarkerLayout` is returned as it is (so callers may accept either).
        """
        if isinstance(source, MarkerLayout):
            return source
        if isinstance(source, (str, os.PathLike)):
            path = Path(source)
            try:
                text = path.read_text(encoding="utf-8")
            except OSError as exc:
                raise MarkerError(
                    f"{os.path.abspath(path)}: cannot read marker layout ({exc.strerror})"
                ) from exc
            except UnicodeDecodeError as exc:
                raise MarkerError(f"{path}: marker layout is not UTF-8 text") from exc
            try:
                obj = json.loads(text)
            except json.JSONDecodeError as exc:
                raise MarkerError(f"{path}: marker layout is not valid JSON ({exc})") from exc
            try:
                return cls.from_json(obj)
            except MarkerError as exc:
                raise MarkerError(f"{path}: {exc}") from exc
        obj = source
        if not isinstance(obj, dict):
            raise MarkerError(f"a marker layout is a JSON object, got {type(obj).__name__}")
        keys = set(obj)
        if "vertex_ids" in keys and "face_ids" in keys:
            raise MarkerError("a marker layout has vertex_ids or face_ids, not both")
        allowed = _VERTEX_KEYS if "vertex_ids" in keys else _FACE_KEYS
        unknown = sorted(str(k) for k in keys - allowed)
        if unknown:
            raise MarkerError(
                f"marker layout has unknown field(s) {', '.join(map(repr, unknown))}; "
                f"expected {{'vertex_ids'}} or {{'face_ids', 'barycentric'}}, optionally 'names'"
            )
        if "vertex_ids" in keys:
            return cls(vertex_ids=obj["vertex_ids"], names=obj.get("names"))
        if "face_ids" not in keys:
            raise MarkerError("marker layout has neither vertex_ids nor face_ids")
        if "barycentric" not in keys:
            raise MarkerError("marker layout has face_ids but no barycentric weights")
        return cls(face_ids=obj["face_ids"], barycentric=obj["barycentric"], names=obj.get("names"))

    def to_json(self) -> dict:
        """The JSON form, in the form the layout was given in; `from_json` restores it exactly."""
        if self.vertex_ids is not None:
            out: dict = {"vertex_ids": self.vertex_ids.tolist()}
        else:
            out = {"face_ids": self.face_ids.tolist(), "barycentric": self.barycentric.tolist()}
        if self.names is not None:
            out["names"] = list(self.names)
        return out

    # --- properties -----------------------------------------------------------------------------

    @property
    def L(self) -> int:
        """Number of markers."""
        ids = self.vertex_ids if self.vertex_ids is not None else self.face_ids
        return int(ids.size)

    @property
    def kind(self) -> str:
        """The form the layout was given in: "vertex" or "barycentric"."""
        return "vertex" if self.vertex_ids is not None else "barycentric"

    def __len__(self) -> int:
        return self.L

    def __eq__(self, other) -> bool:
        if not isinstance(other, MarkerLayout):
            return NotImplemented
        return self.to_json() == other.to_json()

    def __repr__(self) -> str:
        named = "" if self.names is None else ", named"
        return f"MarkerLayout({self.L} markers, {self.kind}{named})"

    # --- against a mesh -------------------------------------------------------------------------

    def validate(self, n_vertices: int, faces=None) -> MarkerLayout:
        """Check the layout against a mesh of `n_vertices` vertices and `faces` (F, 3); return it.

        `faces` is needed for barycentric layouts (and to detect markers that coincide on the
        mesh: at a shared vertex, or on a shared edge, through different faces).
        """
        n_vertices = int(n_vertices)
        if self.vertex_ids is not None:
            ids = self.vertex_ids
            if ids.max() >= n_vertices:
                l = int(np.argmax(ids >= n_vertices))
                raise MarkerError(
                    f"marker {l}: vertex id {ids[l]} is out of range (the mesh has {n_vertices} "
                    f"vertices, ids 0..{n_vertices - 1})"
                )
            if faces is not None:
                _faces(faces, n_vertices)
            return self
        if faces is None:
            raise MarkerError("a barycentric marker layout needs the mesh faces to be validated")
        f = _faces(faces, n_vertices)
        ids = self.face_ids
        if ids.max() >= f.shape[0]:
            l = int(np.argmax(ids >= f.shape[0]))
            raise MarkerError(
                f"marker {l}: face id {ids[l]} is out of range (the mesh has {f.shape[0]} faces, "
                f"ids 0..{f.shape[0] - 1})"
            )
        # The same point through different faces: compare the rows of B (weights rounded at a
        # scale far above rounding error and far below any real marker spacing).
        b = self._matrix(n_vertices, f).tocsr()
        b.sort_indices()
        first: dict[tuple, int] = {}
        for l in range(self.L):
            lo, hi = b.indptr[l], b.indptr[l + 1]
            cols, vals = b.indices[lo:hi], b.data[lo:hi]
            keep = np.abs(vals) > 1e-9
            key = tuple(zip(cols[keep].tolist(), np.round(vals[keep], 9).tolist(), strict=True))
            if key in first:
                raise MarkerError(
                    f"marker {l} duplicates marker {first[key]} (same point on the mesh)"
                )
            first[key] = l
        return self

    def _matrix(self, n_vertices: int, faces: np.ndarray | None) -> sp.csr_matrix:
        L = self.L
        if self.vertex_ids is not None:
            rows, cols, vals = np.arange(L), self.vertex_ids, np.ones(L)
        else:
            rows = np.repeat(np.arange(L), 3)
            cols = faces[self.face_ids].ravel()
            vals = self.barycentric.ravel()
        return sp.csr_matrix((vals, (rows, cols)), shape=(L, n_vertices), dtype=np.float64)

    def matrix(self, n_vertices: int, faces=None) -> sp.csr_matrix:
        """The (L, M) matrix B with marker positions X = B @ V for vertices V (M, 3); validates."""
        self.validate(n_vertices, faces)
        f = None if faces is None else _faces(faces, n_vertices)
        return self._matrix(int(n_vertices), f)

    def positions(self, vertices, faces=None) -> np.ndarray:
        """Marker positions (L, 3) on the mesh `vertices` (M, 3); (..., M, 3) gives (..., L, 3)."""
        v = np.asarray(vertices, dtype=np.float64)
        if v.ndim < 2 or v.shape[-1] != 3:
            raise MarkerError(f"vertices must be (M, 3) (or (..., M, 3)), got shape {v.shape}")
        b = self.matrix(v.shape[-2], faces)
        lead = v.shape[:-2]
        flat = np.moveaxis(v.reshape(-1, *v.shape[-2:]), 1, 0).reshape(v.shape[-2], -1)
        x = np.asarray(b @ flat).reshape(self.L, -1, 3)
        return np.moveaxis(x, 0, 1).reshape(*lead, self.L, 3)

    def to_barycentric(self, faces) -> MarkerLayout:
        """The same markers in barycentric form (each vertex marker on its first face); names kept.

        Already barycentric layouts are returned as they are.
        """
        if self.vertex_ids is None:
            return self
        f = _faces(faces, None)
        used, first = np.unique(f.ravel(), return_index=True)
        slot = np.searchsorted(used, self.vertex_ids)
        slot = np.minimum(slot, used.size - 1)
        lonely = used[slot] != self.vertex_ids
        if lonely.any():
            l = int(np.argmax(lonely))
            raise MarkerError(f"marker {l}: vertex {self.vertex_ids[l]} belongs to no face")
        face_ids, corner = np.divmod(first[slot], 3)
        bary = np.zeros((self.L, 3))
        bary[np.arange(self.L), corner] = 1.0
        return MarkerLayout.from_barycentric(face_ids, bary, self.names)

    # --- against a marker file ------------------------------------------------------------------

    def select_columns(self, labels, *, what: str = "marker file") -> np.ndarray:
        """Column index in `labels` (a marker file's labels) of each layout marker, by name (L,).

        For files with more markers than the layout: `frames[:, layout.select_columns(labels)]`.
        Matching as in `match_labels` (exact, else without a "Subject:" prefix). Raises
        `MarkerError` when the layout has no names or `labels` lacks some of them (all named).
        """
        if self.names is None:
            raise MarkerError(
                "the marker layout has no names; add 'names' to match it to a marker file's labels"
            )
        return match_labels(self.names, labels, what=what)


def _faces(faces, n_vertices: int | None) -> np.ndarray:
    """`faces` (array, `Topology` or `Mesh`) as int64 (F, 3), ids checked against `n_vertices`."""
    f = np.asarray(getattr(faces, "faces", faces))
    if f.ndim != 2 or f.shape[1] != 3:
        raise MarkerError(f"faces must be an (F, 3) array, got shape {f.shape}")
    if f.shape[0] == 0:
        raise MarkerError("the mesh has no faces")
    if f.dtype.kind not in "iu":
        raise MarkerError(f"faces must hold integer vertex ids, got dtype {f.dtype}")
    f = f.astype(np.int64)
    if f.min() < 0:
        raise MarkerError(f"faces reference a negative vertex id ({f.min()})")
    if n_vertices is not None and f.max() >= n_vertices:
        raise MarkerError(
            f"faces reference vertices {f.min()}..{f.max()}, the mesh has {n_vertices} vertices"
        )
    return f
