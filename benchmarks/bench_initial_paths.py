"""Starting paths on a cactus pair: path energy (membrane + eta bending) of every start, the time
to build it, and optionally the Newton solve from it.

    .venv/bin/python benchmarks/bench_initial_paths.py [--pair 2 8] [--K 4] [--solve] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _data import data_file  # noqa: E402
from shellpga.core import (  # noqa: E402
    INITIAL_PATHS,
    ConvergenceError,
    NewtonOptions,
    ShellEnergy,
    geodesic,
    initial_path,
    load_mesh_set,
)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--pair", type=int, nargs=2, default=(2, 8))
    p.add_argument("--K", type=int, default=4)
    p.add_argument("--solve", action="store_true", help="also run Newton (max 100 iterations)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    paths = [data_file(f"goast/cactus/cactus{i}.ply") for i in args.pair]
    shapes, topology = load_mesh_set(paths)
    energy = ShellEnergy(topology)
    rows = []
    for init in INITIAL_PATHS:
        t0 = time.perf_counter()
        nodes = initial_path(energy, shapes[0], shapes[1], args.K, init)
        built = time.perf_counter() - t0
        parts = np.array([energy.energy_parts(nodes[k], nodes[k + 1]) for k in range(args.K)])
        membrane, bending = args.K * parts.sum(axis=0)
        row = {
            "init": init,
            "path_energy": membrane + bending,
            "membrane": membrane,
            "bending": bending,
            "seconds_to_build": built,
        }
        if args.solve:
            t0 = time.perf_counter()
            try:
                g = geodesic(
                    energy,
                    shapes[0],
                    shapes[1],
                    args.K,
                    init=init,
                    options=NewtonOptions(max_iter=100),
                )
                row.update(
                    geodesic_energy=g.path_energy,
                    iterations=g.report.iterations,
                    regularisations=g.report.regularisations,
                    residual=g.residual,
                )
            except ConvergenceError as exc:
                row.update(geodesic_energy=None, failure=str(exc))
            row["seconds_to_solve"] = time.perf_counter() - t0
        rows.append(row)
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        for row in rows:
            print(
                "  ".join(
                    f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()
                )
            )


if __name__ == "__main__":
    main()
