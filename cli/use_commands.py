"""`shellpga project | edit | fit | reconstruct`: using a built model on meshes and marker
recordings.

project       a mesh at the model's input resolution -> its model coordinates (alpha, rho), the
              residual W[s, P[s]], and optionally P[s] as a mesh placed onto the input
edit          handle vertices and their targets (a JSON file) -> the mesh nearest the model that
              meets them, with its (alpha, rho)
fit           marker frames (.npy, .csv, .c3d) -> a compressed sequence file (.npz), frame by frame
markers       meshes and a marker layout -> marker frames (.npy, .csv, or the JSON body of a REST
              batch), the markers taken from the meshes' vertices: input for `fit` with no
              motion capture at hand
reconstruct   a frame of a sequence, or (alpha, rho) given directly, back as a mesh

Lengths: a model lives in whatever units its meshes were in. Marker coordinates must be in the
same units: `fit --units` names them (C3D files declare their own units and are converted; .npy and
.csv values are taken as they are unless `--source-units` says what they are in).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from .model_commands import MESH_SUFFIXES, load_model_file, tried

#: Marker arrays whose extent differs from the model's at the markers by more than this factor
#: draw a warning (mm against m is 1000).
UNITS_WARNING_RATIO = 20.0


# --- input and output ---------------------------------------------------------------------------


def _load_space(path):
    """The `ModelSpace` of a model file; a missing or unreadable file is a `ModelFileError`
    naming the full path tried."""
    from shellpga.core import ModelSpace

    return ModelSpace(load_model_file(path))


def _load_input_mesh(path, space):
    """Vertices of a mesh file with the model's input connectivity (vertex count and faces)."""
    import numpy as np
    from shellpga.core import load_mesh
    from shellpga.core.errors import TopologyMismatchError

    from . import mesh_limit

    mesh = load_mesh(path, max_decompressed_bytes=mesh_limit())
    m = space.model
    name = Path(path).name
    n = mesh.vertices.shape[0]
    if n != m.vertices:
        hint = " (that is its coarse resolution)" if n == m.coarse_vertices else ""
        raise TopologyMismatchError(
            f"{name}: {n} vertices, the model's input meshes have {m.vertices}{hint}"
        )
    if not np.array_equal(mesh.faces, m.faces):
        raise TopologyMismatchError(f"{name}: face array differs from the model's")
    return mesh.vertices


def _check_mesh_output(path) -> Path:
    """Fail before any work when the output mesh's suffix names no mesh format."""
    from shellpga.core.errors import MeshFormatError

    p = Path(path)
    name = p.name.lower()
    if not any(name.endswith(s + z) for s in MESH_SUFFIXES for z in ("", ".gz")):
        raise MeshFormatError(
            f"{p.name}: unknown mesh format; use one of {', '.join(MESH_SUFFIXES)} (optionally .gz)"
        )
    return p


def _write_mesh(path, vertices, faces) -> str:
    from shellpga.core import save_mesh
    from shellpga.core.errors import ShellPGAError

    try:
        save_mesh(path, vertices, faces)
    except OSError as exc:
        raise ShellPGAError(f"{path}: cannot write mesh ({exc.strerror or exc})") from exc
    return str(path)


def _prepare_output_folder(path) -> Path:
    """The output file's folder, created now (so that a bad path fails before a long fit)."""
    from shellpga.core.errors import ShellPGAError

    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ShellPGAError(f"{p}: cannot create its folder ({exc.strerror or exc})") from exc
    if p.is_dir():
        raise ShellPGAError(f"{p}: is a folder, not a file name")
    return p


# --- markers ------------------------------------------------------------------------------------

MARKER_OUTPUTS = (".npy", ".csv", ".json")


def _marker_output(path) -> Path:
    from shellpga.core.errors import ParameterError

    p = Path(path)
    if p.suffix.lower() not in MARKER_OUTPUTS:
        raise ParameterError(
            f"{p.name}: unknown marker file format; use one of {', '.join(MARKER_OUTPUTS)}"
        )
    return p


def _write_marker_frames(path: Path, frames, names) -> None:
    """.npy (F, L, 3); .csv one row per frame with a `<name>_x, _y, _z` header (what
    `load_marker_frames` reads); .json {"frames": [...]}, the body of POST /v1/fits/{id}/frames."""
    import json

    import numpy as np

    kind = path.suffix.lower()
    if kind == ".npy":
        with path.open("wb") as f:
            np.save(f, frames)
    elif kind == ".csv":
        header = ",".join(f"{n}_{a}" for n in names for a in "xyz")
        rows = [",".join(repr(float(v)) for v in frame.ravel()) for frame in frames]
        path.write_text("\n".join([header, *rows]) + "\n", encoding="utf-8")
    else:
        path.write_text(json.dumps({"frames": frames.tolist()}), encoding="utf-8")


def cmd_markers(args) -> dict:
    import numpy as np
    from shellpga.core import MarkerLayout, load_mesh_set
    from shellpga.core.errors import ParameterError, ShellPGAError

    from . import mesh_limit
    from .model_commands import mesh_paths

    if not (args.noise >= 0 and np.isfinite(args.noise)):
        raise ParameterError(f"--noise must be a finite number >= 0, got {args.noise}")
    if args.steps < 1:
        raise ParameterError(f"--steps must be an integer >= 1, got {args.steps}")
    output = _marker_output(args.output)
    layout = MarkerLayout.from_json(args.layout)
    paths = mesh_paths(args.meshes)
    shapes, topology = load_mesh_set(paths, max_decompressed_bytes=mesh_limit())
    frames = layout.positions(shapes, topology.faces)  # (n, L, 3); validates the layout
    if args.steps > 1 and len(frames) > 1:
        t = np.arange(args.steps)[:, None, None] / args.steps
        between = [a + t * (b - a) for a, b in zip(frames[:-1], frames[1:], strict=True)]
        frames = np.concatenate([*between, frames[-1:]])
    if args.noise > 0:
        rng = np.random.default_rng(args.seed)
        frames = frames + rng.normal(scale=args.noise, size=frames.shape)
    names = layout.names or tuple(f"M{l}" for l in range(layout.L))
    _prepare_output_folder(output)
    try:
        _write_marker_frames(output, np.ascontiguousarray(frames, dtype=np.float64), names)
    except OSError as exc:
        raise ShellPGAError(f"{output}: cannot write ({exc.strerror or exc})") from exc
    return {
        "frames": int(frames.shape[0]),
        "markers": int(layout.L),
        "meshes": len(paths),
        "noise": float(args.noise),
        "output": str(output),
    }


# --- project ------------------------------------------------------------------------------------


def cmd_project(args) -> dict:
    from shellpga.core import ProjectionOptions, apply_rigid, project, reconstruct

    output = _check_mesh_output(args.output) if args.output else None
    space = _load_space(args.model)
    vertices = _load_input_mesh(args.mesh, space)
    p = project(space, vertices, ProjectionOptions(metric=args.metric))
    stats = p.stats
    out = {
        "alpha": [float(a) for a in p.alpha],
        "rho": p.rho,
        "residual": p.residual,
        "mean_residual": p.mean_residual,
        "relative_residual": p.residual / p.mean_residual if p.mean_residual > 0 else 0.0,
        "fell_back_to_mean": stats.fell_back_to_mean,
        "message": stats.message,
        "iterations": stats.iterations,
        "scale_reductions": stats.scale_reductions,
        "seconds": stats.seconds,
        "vertices": space.model.vertices,
        "model_id": space.digest,
        "metric": args.metric,
    }
    if args.metric == "vertex":
        out["vertex_distance"] = float(stats.vertex_distance_coarse)
        out["mean_vertex_distance"] = float(stats.mean_vertex_distance_coarse)
    if output is not None:
        if args.level == "fine":
            start = time.perf_counter()
            fine = reconstruct(space, p.alpha, p.rho, level="fine")
            mesh = apply_rigid(p.rigid, fine)
            out["seconds_fine"] = time.perf_counter() - start
        else:
            mesh = p.aligned_mesh
        out["level"] = args.level
        out["written"] = _write_mesh(output, mesh, space.model.faces)
    return out


# --- edit ---------------------------------------------------------------------------------------

#: The keys of a handle file: those of the REST edit body (POST /v1/models/{id}/edit), so that one
#: file serves both.
HANDLE_KEYS = ("handle_ids", "handle_positions")


def _load_handles(path) -> tuple[list, list, str | None]:
    """(handle ids, handle positions, level or None) from a handle file:
    {"handle_ids": [i, ...], "handle_positions": [[x, y, z], ...]} and optionally "level"."""
    import json

    from shellpga.core.errors import ParameterError

    where = tried(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ParameterError(f"{where}: cannot read handle file ({exc.strerror or exc})") from exc
    except UnicodeDecodeError:
        raise ParameterError(f"{where}: handle file is not UTF-8 text") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ParameterError(f"{where}: not valid JSON ({exc})") from None
    expected = '{"handle_ids": [i, ...], "handle_positions": [[x, y, z], ...]}'
    if not isinstance(data, dict) or any(k not in data for k in HANDLE_KEYS):
        raise ParameterError(f"{where}: a handle file is a JSON object {expected}")
    unknown = sorted(set(data) - {*HANDLE_KEYS, "level"})
    if unknown:
        raise ParameterError(f"{where}: unknown key {unknown[0]!r}; a handle file is {expected}")
    ids, positions = data["handle_ids"], data["handle_positions"]
    if not isinstance(ids, list) or not all(isinstance(i, int) and i is not True for i in ids):
        raise ParameterError(f"{where}: handle_ids must be a list of vertex ids (integers)")
    if not isinstance(positions, list) or not all(
        isinstance(q, list)
        and len(q) == 3
        and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in q)
        for q in positions
    ):
        raise ParameterError(f"{where}: handle_positions must be a list of [x, y, z] points")
    level = data.get("level")
    if level is not None and level not in ("full", "coarse"):
        raise ParameterError(f"{where}: level must be 'full' or 'coarse', got {level!r}")
    return ids, positions, level


def cmd_edit(args) -> dict:
    import numpy as np
    from shellpga.core import check_handles, edit
    from shellpga.core.errors import ParameterError

    output = _check_mesh_output(args.output)
    projected = _check_mesh_output(args.projected) if args.projected else None
    ids, positions, file_level = _load_handles(args.handles)
    level = args.level or file_level or "full"
    space = _load_space(args.model)
    m = space.model
    try:  # the same checks edit() makes, here to name the file
        ids, positions = check_handles(ids, positions, m.vertices)
    except ParameterError as exc:
        raise ParameterError(f"{tried(args.handles)}: {exc}") from None
    result = edit(space, ids, positions, level=level)
    faces = m.coarse_faces if level == "coarse" and space.is_multiresolution else m.faces
    proj = result.projection
    mean = np.asarray(m.mean if level == "full" else space.coarse_polyhedron.mean)
    out = {
        "alpha": [float(a) for a in proj.alpha],
        "rho": float(proj.rho),
        "residual": float(proj.residual),
        "handles": int(ids.size),
        "rounds": int(result.rounds),
        "converged": bool(result.converged),
        "level": level,
        "vertices": int(result.shape.shape[0]),
        # the edit against the mean rigidly placed onto it (0: the handles moved rigidly)
        "change_from_mean_rms": _aligned_rms(result.shape, mean, faces),
        "seconds": float(result.seconds),
        "model_id": space.digest,
        "written": _write_mesh(output, result.shape, faces),
    }
    if projected is not None:
        out["projected_written"] = _write_mesh(projected, proj.aligned_mesh, faces)
    if not result.converged:
        print(
            f"shellpga: warning: the edit stopped after {result.rounds} rounds before its "
            "alternation settled; the mesh meets the handles, its distance to the model may "
            "still shrink",
            file=sys.stderr,
        )
    return out


def _aligned_rms(x, reference, faces) -> float:
    """RMS vertex distance of x from `reference` rigidly aligned onto it."""
    import numpy as np
    from shellpga.core import align_rigidly

    if x.shape != reference.shape:
        return float("nan")
    aligned = align_rigidly(reference, x, faces)
    return float(np.sqrt(np.mean(np.sum((aligned - x) ** 2, axis=1))))


# --- fit ----------------------------------------------------------------------------------------


def _frames_bar(total: int, quiet: bool):
    """A tqdm bar over fitted frames, showing the last frame's marker RMS; (callback, close)."""
    from tqdm import tqdm

    bar = tqdm(total=total, desc="fit", unit="frame", disable=quiet, file=sys.stderr, leave=False)

    def progress(done: int, total: int, marker_rms: float):
        bar.set_postfix(marker_rms=f"{marker_rms:.3e}", refresh=False)
        bar.update(done - bar.n)

    return progress, bar.close


def _warn_on_scale(markers, space, layout) -> str | None:
    """A warning when the markers span a very different size from the model's mean at the
    markers (the usual sign of markers in mm against a model in m, or the reverse)."""
    import warnings

    import numpy as np

    points = layout.positions(space.model.mean, space.model.faces)
    model_size = float(np.ptp(points, axis=0).max())
    with warnings.catch_warnings():  # a frame of gaps only: its extent is NaN, left out below
        warnings.simplefilter("ignore", RuntimeWarning)
        extent = (np.nanmax(markers, axis=1) - np.nanmin(markers, axis=1)).max(axis=1)
    extent = extent[np.isfinite(extent)]
    if extent.size == 0 or model_size <= 0:
        return None
    ratio = float(np.median(extent)) / model_size
    if ratio == 0 or 1 / UNITS_WARNING_RATIO <= ratio <= UNITS_WARNING_RATIO:
        return None
    return (
        f"the markers span {ratio:.3g} times the model's size at those markers; "
        "markers must be in the model's units (see --units and --source-units)"
    )


def cmd_fit(args) -> dict:
    import numpy as np
    from shellpga.core import (
        FitOptions,
        Fitter,
        MarkerLayout,
        load_marker_frames,
        save_sequence,
    )
    from shellpga.core.errors import ConvergenceError, MarkerFileError, ShellPGAError

    tracking = {} if args.tracking is None else {"tracking": True, "tracking_radius": args.tracking}
    # bad gamma, level or radius: fail first
    options = FitOptions(gamma=args.gamma, level=args.level, **tracking)
    space = _load_space(args.model)
    layout = MarkerLayout.from_json(args.layout)
    fitter = Fitter(space, layout, options)  # checks the layout against the model's mesh
    path = Path(args.recording)
    kind = path.suffix.lower().lstrip(".")
    # .npy files have no labels (markers in layout order); .csv and .c3d labels are selected by the
    # layout's names when it has them.
    names = layout.names if kind != "npy" else None
    units = args.units or "m"
    recording = load_marker_frames(path, names=names, units=units, source_units=args.source_units)
    markers = recording.positions
    if recording.L != layout.L:
        raise MarkerFileError(
            f"{path.name}: {recording.L} markers per frame, the layout has {layout.L}"
        )
    present = recording.present
    if args.no_gaps and not present.all():
        k, l = (int(i) for i in np.argwhere(~present)[0])
        raise MarkerFileError(
            f"{path.name}: frame {k}, marker {l} is missing (NaN or empty; "
            f"{int((~present).sum())} samples in all) and --no-gaps is given"
        )
    few = present.sum(axis=1) < 3
    if few.any():
        k = int(np.argmax(few))
        raise MarkerFileError(
            f"{path.name}: frame {k} has {int(present[k].sum())} markers present; at least 3 "
            f"(not on one line) are needed to place the mesh ({int(few.sum())} such frames)"
        )
    warning = _warn_on_scale(markers, space, layout)
    if warning:
        print(f"shellpga: warning: {warning}", file=sys.stderr)
    output = _prepare_output_folder(args.output)  # before the fit, which may be long

    sequence = fitter.new_sequence()
    bar, close = _frames_bar(recording.frames, args.quiet or args.json)
    start = time.perf_counter()

    def on_retry(message):
        print(
            f"shellpga: warning: {path.name}: frame {sequence.frames}: {message}", file=sys.stderr
        )

    tracked = 0  # frames solved on the last exact frame's linearisation (--tracking)
    try:  # Fitter.fit_frames, frame by frame here to count the tracked frames
        for k, frame in enumerate(markers):
            f = fitter.fit_with_retries(frame, not args.no_gaps, on_retry)
            sequence.append(
                f.alpha, f.rho, f.rigid, f.marker_rms, f.fit_residual, f.seconds, f.flags, f.message
            )
            tracked += bool(f.tracked)
            bar(k + 1, recording.frames, float(f.marker_rms))
    except ShellPGAError as exc:  # name the frame: the core's message speaks of "the frame"
        message = f"{path.name}: frame {sequence.frames}: {exc}"
        if isinstance(exc, ConvergenceError):
            raise ConvergenceError(message, exc.report) from exc
        raise type(exc)(message) from exc
    finally:
        close()
    seconds = time.perf_counter() - start
    try:
        save_sequence(sequence, output)
    except OSError as exc:
        raise ShellPGAError(f"{output}: cannot write sequence ({exc.strerror or exc})") from exc
    missing = int((~present).sum())
    return {
        "frames": sequence.frames,
        # how the frames were solved: on the linearisation (--tracking), or by the full fit
        "frames_tracked": tracked,
        "frames_exact": sequence.frames - tracked,
        "markers": layout.L,
        "missing_samples": missing,
        "seconds": seconds,
        "seconds_per_frame": float(np.mean(sequence.seconds)),
        "marker_rms": float(np.mean(sequence.marker_rms)),
        "marker_rms_max": float(np.max(sequence.marker_rms)),
        "fit_residual": float(np.mean(sequence.fit_residual)),
        "gamma": options.gamma,
        "level": options.level,
        "tracking_radius": args.tracking,
        "units": recording.units if (args.units or kind == "c3d") else None,
        "source_units": recording.source_units if (args.source_units or kind == "c3d") else None,
        "rate": recording.rate,
        "model_id": space.digest,
        **({"warning": warning} if warning else {}),
        "written": str(output),
    }


# --- reconstruct --------------------------------------------------------------------------------


def _parse_alpha(text: str) -> list[float]:
    from shellpga.core.errors import ParameterError

    values = []
    for item in text.split(","):
        try:
            values.append(float(item))
        except ValueError:
            raise ParameterError(
                f"--alpha takes comma-separated numbers (a1,a2,...), got {item.strip()!r}"
            ) from None
    return values


def _load_sequence(path):
    from shellpga.core import load_sequence
    from shellpga.core.errors import SequenceFileError

    try:
        return load_sequence(path)
    except OSError as exc:
        raise SequenceFileError(
            f"{tried(path)}: cannot read sequence file ({exc.strerror or exc})"
        ) from exc


def cmd_reconstruct(args) -> dict:
    from shellpga.core import reconstruct, reconstruct_frame
    from shellpga.core.errors import ParameterError

    if args.sequence is not None:
        if args.alpha is not None or args.rho is not None:
            raise ParameterError("give a sequence with --frame, or --alpha (and --rho), not both")
        if args.frame is None:
            raise ParameterError("--frame K is needed with a sequence file")
    elif args.alpha is None:
        raise ParameterError("give a sequence file with --frame K, or --alpha a1,a2,... [--rho R]")
    elif args.frame is not None:
        raise ParameterError("--frame goes with a sequence file, not with --alpha")
    output = _check_mesh_output(args.output)
    space = _load_space(args.model)
    start = time.perf_counter()
    if args.sequence is not None:
        sequence = _load_sequence(args.sequence)
        mesh = reconstruct_frame(space, sequence, args.frame, level=args.level)
        k = args.frame
        out = {
            "frame": k,
            "frames": sequence.frames,
            "alpha": [float(a) for a in sequence.alpha[k]],
            "rho": float(sequence.rho[k]),
            "marker_rms": float(sequence.marker_rms[k]),
        }
    else:
        alpha = _parse_alpha(args.alpha)
        rho = 1.0 if args.rho is None else args.rho
        mesh = reconstruct(space, alpha, rho, level=args.level)
        out = {"alpha": alpha, "rho": rho}
    out |= {
        "level": args.level,
        "vertices": space.model.vertices,
        "seconds": time.perf_counter() - start,
        "written": _write_mesh(output, mesh, space.model.faces),
    }
    return out


# --- registration -------------------------------------------------------------------------------


def add_commands(sub) -> None:
    """Register project, edit, fit, markers and reconstruct on the `shellpga` sub-parser collection."""
    p = sub.add_parser(
        "project",
        help="project a mesh onto a model: its coordinates (alpha, rho) and residual",
        description="P[s] of a mesh at the model's input resolution (its connectivity): alpha "
        "(2J weights of the variations and their reflections), rho, and the residual W[s, P[s]] "
        "next to W[s, mean].",
    )
    p.add_argument("model", help="model file (.spga)")
    p.add_argument("mesh", help="mesh with the model's input connectivity (ply, obj, off, stl)")
    p.add_argument(
        "-o", "--output", help="write P[s], rigidly placed onto the input mesh, to this mesh file"
    )
    p.add_argument(
        "--level",
        choices=["full", "fine"],
        default="full",
        help="for -o: 'full' (default) the coarse projection prolonged to the input resolution; "
        "'fine' reconstruct(alpha, rho) solved again on the input mesh (slower), moved by the same "
        "rigid motion onto the input",
    )
    p.add_argument(
        "--metric",
        choices=["energy", "vertex"],
        default="energy",
        help="what the local projection minimises: 'energy' (default) W, the paper's; 'vertex' "
        "the vertex distance after rigid alignment (closer in vertex terms, more elastic energy; "
        "the JSON then also has vertex_distance and mean_vertex_distance, coarse level)",
    )
    p.set_defaults(run=cmd_project)

    p = sub.add_parser(
        "edit",
        help="edit with handles: the shape nearest the model that meets them",
        description="Model-based editing (eq. 21): the mesh that puts the handle vertices "
        "exactly where the handle file says and is otherwise as close to the model as it can be "
        "(W[s, P[s]] smallest), with its model coordinates (alpha, rho). Moving every handle by "
        "one rigid motion gives the mean so moved (alpha = 0): hold some handles and move others "
        "to deform it.",
        epilog='Handle file (the body of the REST edit request): {"handle_ids": [0, 4, 8, 180], '
        '"handle_positions": [[x, y, z], ...]}, at least 3 vertex ids of the model\'s input mesh '
        "(not on one line) and one target point per id, in the model's frame or any other (the "
        'result is placed onto the handles); optionally "level".',
    )
    p.add_argument("model", help="model file (.spga)")
    p.add_argument(
        "--handles",
        required=True,
        metavar="HANDLES",
        help="handle file (JSON): vertex ids and their target positions (see below)",
    )
    p.add_argument("-o", "--output", required=True, help="mesh file for the edited shape")
    p.add_argument(
        "--projected",
        default=None,
        metavar="FILE",
        help="also write P[s], the model shape nearest the edit, placed onto it, to this mesh file",
    )
    p.add_argument(
        "--level",
        choices=["full", "coarse"],
        default=None,
        help="'full' (default): solved on the input mesh; 'coarse': on the coarse mesh (faster; "
        "every handle must be a vertex the decimation kept), the output is coarse",
    )
    p.set_defaults(run=cmd_edit)

    p = sub.add_parser(
        "fit",
        help="fit a model to recorded marker frames, into a sequence file",
        description="Fits every frame of a marker recording (eq. 22), warm-started from the last "
        "frame, and writes the compressed sequence (alpha, rho, rigid motion per frame). Markers "
        "must be in the model's units (those of the meshes it was built from).",
    )
    p.add_argument("model", help="model file (.spga)")
    p.add_argument(
        "recording",
        metavar="markers",
        help="marker frames: .npy (frames, L, 3) in layout order, .csv (3 columns per marker) or "
        ".c3d (markers picked by the layout's names)",
    )
    p.add_argument(
        "--markers",
        dest="layout",
        required=True,
        metavar="LAYOUT",
        help='marker layout JSON: {"vertex_ids": [...]} or {"face_ids": [...], '
        '"barycentric": [...]}, optionally "names" (to select labelled columns)',
    )
    p.add_argument("-o", "--output", required=True, help="sequence file to write (.npz)")
    p.add_argument(
        "--gamma",
        type=float,
        default=1.0,
        help="weight of W[s, P[s]] against squared marker distances (default 1)",
    )
    p.add_argument(
        "--level",
        choices=["coarse", "full"],
        default="coarse",
        help="mesh the fit runs on: the model's coarse mesh (default, fast) or its input mesh",
    )
    p.add_argument(
        "--tracking",
        type=float,
        default=None,
        metavar="RADIUS",
        help="solve a frame on the last exactly fitted frame's linearisation (far cheaper than "
        "an exact fit; figures in BENCHMARKS.md) while that moves the model shape by at most "
        "RADIUS times its bounding-box "
        "diagonal, RMS (e.g. 0.01; coarse level only; default: every frame fitted exactly)",
    )
    p.add_argument(
        "--units",
        choices=["m", "cm", "mm"],
        default=None,
        help="units of the model's meshes, which the markers are converted to (default: m for "
        ".c3d files, which declare their units; .npy and .csv values are taken as they are). It "
        "must match the units the model was built in",
    )
    p.add_argument(
        "--source-units",
        choices=["m", "cm", "mm"],
        default=None,
        help="units the marker file is in (.npy and .csv declare none: default --units; for "
        ".c3d this overrides POINT:UNITS)",
    )
    p.add_argument(
        "--no-gaps",
        action="store_true",
        help="a NaN (or empty) sample is an error; by default it is a gap, left out of its frame",
    )
    p.set_defaults(run=cmd_fit)

    p = sub.add_parser(
        "markers",
        help="marker frames taken from meshes' vertices, for `fit` (no motion capture needed)",
        description="Writes one marker frame per mesh: the positions a marker layout picks on "
        "each mesh (vertices, or barycentric points of faces), in the meshes' frame and units, "
        "optionally with linearly interpolated frames between consecutive meshes and Gaussian "
        "noise. The meshes share one connectivity, the model's input connectivity for a fit "
        "(e.g. a dataset's meshes: GET /v1/datasets/{id}/meshes/{i}).",
        epilog="Output by suffix: .npy (frames, L, 3), what `shellpga fit` and POST "
        "/v1/fits/{id}/recording read; .csv one row per frame under a '<name>_x,<name>_y,"
        '<name>_z\' header (names from the layout, else M0, M1, ...); .json {"frames": [...]}, '
        "the body of POST /v1/fits/{id}/frames.",
    )
    p.add_argument(
        "meshes", nargs="+", help="mesh files of one connectivity, or folders of them (in order)"
    )
    p.add_argument(
        "--layout",
        required=True,
        metavar="LAYOUT",
        help='marker layout JSON (as for `fit --markers`): {"vertex_ids": [...]} or '
        '{"face_ids": [...], "barycentric": [...]}, optionally "names"',
    )
    p.add_argument(
        "-o", "--output", required=True, help="marker file to write (.npy, .csv or .json)"
    )
    p.add_argument(
        "--steps",
        type=int,
        default=1,
        metavar="N",
        help="N frames from each mesh to the next (N - 1 of them linearly interpolated marker "
        "positions; default 1: one frame per mesh)",
    )
    p.add_argument(
        "--noise",
        type=float,
        default=0.0,
        metavar="S",
        help="add Gaussian noise of standard deviation S (the meshes' units) to every coordinate "
        "(default 0)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the noise (default 0)")
    p.set_defaults(run=cmd_markers)

    p = sub.add_parser(
        "reconstruct",
        help="a frame of a fitted sequence, or (alpha, rho), as a mesh",
        description="With a sequence: the mesh of frame K placed on its markers. With --alpha "
        "(and --rho): the shape they name, in the model's frame.",
    )
    p.add_argument("model", help="model file (.spga)")
    p.add_argument("sequence", nargs="?", help="sequence file written by `shellpga fit` (.npz)")
    p.add_argument("--frame", type=int, default=None, help="frame K of the sequence (0-based)")
    p.add_argument(
        "--alpha",
        default=None,
        help="or: 2J comma-separated weights a1,a2,... (>= 0, sum <= 1; order p_-J..p_-1, "
        "p_1..p_J, as `project` prints them)",
    )
    p.add_argument("--rho", type=float, default=None, help="with --alpha: the scale (default 1)")
    p.add_argument("-o", "--output", required=True, help="mesh file to write")
    p.add_argument(
        "--level",
        choices=["full", "fine"],
        default="full",
        help="'full' (default): solved on the coarse mesh and prolonged; 'fine': solved again on "
        "the input mesh (slower)",
    )
    p.set_defaults(run=cmd_reconstruct)
