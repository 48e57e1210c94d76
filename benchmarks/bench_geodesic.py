"""Time K-geodesic solves: cactus0 -> cactus1 at full resolution and two defSphere shapes.

    .venv/bin/python benchmarks/bench_geodesic.py [--K 4] [--init linear] [--json]

Prints Newton iterations, the time split (assembly, factorisation, solve, line search), the final
Euler-Lagrange residual and the path energy. A warm-up solve on the same topology runs first so the
figures exclude JAX compilation (its time is printed separately).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _data import data_file  # noqa: E402
from shellpga.core import (  # noqa: E402
    NewtonOptions,
    ShellEnergy,
    default_backend,
    geodesic,
    load_mesh_set,
)

CASES = {
    "cactus0->cactus1": ("goast/cactus/cactus0.ply", "goast/cactus/cactus1.ply"),
    "defSphere0->defSphere3": ("goast/sphere/defSphere0.ply", "goast/sphere/defSphere3.ply"),
}


def run_case(name, paths, K, init, backend):
    shapes, topology = load_mesh_set([data_file(p) for p in paths])
    energy = ShellEnergy(topology)
    options = NewtonOptions(tol=1e-8, backend=backend)
    t0 = time.perf_counter()
    # K = 3 has an inner pair: it compiles every Hessian variant the K-geodesic uses.
    geodesic(energy, shapes[0], shapes[1], K=3, init=init, options=options)
    warmup = time.perf_counter() - t0
    t0 = time.perf_counter()
    g = geodesic(energy, shapes[0], shapes[1], K=K, init=init, options=options)
    total = time.perf_counter() - t0
    r = g.report
    return {
        "case": name,
        "vertices": topology.n_vertices,
        "unknowns": (K - 1) * 3 * topology.n_vertices,
        "K": K,
        "init": init,
        "backend": backend or default_backend(),
        "iterations": r.iterations,
        "seconds": total,
        "assembly": r.seconds_assembly,
        "factorisation": r.seconds_factorisation,
        "solve": r.seconds_solve,
        "line_search": r.seconds_line_search,
        "other": total
        - r.seconds_assembly
        - r.seconds_factorisation
        - r.seconds_solve
        - r.seconds_line_search,
        "residual": g.residual,
        "path_energy": g.path_energy,
        "warmup_seconds": warmup,
    }


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--K", type=int, default=4)
    p.add_argument("--init", default="linear", choices=["linear", "rotation"])
    p.add_argument("--backend", default=None)
    p.add_argument("--case", choices=sorted(CASES), action="append")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    rows = [
        run_case(name, CASES[name], args.K, args.init, args.backend)
        for name in (args.case or CASES)
    ]
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    cols = [
        "case",
        "unknowns",
        "iterations",
        "seconds",
        "assembly",
        "factorisation",
        "solve",
        "line_search",
        "other",
        "residual",
        "path_energy",
        "warmup_seconds",
    ]
    print(" | ".join(cols))
    for row in rows:
        print(
            " | ".join(f"{row[c]:.3g}" if isinstance(row[c], float) else str(row[c]) for c in cols)
        )


if __name__ == "__main__":
    main()
