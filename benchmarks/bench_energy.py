"""Time the shell energy kernels on cactus0 -> cactus1 (5261 vertices, 10518 faces).

    .venv/bin/python benchmarks/bench_energy.py [--repeat 10] [--json [PATH]] [--baseline PATH]
                                                [--use-cache] [--shapes S T]

For each of W, W_,1, W_,2, the assembled sparse W_,22 and W_,12 (CSR, as the solvers get them) and
`hessian_blocks` with all three blocks, prints the first call (tracing + XLA compilation + one run)
separately from the median and the minimum of --repeat further calls, in wall-clock and process CPU
time (the machine may be shared; XLA may use several threads). The kernels' executables are not
kept or loaded unless --use-cache is given (the CLI's folder, SHELLPGA_JAX_CACHE), so the first
call is a true compile; with it, the first call may be a load from that folder. With
--baseline (a file written earlier by --json) the table gains the ratios now / baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _data import data_file  # noqa: E402

SHAPES = ("goast/cactus/cactus0.ply", "goast/cactus/cactus1.ply")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--repeat", type=int, default=10, help="timed calls after the first (default 10)"
    )
    p.add_argument(
        "--json",
        nargs="?",
        const="-",
        default=None,
        metavar="PATH",
        help="write the results as JSON (to PATH, or to stdout without one) instead of a table",
    )
    p.add_argument(
        "--baseline",
        metavar="PATH",
        help="JSON written earlier by --json: print the ratios now / baseline beside each kernel",
    )
    p.add_argument(
        "--use-cache",
        action="store_true",
        help="keep and load the kernels' executables in the CLI's folder (then 'first call' may be "
        "a load from it)",
    )
    p.add_argument(
        "--shapes",
        nargs=2,
        default=SHAPES,
        metavar=("S", "T"),
        help="undeformed and deformed mesh, relative to ../shared/data (default: cactus0 cactus1)",
    )
    args = p.parse_args(argv)
    if args.repeat < 1:
        p.error("--repeat must be at least 1")
    return args


def time_call(fn, repeat: int) -> dict:
    """First call, then `repeat` calls: wall and CPU seconds."""
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    first_wall, first_cpu = time.perf_counter() - w0, time.process_time() - c0
    walls, cpus = [], []
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return {
        "first_call_s": first_wall,
        "first_call_cpu_s": first_cpu,
        "median_s": statistics.median(walls),
        "min_s": min(walls),
        "median_cpu_s": statistics.median(cpus),
        "runs": repeat,
    }


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax

    if args.use_cache:
        from shellpga.cli import enable_kernel_cache

        enable_kernel_cache()
    from shellpga.core import ShellEnergy, compilation_cache_dir, load_mesh_set

    paths = [data_file(p) for p in args.shapes]
    (s, t), topology = load_mesh_set(paths)
    W = ShellEnergy(topology)

    w0 = time.perf_counter()
    pattern = W.pattern  # the block pattern, once per topology (Python/numpy)
    pattern_s = time.perf_counter() - w0

    ops = {
        "energy W": lambda: W.energy(s, t),
        "grad1 W_,1": lambda: W.grad1(s, t),
        "grad2 W_,2": lambda: W.grad2(s, t),
        "hess22 W_,22 (CSR)": lambda: W.hess22(s, t),
        "hess12 W_,12 (CSR)": lambda: W.hess12(s, t),
        "hessian_blocks 11+12+22": lambda: W.hessian_blocks(s, t, which=("11", "12", "22")),
    }
    baseline = json.loads(Path(args.baseline).read_text())["results"] if args.baseline else {}
    results = {}
    for name, fn in ops.items():
        print(f"timing {name} ...", file=sys.stderr, flush=True)
        results[name] = time_call(fn, args.repeat)

    meta = {
        "shapes": [str(p) for p in args.shapes],
        "vertices": topology.n_vertices,
        "faces": topology.n_faces,
        "hinges": int(topology.hinges.shape[0]),
        "pattern_blocks": pattern.n_blocks,
        "pattern_setup_s": pattern_s,
        "energy": W.energy(s, t),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "compilation_cache": compilation_cache_dir(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "repeat": args.repeat,
    }
    if args.json:
        text = json.dumps({"meta": meta, "results": results}, indent=2)
        if args.json == "-":
            print(text)
        else:
            Path(args.json).write_text(text + "\n")
        return 0

    print(
        f"\nW[{Path(args.shapes[0]).stem}, {Path(args.shapes[1]).stem}] = {meta['energy']:.10e}   "
        f"M = {meta['vertices']}, F = {meta['faces']}, hinges = {meta['hinges']}, "
        f"blocks = {meta['pattern_blocks']} (pattern {1e3 * pattern_s:.0f} ms)"
    )
    print(
        f"jax {meta['jax']} on {meta['backend']} ({', '.join(meta['devices'])}), "
        f"{meta['cpu_count']} CPUs, compilation cache: {meta['compilation_cache'] or 'off'}\n"
    )
    header = (
        f"{'kernel':<26}{'first call s':>13}{'(cpu s)':>9}"
        f"{'median ms':>12}{'min ms':>10}{'cpu ms':>10}"
    )
    if baseline:
        header += f"{'first/base':>12}{'median/base':>13}"
    print(header)
    print("-" * len(header))
    for name, r in results.items():
        line = (
            f"{name:<26}{r['first_call_s']:>13.2f}{r['first_call_cpu_s']:>9.2f}"
            f"{1e3 * r['median_s']:>12.2f}{1e3 * r['min_s']:>10.2f}{1e3 * r['median_cpu_s']:>10.2f}"
        )
        if name in baseline:
            b = baseline[name]
            line += f"{r['first_call_s'] / b['first_call_s']:>12.2f}"
            line += f"{r['median_s'] / b['median_s']:>13.2f}"
        print(line)
    print(
        f"\nmedian and min over {args.repeat} calls after the first; first call = trace + compile"
    )
    if baseline:
        print(f"ratios against {args.baseline} (< 1: faster now)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
