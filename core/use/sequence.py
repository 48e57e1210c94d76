r"""A fitted motion sequence: a marker recording compressed to model coordinates, frame by frame.

Each frame k holds the model coordinates alpha_k (2J,) (over the J principal variations and their
reflections), rho_k, the rigid motion rigid_k (4, 4) that places the model-frame mesh onto the
markers, and fit statistics (marker RMS, the fit's residual, seconds spent). The sequence names the
model by its content digest (`model_digest`), so a sequence is never replayed on another model.

File format (`save_sequence`, version 1): an `.npz` (a zip of `.npy` entries, stored uncompressed;
`numpy.load(path, allow_pickle=False)` reads it):

  metadata.npy      uint8, the UTF-8 bytes of a JSON object: `format` ("shellpga-sequence"),
                    `format_version`, `shellpga_version`, `created`, `model_id`, `model_name`,
                    `layout` (its JSON form), `gamma`, `resolution`, `options`, `frames`, `width`
                    (2J) and `arrays` (entry -> `shape`, `dtype`, `sha256` of its C-order bytes)
  <field>.npy       float64, one per per-frame array: alpha, rho, rigid, marker_rms, fit_residual,
                    seconds

Each frame also says whether its answer fell back or looks degenerate (`flags`, codes of
`FALLBACK_FLAGS` and `DEGENERATE_FLAGS`, and `message`, the same in words; nothing for a clean
frame), kept in the metadata as `frame_flags` (a list of lists of codes) and `frame_messages` (a
list of strings), one entry per frame, and whether each frame was solved on a linearisation
(tracked) or fitted exactly, as `frame_tracked` (a list of booleans). Files written before these
keys existed read as frames without flags, fitted exactly, and readers that do not know them
ignore them, so the format stays version 1.

Nothing is pickled; `load_sequence` checks format, version, shapes, checksums and finiteness.
"""

from __future__ import annotations

import datetime as _dt
import functools
import json
import math
import numbers
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import MarkerError, SequenceError, SequenceFileError, SequenceVersionError
from ..io.markers import MarkerLayout
from ..io.safe_files import read_npy, write_atomically
from ..io.zip_container import (
    ZIP_DATE,
    array_sha256,
    corrupted,
    json_default,
    read_entry,
    shellpga_version,
)

__all__ = [
    "DEGENERATE_FLAGS",
    "FALLBACK_FLAGS",
    "PROVISIONAL_FLAGS",
    "SEQUENCE_FORMAT_NAME",
    "SEQUENCE_FORMAT_VERSION",
    "FittedSequence",
    "FrameRecord",
    "load_sequence",
    "save_sequence",
]

#: Value of `format` in a sequence file's metadata.
SEQUENCE_FORMAT_NAME = "shellpga-sequence"
#: Version of the layout `save_sequence` writes; `load_sequence` reads only this one.
SEQUENCE_FORMAT_VERSION = 1

#: Codes of a frame's `flags` that make its answer a fallback: not what the solve set out to find.
FALLBACK_FLAGS = {
    "mean": "the projection fell back to the mean (alpha = 0, rho = 1)",
    "not_converged": "the alternation stopped at max_rounds before it converged",
    "retried": "the solve failed and the frame was fitted again (cold, or with a looser tolerance)",
    "reference_restart": "the exact fit from the tracked step failed; fitted from the reference",
    "refit_failed": "answered on the linearisation beyond its radius; its exact fit failed",
}
#: Codes of a frame's `flags` that make its answer provisional: a first answer, on the
#: linearisation beyond its radius, that an exact fit of the frame is to replace.
PROVISIONAL_FLAGS = {
    "provisional": "answered on the linearisation beyond its radius; an exact fit replaces it",
}
#: Codes of a frame's `flags` that say its fit looks wrong.
DEGENERATE_FLAGS = {
    "high_residual": "marker_rms far above the sequence's typical one",
    "at_mean": "the fit is the mean (alpha = 0, rho = 1) although the markers are not at it",
}

RESOLUTIONS = ("coarse", "full")
#: The per-frame arrays, with the shape of one frame's entry (None: the 2J model coordinates).
_PER_FRAME: dict[str, tuple] = {
    "alpha": (None,),
    "rho": (),
    "rigid": (4, 4),
    "marker_rms": (),
    "fit_residual": (),
    "seconds": (),
}
_NONNEGATIVE = ("marker_rms", "seconds")
#: |R^T R - I| allowed in the rotation block of a rigid motion.
RIGID_TOL = 1e-6
_METADATA = "metadata.npy"
_MAX_METADATA_BYTES = 64 << 20
_REQUIRED = (
    "model_id",
    "model_name",
    "layout",
    "gamma",
    "resolution",
    "options",
    "frames",
    "width",
    "arrays",
)


def _check_rigid(rigid: np.ndarray, first_frame: int = 0) -> None:
    """Every (4, 4) of `rigid` (n, 4, 4) is a proper rigid motion: [R t; 0 0 0 1], R a rotation."""
    if rigid.shape[0] == 0:
        return
    bottom = np.abs(rigid[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    rot = rigid[:, :3, :3]
    orth = np.abs(np.einsum("kji,kjl->kil", rot, rot) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(rot)
    bad = (bottom > 1e-12) | (orth > RIGID_TOL) | (det <= 0)
    if bad.any():
        k = int(np.argmax(bad))
        why = (
            "last row is not (0, 0, 0, 1)"
            if bottom[k] > 1e-12
            else f"rotation block is not orthonormal (|R^T R - I| = {orth[k]:.3g})"
            if orth[k] > RIGID_TOL
            else "rotation block is a reflection (det < 0)"
        )
        raise SequenceError(f"frame {first_frame + k}: rigid is not a rigid motion ({why})")


def _per_frame(name: str, value, frames: int | None, width: int | None) -> np.ndarray:
    """`value` as a float64 array of (frames, *entry shape), checked finite (and >= 0 where due)."""
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SequenceError(f"{name} must be numeric ({exc})") from exc
    entry = tuple(width if d is None else d for d in _PER_FRAME[name])
    ok = a.ndim == 1 + len(entry) and (frames is None or a.shape[0] == frames)
    ok = ok and all(d is None or s == d for s, d in zip(a.shape[1:], entry, strict=False))
    if not ok:
        dims = ["F" if frames is None else str(frames)]
        want = ", ".join(dims + ["2J" if d is None else str(d) for d in entry])
        raise SequenceError(f"{name} must have shape ({want}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        k = int(np.argwhere(~np.isfinite(a))[0][0])
        raise SequenceError(f"frame {k}: {name} is not finite")
    if name in _NONNEGATIVE and a.size and a.min() < 0:
        k = int(np.argmax(a < 0))
        raise SequenceError(f"frame {k}: {name} is negative ({a[k]!r})")
    return a


def _row(name: str, value, width: int, k: int) -> np.ndarray:
    """One frame's entry of a per-frame array, checked like `_per_frame` checks a whole one."""
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SequenceError(f"frame {k}: {name} must be numeric ({exc})") from exc
    entry = tuple(width if d is None else d for d in _PER_FRAME[name])
    if a.shape != entry:
        what = "a number" if not entry else f"shape {entry}"
        raise SequenceError(f"frame {k}: {name} must be {what}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise SequenceError(f"frame {k}: {name} is not finite")
    if name in _NONNEGATIVE and a < 0:
        raise SequenceError(f"frame {k}: {name} is negative ({float(a)!r})")
    return a


class FrameFlagged:
    """`fallback` and `degenerate` of a frame from its `flags` (codes of `FALLBACK_FLAGS` and
    `DEGENERATE_FLAGS`): shared by a fit's frame and a stored frame."""

    flags: tuple[str, ...]

    @property
    def fallback(self) -> bool:
        """Whether the frame's answer is not the solve's own (a code of `FALLBACK_FLAGS`)."""
        return any(f in FALLBACK_FLAGS for f in self.flags)

    @property
    def degenerate(self) -> bool:
        """Whether the frame's fit looks wrong (a code of `DEGENERATE_FLAGS`)."""
        return any(f in DEGENERATE_FLAGS for f in self.flags)

    @property
    def provisional(self) -> bool:
        """Whether the frame's answer is to be replaced by an exact fit (`PROVISIONAL_FLAGS`)."""
        return any(f in PROVISIONAL_FLAGS for f in self.flags)


@dataclass(frozen=True, eq=False)
class FrameRecord(FrameFlagged):
    """One fitted frame, as `FittedSequence.frame` returns it."""

    frame: int
    alpha: np.ndarray
    rho: float
    rigid: np.ndarray
    marker_rms: float
    fit_residual: float
    seconds: float
    flags: tuple[str, ...] = ()
    message: str = ""
    tracked: bool = False

    def to_json(self) -> dict:
        return {
            "frame": self.frame,
            "alpha": self.alpha.tolist(),
            "rho": self.rho,
            "rigid": self.rigid.tolist(),
            "marker_rms": self.marker_rms,
            "fit_residual": self.fit_residual,
            "seconds": self.seconds,
            "fallback": self.fallback,
            "degenerate": self.degenerate,
            "provisional": self.provisional,
            "tracked": self.tracked,
            "flags": list(self.flags),
            "message": self.message,
        }


def _notes(flags, messages, frames: int) -> tuple[list[tuple[str, ...]], list[str]]:
    """Per-frame flags and messages, checked (None: none for every frame)."""
    flags = [()] * frames if flags is None else flags
    messages = [""] * frames if messages is None else messages
    if not isinstance(flags, list | tuple) or len(flags) != frames:
        raise SequenceError(f"flags must be a list of {frames} lists of codes (one per frame)")
    if not isinstance(messages, list | tuple) or len(messages) != frames:
        raise SequenceError(f"messages must be a list of {frames} strings (one per frame)")
    out = []
    for k, f in enumerate(flags):
        if not isinstance(f, list | tuple) or not all(isinstance(c, str) for c in f):
            raise SequenceError(f"frame {k}: flags must be a list of strings, got {f!r}")
        out.append(tuple(f))
    for k, m in enumerate(messages):
        if not isinstance(m, str):
            raise SequenceError(f"frame {k}: message must be a string, got {m!r}")
    return out, list(messages)


@dataclass(eq=False)
class FittedSequence:
    """A sequence of fitted frames of one model, with the marker layout and fit settings.

    model_id      the model's content digest (`model_digest` / `save_model`'s return value)
    model_name    the model's name (for display)
    layout        where the markers sit on the model's full-resolution mesh
    gamma         the fit's regularisation weight (finite, >= 0)
    resolution    "coarse" or "full": the mesh the fit ran on
    alpha         (F, 2J) model coordinates; (0, 0) while empty and J is not yet known
    rho (F,), rigid (F, 4, 4), marker_rms (F,), fit_residual (F,), seconds (F,)
    options       the fit's options, a JSON object (stored as it comes back from JSON)
    flags         per frame, a tuple of codes (`FALLBACK_FLAGS`, `DEGENERATE_FLAGS`,
                  `PROVISIONAL_FLAGS`; () when clean); messages: per frame, the same in words
                  ("" when clean)
    tracked       per frame, whether it was solved on a linearisation (True) or fitted exactly

    Grow it with `append` (amortised O(1) per frame); the arrays are float64 and always finite.
    """

    model_id: str
    model_name: str
    layout: MarkerLayout
    gamma: float
    resolution: str
    alpha: np.ndarray | None = None
    rho: np.ndarray | None = None
    rigid: np.ndarray | None = None
    marker_rms: np.ndarray | None = None
    fit_residual: np.ndarray | None = None
    seconds: np.ndarray | None = None
    options: dict = field(default_factory=dict)
    flags: list | None = None
    messages: list | None = None
    tracked: list | None = None
    # Capacity buffers behind the arrays (see `append`), and the views last handed out from them.
    _store: dict = field(default_factory=dict, init=False, repr=False)
    _issued: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self):
        if not isinstance(self.model_id, str) or not self.model_id:
            raise SequenceError(f"model_id must be a non-empty string, got {self.model_id!r}")
        if not isinstance(self.model_name, str):
            raise SequenceError(f"model_name must be a string, got {self.model_name!r}")
        if not isinstance(self.layout, MarkerLayout):
            raise SequenceError(f"layout must be a MarkerLayout, got {type(self.layout).__name__}")
        g = self.gamma
        if isinstance(g, (bool, np.bool_)) or not isinstance(g, numbers.Real):
            raise SequenceError(f"gamma must be a number, got {g!r}")
        if not math.isfinite(g) or g < 0:
            raise SequenceError(f"gamma must be finite and >= 0, got {g!r}")
        self.gamma = float(g)
        if self.resolution not in RESOLUTIONS:
            raise SequenceError(
                f"resolution must be one of {', '.join(map(repr, RESOLUTIONS))}, "
                f"got {self.resolution!r}"
            )
        if not isinstance(self.options, dict):
            raise SequenceError(f"options must be a dict, got {type(self.options).__name__}")
        try:
            text = json.dumps(self.options, default=json_default, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise SequenceError(f"options are not JSON-serialisable: {exc}") from exc
        self.options = json.loads(text)

        alpha = np.zeros((0, 0)) if self.alpha is None else self.alpha
        alpha = _per_frame("alpha", alpha, None, None)
        frames, width = alpha.shape
        if width % 2 or (width == 0 and frames > 0):
            raise SequenceError(f"alpha must have 2J >= 2 (an even number of) columns, got {width}")
        self.alpha = alpha
        for name in _PER_FRAME:
            if name == "alpha":
                continue
            value = getattr(self, name)
            if value is None:
                value = np.zeros((frames, *_PER_FRAME[name]))
            setattr(self, name, _per_frame(name, value, frames, width))
        _check_rigid(self.rigid)
        self.flags, self.messages = _notes(self.flags, self.messages, frames)
        tracked = [False] * frames if self.tracked is None else self.tracked
        if not isinstance(tracked, list | tuple) or len(tracked) != frames:
            raise SequenceError(f"tracked must be a list of {frames} booleans (one per frame)")
        if not all(isinstance(t, bool) for t in tracked):
            raise SequenceError("tracked must hold booleans, one per frame")
        self.tracked = list(tracked)

    # --- size -----------------------------------------------------------------------------------

    @property
    def frames(self) -> int:
        """Number of fitted frames F."""
        return int(self.alpha.shape[0])

    @property
    def J(self) -> int | None:
        """Number of principal variations (alpha has 2J columns), or None while still unknown."""
        width = self.alpha.shape[1]
        return width // 2 if width else None

    def __len__(self) -> int:
        return self.frames

    # --- growing --------------------------------------------------------------------------------

    def append(
        self,
        alpha,
        rho,
        rigid,
        marker_rms,
        fit_residual,
        seconds,
        flags=(),
        message: str = "",
        tracked: bool = False,
    ) -> int:
        """Add one fitted frame; return its index.

        alpha (2J,) must match the earlier frames' J; rigid (4, 4) must be a rigid motion; all
        values finite, marker_rms and seconds >= 0; `flags` (codes) and `message` say whether it
        fell back or is degenerate (`FALLBACK_FLAGS`, `DEGENERATE_FLAGS`), `tracked` whether it
        was solved on a linearisation. Raises `SequenceError` otherwise, leaving the sequence as
        it was.
        """
        F = self.frames
        lengths = {name: np.shape(getattr(self, name))[:1] for name in _PER_FRAME}
        if set(lengths.values()) != {(F,)}:
            raise SequenceError(f"the sequence's arrays disagree on the frame count: {lengths}")
        a = np.asarray(alpha)
        if a.ndim != 1 or a.size == 0 or a.size % 2:
            raise SequenceError(f"frame {F}: alpha must be a (2J,) vector, got shape {a.shape}")
        width = self.alpha.shape[1] or a.size
        if a.size != width:
            raise SequenceError(
                f"frame {F}: alpha has {a.size} entries, the sequence has 2J = {width} "
                f"(J = {width // 2})"
            )
        values = {"alpha": alpha, "rho": rho, "rigid": rigid, "marker_rms": marker_rms}
        values |= {"fit_residual": fit_residual, "seconds": seconds}
        rows = {name: _row(name, value, width, F) for name, value in values.items()}
        _check_rigid(rows["rigid"][None], F)
        (note,), (text,) = _notes([flags], [message], 1)
        for name, row in rows.items():
            current = getattr(self, name)
            buf = self._store.get(name)
            if (
                buf is None
                or self._issued.get(name) is not current
                or buf.shape[0] == F
                or buf.shape[1:] != row.shape
            ):
                buf = np.empty((max(8, 2 * F), *row.shape))
                buf[:F] = current.reshape(F, *row.shape)
                self._store[name] = buf
            buf[F] = row
            view = buf[: F + 1]
            setattr(self, name, view)
            self._issued[name] = view
        self.flags.append(note)
        self.messages.append(text)
        self.tracked.append(bool(tracked))
        return F

    # --- reading --------------------------------------------------------------------------------

    def frame(self, k: int) -> FrameRecord:
        """Frame `k` (0 <= k < frames) as a record of copies; IndexError outside."""
        if isinstance(k, (bool, np.bool_)) or not isinstance(k, numbers.Integral):
            raise TypeError(f"frame index must be an integer, got {k!r}")
        k = int(k)
        if not 0 <= k < self.frames:
            raise IndexError(f"frame {k} is out of range (the sequence has {self.frames} frames)")
        return FrameRecord(
            frame=k,
            alpha=self.alpha[k].copy(),
            rho=float(self.rho[k]),
            rigid=self.rigid[k].copy(),
            marker_rms=float(self.marker_rms[k]),
            fit_residual=float(self.fit_residual[k]),
            seconds=float(self.seconds[k]),
            flags=tuple(self.flags[k]),
            message=self.messages[k],
            tracked=self.tracked[k],
        )

    def _header(self) -> dict:
        return {
            "model_id": self.model_id,
            "model_name": self.model_name,
            "layout": self.layout.to_json(),
            "gamma": self.gamma,
            "resolution": self.resolution,
            "options": self.options,
        }

    def to_json(self) -> dict:
        """The sequence as a JSON object: the header fields, `J` and `frames`, a list of records."""
        return {
            **self._header(),
            "J": self.J,
            "frames": [self.frame(k).to_json() for k in range(self.frames)],
        }


# --- writing ----------------------------------------------------------------------------------


def save_sequence(seq: FittedSequence, path: str | os.PathLike) -> None:
    """Write `seq` to `path` (conventionally `*.npz`) atomically.

    The file is written beside `path` under a temporary name, synced, then renamed over `path`:
    a reader sees the old file or the new one, never a part. Raises `OSError` for I/O failures:
    `StorageFullError` (an OSError) for a full disk, the old file kept and no temporary file left.
    """
    if not isinstance(seq, FittedSequence):
        raise TypeError(f"expected a FittedSequence, got {type(seq).__name__}")
    path = Path(path)
    arrays = {
        f"{name}.npy": np.ascontiguousarray(getattr(seq, name), dtype=np.float64)
        for name in _PER_FRAME
    }
    metadata = {
        "format": SEQUENCE_FORMAT_NAME,
        "format_version": SEQUENCE_FORMAT_VERSION,
        "shellpga_version": shellpga_version(),
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        **seq._header(),
        "frames": seq.frames,
        "width": int(seq.alpha.shape[1]),
        "frame_flags": [list(f) for f in seq.flags],
        "frame_messages": list(seq.messages),
        "frame_tracked": list(seq.tracked),
        "arrays": {
            entry: {"shape": list(a.shape), "dtype": a.dtype.str, "sha256": array_sha256(a)}
            for entry, a in arrays.items()
        },
    }
    text = json.dumps(metadata, indent=1, ensure_ascii=False, allow_nan=False)
    entries = {_METADATA: np.frombuffer(text.encode("utf-8"), dtype=np.uint8), **arrays}

    def write(f):
        with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for entry, a in entries.items():
                info = zipfile.ZipInfo(entry, date_time=ZIP_DATE)
                with zf.open(info, "w", force_zip64=a.nbytes > (1 << 30)) as out:
                    np.lib.format.write_array(out, a, allow_pickle=False)

    write_atomically(path, write)


# --- reading ----------------------------------------------------------------------------------


_corrupted = functools.partial(corrupted, kind="sequence", error=SequenceFileError)
_read_entry = functools.partial(read_entry, kind="sequence", error=SequenceFileError)


def _parse_npy(path: Path, entry: str, raw: bytes) -> np.ndarray:
    """The array of one `.npy` entry (`safe_files.read_npy`: header checked before allocating)."""
    try:
        return read_npy(raw, "uf")
    except ValueError as exc:
        if "dtype" in str(exc):
            raise SequenceFileError(f"{path}: entry {entry!r} has {exc}") from exc
        raise _corrupted(path, f"entry {entry!r}: {exc}") from exc


def _metadata(path: Path, zf: zipfile.ZipFile) -> dict:
    if _METADATA not in zf.namelist():
        raise SequenceFileError(f"{path}: not a shellpga sequence file (no {_METADATA})")
    raw = _parse_npy(path, _METADATA, _read_entry(path, zf, _METADATA, _MAX_METADATA_BYTES))
    if raw.dtype != np.uint8 or raw.ndim != 1:
        raise SequenceFileError(f"{path}: {_METADATA} is not a byte string")
    try:
        meta = json.loads(raw.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _corrupted(path, f"metadata is not valid JSON: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != SEQUENCE_FORMAT_NAME:
        raise SequenceFileError(f"{path}: not a shellpga sequence file (no format tag)")
    version = meta.get("format_version")
    if type(version) is not int:
        raise SequenceFileError(f"{path}: format_version is {version!r}, not an integer")
    if version != SEQUENCE_FORMAT_VERSION:
        hint = "a newer" if version > SEQUENCE_FORMAT_VERSION else "an older"
        raise SequenceVersionError(
            f"{path}: sequence file has format version {version} (written by {hint} shellpga); "
            f"this release (shellpga {shellpga_version()}) reads version {SEQUENCE_FORMAT_VERSION}"
        )
    missing = [k for k in _REQUIRED if k not in meta]
    if missing:
        raise SequenceFileError(f"{path}: metadata lacks {', '.join(missing)}")
    return meta


def load_sequence(path: str | os.PathLike) -> FittedSequence:
    """Read a sequence written by `save_sequence`, bit for bit.

    Raises `SequenceVersionError` for another format version and `SequenceFileError` for anything
    that is not an intact sequence file (not a zip, no metadata, missing or unexpected entries,
    truncated, checksum mismatch, wrong shapes, non-finite values). A missing file raises
    `FileNotFoundError` (other `OSError`s pass too).
    """
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(4)
        f.seek(0)
        try:
            zf = zipfile.ZipFile(f, "r")
        except Exception as exc:
            if head != b"PK\x03\x04":
                raise SequenceFileError(
                    f"{path}: not a shellpga sequence file (not a zip archive)"
                ) from exc
            raise _corrupted(path, str(exc) or type(exc).__name__) from exc
        with zf:
            meta = _metadata(path, zf)
            table = meta["arrays"]
            expected = {f"{name}.npy" for name in _PER_FRAME}
            if not isinstance(table, dict) or set(table) != expected:
                raise SequenceFileError(f"{path}: metadata has a malformed arrays table")
            unexpected = sorted(set(zf.namelist()) - expected - {_METADATA})
            if unexpected:
                raise SequenceFileError(f"{path}: unexpected entries {unexpected}")
            arrays = {}
            for name in _PER_FRAME:
                entry, spec = f"{name}.npy", table[f"{name}.npy"]
                a = _parse_npy(path, entry, _read_entry(path, zf, entry))
                if not isinstance(spec, dict) or (
                    a.dtype.str != spec.get("dtype") or list(a.shape) != spec.get("shape")
                ):
                    raise SequenceFileError(
                        f"{path}: entry {entry!r} holds {a.dtype.str} {list(a.shape)}, "
                        f"metadata says {spec}"
                    )
                if a.dtype != np.float64:
                    raise SequenceFileError(f"{path}: entry {entry!r} is {a.dtype}, not float64")
                if array_sha256(a) != spec.get("sha256"):
                    raise SequenceFileError(f"{path}: checksum mismatch in entry {entry!r}")
                arrays[name] = a
    frames, width = meta["frames"], meta["width"]
    if type(frames) is not int or type(width) is not int:
        raise SequenceFileError(f"{path}: metadata has a malformed frames or width")
    if arrays["alpha"].shape != (frames, width):
        raise SequenceFileError(
            f"{path}: alpha has shape {arrays['alpha'].shape}, metadata says ({frames}, {width})"
        )
    try:
        layout = MarkerLayout.from_json(meta["layout"])
        return FittedSequence(
            model_id=meta["model_id"],
            model_name=meta["model_name"],
            layout=layout,
            gamma=meta["gamma"],
            resolution=meta["resolution"],
            options=meta["options"],
            flags=meta.get("frame_flags"),
            messages=meta.get("frame_messages"),
            tracked=meta.get("frame_tracked"),
            **arrays,
        )
    except (MarkerError, SequenceError) as exc:
        raise SequenceFileError(f"{path}: {exc}") from exc
