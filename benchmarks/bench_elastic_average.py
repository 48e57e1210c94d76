"""Time the elastic average min_m sum_i W[cactus_i, m] of cactus0..cactus9 (5261 vertices).

    .venv/bin/python benchmarks/bench_elastic_average.py [--n 10] [--json]

A first solve on the same topology compiles the kernels; the figures are from a second solve.
GOAST reaches 1.5108733563e-1 for n = 10 (the model-building issue's test vector).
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
from shellpga.core import NewtonOptions, ShellEnergy, elastic_average, load_mesh_set  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n", type=int, default=10)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    paths = [data_file(f"goast/cactus/cactus{i}.ply") for i in range(args.n)]
    shapes, topology = load_mesh_set(paths)
    energy = ShellEnergy(topology)
    options = NewtonOptions(tol=1e-8)
    elastic_average(energy, shapes[:2], weights=np.ones(2), options=options)  # compile
    t0 = time.perf_counter()
    _, r = elastic_average(energy, shapes, weights=np.ones(args.n), options=options)
    row = {
        "n": args.n,
        "energy": r.energy,
        "iterations": r.iterations,
        "regularisations": r.regularisations,
        "seconds": time.perf_counter() - t0,
        "assembly": r.seconds_assembly,
        "factorisation": r.seconds_factorisation,
        "line_search": r.seconds_line_search,
        "gradient_norm": r.gradient_norm,
    }
    print(json.dumps(row) if args.json else "\n".join(f"{k:>16}: {v}" for k, v in row.items()))


if __name__ == "__main__":
    main()
