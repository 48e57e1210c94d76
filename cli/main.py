"""The `shellpga` command line: shell energies, geodesics and interpolation between meshes, a
self-contained demo, PGA shape models (build, info, export, mean), their use (project, edit, fit,
reconstruct), marker frames taken from meshes (markers) and the HTTP/gRPC service (serve)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from . import enable_kernel_cache, model_commands, serve_command, use_commands

EXIT_INPUT = 2  # bad input or parameters
EXIT_SOLVER = 3  # a solve did not converge


def length_scale_from_args(args, shapes, topology) -> float:
    """--length-scale: a number, or 'auto': sqrt of the mean area of `shapes` (n, M, 3)."""
    from shellpga.core import reference_length

    if args.length_scale == "auto":
        return reference_length(shapes, topology.faces)
    return float(args.length_scale)


def _energy_from_args(args, topology, shapes):
    from shellpga.core import ShellEnergy

    return ShellEnergy(
        topology,
        mu=args.mu,
        lam=args.lam,
        eta=args.eta,
        length_scale=length_scale_from_args(args, shapes, topology),
    )


def _load_pair(args):
    from shellpga.core import load_mesh_set

    from . import mesh_limit

    shapes, topology = load_mesh_set([args.a, args.b], max_decompressed_bytes=mesh_limit())
    return shapes[0], shapes[1], topology


def _newton_progress(desc: str, quiet: bool):
    """A tqdm bar over Newton iterations showing energy and gradient norm: (callback, close,
    stage), stage(name) naming the solve that follows in the bar (its count from 0 again)."""
    from tqdm import tqdm

    bar = tqdm(desc=desc, unit="it", disable=quiet, file=sys.stderr, leave=False)

    def callback(report):
        bar.n = report.iterations
        bar.set_postfix(energy=f"{report.energy:.6e}", grad=f"{report.gradient_norm:.2e}")

    def stage(name: str):
        bar.reset()
        bar.set_description(f"{desc} ({name})")

    return callback, bar.close, stage


#: --coarse auto: geodesics between meshes above twice this many vertices are solved coarse to
#: fine from this many (docs/design.md, "Coarse to fine for far poses"); a full-resolution
#: geodesic that fails on a mesh above this many suggests --coarse with it.
AUTO_COARSE_VERTICES = 1000


def _coarse_vertices(text: str):
    """--coarse: 'auto', or a vertex count (0: full resolution only)."""
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected 'auto' or a vertex count, got {text!r}"
        ) from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"a vertex count must be >= 0, got {value}")
    return value


def _resolved_coarse(args, n_vertices: int) -> int | None:
    """The coarse vertex count a geodesic is solved from, None for full resolution only."""
    coarse = getattr(args, "coarse", None)
    if coarse == "auto":
        return AUTO_COARSE_VERTICES if n_vertices > 2 * AUTO_COARSE_VERTICES else None
    return coarse or None


def _solve_geodesic(energy, a, b, args, label: str):
    """The K-geodesic from a to b with the CLI's options, a progress bar while Newton runs; with
    --coarse N (below the mesh's vertex count) solved coarse to fine (`multiresolution_geodesic`).
    Returns (geodesic, the coarse solve's summary or None)."""
    from shellpga.core import (
        COARSE_TO_FINE_MAX_ITER,
        geodesic,
        multiresolution_geodesic,
    )
    from shellpga.core.errors import ConvergenceError

    callback, close, stage = _newton_progress(label, args.quiet or args.json)
    M = energy.topology.n_vertices
    coarse = _resolved_coarse(args, M)
    try:
        if coarse is None or coarse >= M:
            try:
                g = geodesic(
                    energy, a, b, args.K, init=args.init, options=_options(args), callback=callback
                )
            except ConvergenceError as exc:
                if M <= AUTO_COARSE_VERTICES:
                    raise
                hint = f"between far poses try coarse to fine: --coarse {AUTO_COARSE_VERTICES}"
                raise ConvergenceError(f"{exc}; {hint}", exc.report) from exc
            return g, None
        options = _options(args, COARSE_TO_FINE_MAX_ITER)
        result = multiresolution_geodesic(
            energy, a, b, args.K, coarse, args.init, options, callback, on_stage=stage
        )
        summary = {
            "vertices": result.decimation.n_vertices,
            "iterations": result.coarse.report.iterations,
            "seconds": result.seconds,
        }
        return result.geodesic, summary
    finally:
        close()


def cmd_energy(args) -> dict:
    a, b, topology = _load_pair(args)
    energy = _energy_from_args(args, topology, np.stack([a, b]))
    membrane, bending = energy.energy_parts(a, b)
    return {
        "energy": membrane + bending,
        "membrane": membrane,
        "bending": bending,
        "vertices": topology.n_vertices,
        "faces": topology.n_faces,
        **energy.params,
    }


def _write_shapes(directory: Path, shapes, faces, stem: str, fmt: str):
    from shellpga.core import save_mesh

    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, x in shapes:
        path = directory / f"{stem}_{k}.{fmt}"
        save_mesh(path, x, faces)
        paths.append(str(path))
    return paths


def _options(args, default_cap: int | None = None):
    """NewtonOptions of --tol, --solver and --max-iter (default: `default_cap`, else the
    geodesic cap)."""
    from shellpga.core import GEODESIC_MAX_ITER, NewtonOptions

    default = GEODESIC_MAX_ITER if default_cap is None else default_cap
    cap = default if args.max_iter is None else args.max_iter
    return NewtonOptions(tol=args.tol, max_iter=cap, backend=args.solver)


def cmd_geodesic(args) -> dict:
    a, b, topology = _load_pair(args)
    energy = _energy_from_args(args, topology, np.stack([a, b]))
    start = time.perf_counter()
    g, coarse = _solve_geodesic(energy, a, b, args, f"K={args.K} geodesic")
    seconds = time.perf_counter() - start
    out = {
        "path_energy": g.path_energy,
        "distance": g.distance,
        "iterations": g.report.iterations,
        "residual": g.residual,
        # the gradient at its round-off floor, above --tol, counts as converged (said here)
        "converged_by": "round-off floor" if g.report.round_off_floor else "tolerance",
        "seconds": seconds,
        "K": g.K,
        "init": args.init,
        "vertices": topology.n_vertices,
        "coarse": coarse,
        "timings": {
            k: getattr(g.report, f"seconds_{k}")
            for k in ("assembly", "factorisation", "solve", "line_search")
        },
    }
    if args.output:
        inner = [(k, g.nodes[k]) for k in range(1, g.K)]
        out["written"] = _write_shapes(
            Path(args.output), inner, topology.faces, "node", args.format
        )
    return out


def cmd_interpolate(args) -> dict:
    from shellpga.core import save_mesh

    a, b, topology = _load_pair(args)
    energy = _energy_from_args(args, topology, np.stack([a, b]))
    start = time.perf_counter()
    g, _ = _solve_geodesic(energy, a, b, args, f"K={args.K} geodesic")
    shape = g.at(args.t, _options(args))
    save_mesh(args.output, shape, topology.faces)
    return {
        "t": args.t,
        "K": args.K,
        "energy_from_start": energy.energy(a, shape),
        "seconds": time.perf_counter() - start,
        "written": str(args.output),
    }


def cmd_demo(args) -> dict:
    """Generated tubes: the geodesic from the straight to the most bent one, and extrapolation."""
    from shellpga.core import Topology, demo_tubes, linear_blend, path_energy, save_mesh

    shapes, faces = demo_tubes(n=args.n)
    topology = Topology.from_faces(faces, shapes.shape[1])
    energy = _energy_from_args(args, topology, shapes)
    a, b = shapes[0], shapes[-1]
    start = time.perf_counter()
    g, _ = _solve_geodesic(energy, a, b, args, f"demo: K={args.K} geodesic")
    blend = linear_blend(a, b, np.arange(args.K + 1) / args.K, faces)
    beyond = g.at(1.25)
    out = {
        "shapes": int(shapes.shape[0]),
        "vertices": topology.n_vertices,
        "faces": topology.n_faces,
        "K": g.K,
        "path_energy": g.path_energy,
        "linear_blend_path_energy": path_energy(energy, blend),
        "iterations": g.report.iterations,
        "residual": g.residual,
        "extrapolated_t": 1.25,
        "energy_end_to_extrapolated": energy.energy(b, beyond),
        "seconds": time.perf_counter() - start,
    }
    if args.output:
        d = Path(args.output)
        d.mkdir(parents=True, exist_ok=True)
        for i, x in enumerate(shapes):
            save_mesh(d / f"tube_{i}.ply", x, faces)
        for k in range(g.K + 1):
            save_mesh(d / f"geodesic_{k}.ply", g.nodes[k], faces)
        save_mesh(d / "extrapolated_1.25.ply", beyond, faces)
        out["written"] = str(d)
    return out


def _add_energy_params(p):
    p.add_argument("--mu", type=float, default=1.0, help="membrane shear weight (default 1)")
    p.add_argument("--lam", type=float, default=1.0, help="membrane area weight (default 1)")
    p.add_argument("--eta", type=float, default=1e-3, help="bending weight (default 1e-3)")
    p.add_argument(
        "--length-scale",
        type=_length_scale_arg,
        default="auto",
        metavar="L",
        help="the energy's unit of length: 'auto' (the default: sqrt of the meshes' mean area, "
        "so that results do not depend on the meshes' units) or a length in mesh units (1: the "
        "meshes' own units, GOAST's convention)",
    )


def _length_scale_arg(text: str):
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'auto' or a number > 0, got {text!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"'auto' or a number > 0, got {text!r}")
    return value


def _add_solver_params(p):
    p.add_argument("--K", type=int, default=4, help="number of geodesic steps (default 4)")
    p.add_argument(
        "--init",
        choices=["rotation", "linear", "nric"],
        default="rotation",
        help="starting path: rotation-aware blend (default), vertex-linear blend, or edge-length and dihedral-angle (NRIC) blend",
    )
    p.add_argument(
        "--coarse",
        type=_coarse_vertices,
        default="auto",
        metavar="N",
        help="solve coarse to fine: first on both meshes decimated together to N vertices, then "
        "at full resolution from that path prolonged; 0: full resolution only; 'auto' (the "
        f"default): N = {AUTO_COARSE_VERTICES} for meshes above {2 * AUTO_COARSE_VERTICES} "
        "vertices, else full resolution only",
    )
    _add_newton_params(p)


def _add_newton_params(p):
    p.add_argument(
        "--tol",
        type=float,
        default=1e-8,
        help="stop when the Euler-Lagrange residual norm is below this (default 1e-8)",
    )
    p.add_argument(
        "--max-iter",
        type=int,
        default=None,
        help="Newton iteration cap (default: 300 for a geodesic at full resolution only, 1000 for "
        "each stage of one solved coarse to fine, 200 for each solve of a mean)",
    )
    p.add_argument("--solver", default=None, help="sparse Cholesky backend (default: best found)")


#: Commands that print no summary, so take no --json (every other command does).
NO_SUMMARY_COMMANDS = frozenset({"serve"})
#: Commands that show a progress bar on stderr (-q turns it off; --json does too).
PROGRESS_COMMANDS = frozenset({"geodesic", "interpolate", "demo", "build", "mean", "fit"})

EPILOG = (
    "Run `shellpga COMMAND --help` for a command's arguments. Exit codes: 0 success, 2 bad input "
    "or parameters (the message names the problem, and the full path of a file it could not "
    "read), 3 a solve that did not converge."
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="shellpga", description=__doc__, epilog=EPILOG)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("energy", help="W[A, B] with its membrane and bending parts")
    p.add_argument("a", help="undeformed mesh (ply, obj, off, stl, optionally .gz)")
    p.add_argument("b", help="deformed mesh, same connectivity")
    _add_energy_params(p)
    p.set_defaults(run=cmd_energy)

    p = sub.add_parser("geodesic", help="discrete K-geodesic from A to B")
    p.add_argument("a", help="start mesh (ply, obj, off, stl, optionally .gz)")
    p.add_argument("b", help="end mesh, same connectivity")
    p.add_argument("-o", "--output", help="directory for the inner shapes")
    p.add_argument("--format", default="ply", choices=["ply", "obj", "off", "stl"])
    _add_energy_params(p)
    _add_solver_params(p)
    p.set_defaults(run=cmd_geodesic)

    p = sub.add_parser("interpolate", help="I(A, B, t) for any real t (t < 0 or > 1 extrapolates)")
    p.add_argument("a", help="mesh at t = 0 (ply, obj, off, stl, optionally .gz)")
    p.add_argument("b", help="mesh at t = 1, same connectivity")
    p.add_argument("--t", type=float, required=True)
    p.add_argument("-o", "--output", required=True, help="output mesh file")
    _add_energy_params(p)
    _add_solver_params(p)
    p.set_defaults(run=cmd_interpolate)

    p = sub.add_parser("demo", help="geodesic and extrapolation on generated bent/twisted tubes")
    p.add_argument("--n", type=int, default=6, help="number of demo tubes")
    p.add_argument("-o", "--output", help="directory for the demo meshes")
    _add_energy_params(p)
    _add_solver_params(p)
    p.set_defaults(run=cmd_demo)

    model_commands.add_commands(sub, _add_energy_params, _add_newton_params)
    use_commands.add_commands(sub)
    serve_command.add_parser(sub)

    for name, p in sub.choices.items():
        p.set_defaults(json=False, quiet=False)  # for commands that do not offer them
        if name not in NO_SUMMARY_COMMANDS:
            p.add_argument("--json", action="store_true", help="print one JSON object")
        if name in PROGRESS_COMMANDS:
            p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    return parser


def _print_human(result: dict):
    for key, value in result.items():
        if isinstance(value, float):
            value = f"{value:.10e}"
        elif isinstance(value, dict) and all(isinstance(v, float) for v in value.values()):
            value = ", ".join(f"{k} {v:.3f}s" for k, v in value.items())  # stage seconds
        elif isinstance(value, dict):
            value = ", ".join(f"{k} {v}" for k, v in value.items())
        elif isinstance(value, list) and value and isinstance(value[0], float):
            value = " ".join(f"{v:.4e}" for v in value)
        print(f"{key:>28}: {value}")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)  # --help and usage errors exit here, before jax loads
    from shellpga.core.errors import ConvergenceError, ShellPGAError, SolverError

    try:
        if args.command != "serve":  # the server points the cache at its own setting
            enable_kernel_cache()
        result = args.run(args)
    except (ConvergenceError, SolverError) as exc:
        print(f"shellpga: solver error: {exc}", file=sys.stderr)
        return EXIT_SOLVER
    except ShellPGAError as exc:
        print(f"shellpga: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except OSError as exc:  # a missing or unreadable file, a folder that cannot be written
        where = os.path.abspath(exc.filename) if exc.filename else ""
        print(f"shellpga: error: {exc.strerror or exc}: {where}", file=sys.stderr)
        return EXIT_INPUT
    if args.json:
        print(json.dumps(result))
    else:
        _print_human(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
