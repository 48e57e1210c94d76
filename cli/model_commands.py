"""`shellpga build | info | export | mean`: building PGA models, inspecting and sampling them."""

from __future__ import annotations

import os
import re
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from . import mesh_limit

MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl")


def tried(path) -> str:
    """The full path a file was looked for at (what a message about a missing file names)."""
    return os.path.abspath(path)


def load_model_file(path):
    """The `ShapeModel` of a model file; a missing or unreadable file is a `ModelFileError` that
    names the full path tried."""
    from shellpga.core import load_model
    from shellpga.core.errors import ModelFileError

    try:
        return load_model(path)
    except OSError as exc:
        raise ModelFileError(
            f"{tried(path)}: cannot read model file ({exc.strerror or exc})"
        ) from exc


def _natural_key(path: Path):
    """cactus2 before cactus10."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def mesh_paths(items) -> list[Path]:
    """Mesh files from a list of files and folders (a folder: its mesh files, naturally sorted)."""
    from shellpga.core.errors import MeshFormatError

    paths: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(
                (
                    f
                    for f in p.iterdir()
                    if f.is_file()
                    and any(
                        f.name.lower().endswith(s + z) for s in MESH_SUFFIXES for z in ("", ".gz")
                    )
                ),
                key=_natural_key,
            )
            if not found:
                raise MeshFormatError(
                    f"{p}: folder holds no mesh files ({', '.join(MESH_SUFFIXES)})"
                )
            paths += found
        else:
            paths.append(p)
    return paths


def _stage_bar(quiet: bool):
    """A tqdm bar over the build's overall fraction with the stage as its description."""
    from tqdm import tqdm

    bar = tqdm(
        total=1.0,
        disable=quiet,
        file=sys.stderr,
        bar_format="{desc:<14} {percentage:3.0f}%|{bar}| {elapsed}<{remaining}",
        leave=False,
    )

    def progress(stage: str, fraction: float):
        bar.set_description_str(stage)
        bar.n = round(fraction, 4)
        bar.refresh()

    return progress, bar.close


def _build_options(args, **extra):
    from shellpga.core import BuildOptions, NewtonOptions

    return BuildOptions(
        K=args.K,
        coarse_vertices=None if args.coarse in (None, 0) else args.coarse,
        mu=args.mu,
        lam=args.lam,
        eta=args.eta,
        length_scale=None if args.length_scale == "auto" else args.length_scale,
        newton=NewtonOptions(
            tol=args.tol,
            max_iter=BuildOptions().newton.max_iter if args.max_iter is None else args.max_iter,
            backend=args.solver,
        ),
        **extra,
    )


@contextmanager
def _executor(args):
    """The build's executor: threads in this process, or the Dask cluster of `--dask` (a
    LocalCluster of `local:N` is started here and closed after the build)."""
    from shellpga.core import LocalExecutor
    from shellpga.core.errors import ParameterError

    if not args.dask:
        yield LocalExecutor(args.workers)
        return
    if args.workers != 1:
        raise ParameterError("--workers sets threads of the local executor; with --dask, omit it")
    from shellpga.core import DaskExecutor

    with DaskExecutor.connect(args.dask) as executor:
        yield executor


def cmd_build(args) -> dict:
    from shellpga.core import build_model, load_mesh_set, save_model
    from shellpga.core.errors import ConvergenceError

    paths = mesh_paths(args.meshes)
    shapes, topology = load_mesh_set(paths, max_decompressed_bytes=mesh_limit())
    options = _build_options(
        args,
        J=args.J,
        variance=args.variance,
        fine_relaxation=args.fine_relaxation,
        modes_by=args.modes_by,
        name=args.name or Path(args.output).stem,
    )
    progress, close = _stage_bar(args.quiet or args.json)
    try:
        with _executor(args) as executor:
            model = build_model(shapes, topology.faces, options, executor, progress)
    except ConvergenceError as exc:
        raise _with_input_names(exc, paths) from exc
    finally:
        close()
    digest = save_model(model, args.output)
    return {**_summary(model), "digest": digest, "written": str(args.output)}


def _with_input_names(exc, paths):
    """The build's error with the file of each "input shape i" it names: the user's own names."""
    from shellpga.core.errors import ConvergenceError

    named = sorted({int(i) for i in re.findall(r"input shape (\d+)", str(exc))})
    files = [f"input shape {i} is {paths[i]}" for i in named if 0 <= i < len(paths)]
    if not files:
        return exc
    return ConvergenceError(f"{exc} ({'; '.join(files)})", exc.report)


def _summary(model) -> dict:
    from shellpga.core import BuildReport

    report = BuildReport.of(model)
    return {
        "name": model.name,
        "n": model.n,
        "vertices": model.vertices,
        "coarse_vertices": model.coarse_vertices,
        "K": model.K,
        "J": model.J,
        "modes_by": report.modes_by,
        "eigenvalues": [float(v) for v in model.eigenvalues[: max(model.J, 1)]],
        "compactness": [float(c) for c in model.compactness[: model.J]],
        "energy": report.energy,
        "arm_residual": report.arm_residual,
        "mean_residual": report.mean_residual,
        # arm nodes / variations whose reflection at the mean is the variational approximation
        "approximate_reflections": {
            k: v for k, v in report.approximate_reflections.items() if k != "reasons"
        },
        **model.energy_params,
        "seconds": report.seconds,
        "stage_seconds": report.stage_seconds,
    }


def cmd_info(args) -> dict:
    from shellpga.core import model_digest

    model = load_model_file(args.model)
    return {
        **_summary(model),
        "all_eigenvalues": [float(v) for v in model.eigenvalues],
        "digest": model_digest(model),
        "file_bytes": Path(args.model).stat().st_size,
    }


def cmd_export(args) -> dict:
    from shellpga.core import principal_geodesic_point, save_mesh
    from shellpga.core.errors import ParameterError

    what = args.what
    if what[0] == "mean" and len(what) == 1:
        j, t = None, 0.0
    elif what[0] == "variation" and len(what) == 2 and what[1].lstrip("+-").isdigit():
        j, t = int(what[1]), args.t
    else:
        raise ParameterError("--what takes 'mean' or 'variation J' (J = 1 .. the model's J)")
    model = load_model_file(args.model)
    start = time.perf_counter()
    x = model.mean if j is None else principal_geodesic_point(model, j, t)
    save_mesh(args.output, x, model.faces)
    return {
        "what": "mean" if j is None else "variation",
        "j": j,
        "t": t,
        "vertices": model.vertices,
        "written": str(args.output),
        "seconds": time.perf_counter() - start,
    }


def cmd_mean(args) -> dict:
    from shellpga.core import load_mesh_set, multiresolution_mean, save_mesh

    shapes, topology = load_mesh_set(mesh_paths(args.meshes), max_decompressed_bytes=mesh_limit())
    progress, close = _stage_bar(args.quiet or args.json)
    start = time.perf_counter()
    try:
        with _executor(args) as executor:
            result = multiresolution_mean(
                shapes, topology.faces, _build_options(args), executor, progress
            )
    finally:
        close()
    spider = result.spider
    out = {
        "n": shapes.shape[0],
        "vertices": topology.n_vertices,
        "coarse_vertices": result.decimation.n_vertices,
        "K": spider.K,
        "energy": result.energy_value,
        "arm_residual": float(spider.arm_residuals.max()),
        "mean_residual": spider.mean_residual,
        "length_scale": result.energy.length_scale,
        "seconds": time.perf_counter() - start,
        "stage_seconds": result.seconds,
    }
    if args.output:
        save_mesh(args.output, result.mean, topology.faces)
        out["written"] = str(args.output)
    return out


def add_commands(sub, add_energy_params, add_newton_params) -> None:
    """Register build, info, export and mean on the `shellpga` sub-parser collection."""

    def add_mean_params(p, coarse_default):
        p.add_argument(
            "meshes", nargs="+", help="mesh files of one connectivity, or folders of them"
        )
        p.add_argument("--K", type=int, default=4, help="geodesic steps per arm (default 4)")
        p.add_argument(
            "--coarse",
            type=int,
            default=coarse_default,
            help="vertex count to decimate all inputs to (0: none; default %(default)s)",
        )
        p.add_argument(
            "--workers", type=int, default=1, help="threads for the independent tasks (default 1)"
        )
        p.add_argument(
            "--dask",
            default=None,
            metavar="CLUSTER",
            help="run the independent tasks on a Dask cluster: a scheduler address "
            "(tcp://host:8786) or local:N (a LocalCluster of N worker processes)",
        )
        add_energy_params(p)
        add_newton_params(p)
        p.set_defaults(max_iter=200)  # many distant poses: see BuildOptions.newton

    p = sub.add_parser("build", help="build a PGA model (Fréchet mean, Gram matrix, variations)")
    add_mean_params(p, 1000)
    p.add_argument("--J", type=int, default=None, help="number of modes (default min(10, n - 1))")
    p.add_argument(
        "--variance", type=float, default=None, help="or: smallest J capturing this fraction"
    )
    p.add_argument("--fine-relaxation", action="store_true", help="relax at the input resolution")
    p.add_argument(
        "--modes-by",
        choices=("energy", "vertex"),
        default="energy",
        help="inner product that orders the modes: energy (eq. 11, the paper's) or vertex "
        "(lumped-mass L2, linear PCA's: large vertex motions come earlier)",
    )
    p.add_argument("--name", default=None, help="model name (default: the output file's stem)")
    p.add_argument("-o", "--output", required=True, help="model file to write (.spga)")
    p.set_defaults(run=cmd_build)

    p = sub.add_parser(
        "info",
        help="summary of a model file",
        description="Sizes, energy parameters, eigenvalues, compactness, build residuals and "
        "timings of a model file, and its content digest (the model's id on a server).",
    )
    p.add_argument("model", help="model file (.spga)")
    p.set_defaults(run=cmd_info)

    p = sub.add_parser(
        "export",
        help="the mean, or a shape along a principal geodesic, as a mesh",
        description="Writes the model's mean, or the shape at position t on its j-th principal "
        "geodesic (t = 1: p_j, -1: its reflection p_-j, 0: the mean; beyond extrapolates), at "
        "the input resolution.",
    )
    p.add_argument("model", help="model file (.spga)")
    p.add_argument(
        "--what", nargs="+", default=["mean"], metavar="WHAT", help="'mean' or 'variation J'"
    )
    p.add_argument(
        "--t", type=float, default=1.0, help="position on the principal geodesic (1: p_J, -1: p_-J)"
    )
    p.add_argument("-o", "--output", required=True, help="mesh file to write")
    p.set_defaults(run=cmd_export)

    p = sub.add_parser("mean", help="discrete Fréchet mean of a set of meshes")
    add_mean_params(p, 0)
    p.add_argument("-o", "--output", help="mesh file for the mean")
    p.set_defaults(run=cmd_mean)
