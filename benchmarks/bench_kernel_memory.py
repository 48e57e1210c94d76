"""What a new mesh topology costs a process that has already run the kernels on another one.

    .venv/bin/python benchmarks/bench_kernel_memory.py [--topologies 8] [--coarse 1000]
        [--shapes 3,5,7] [--json]

Topologies like those of a cactus leave-one-out run: the 15 poses less pose i, decimated
groupwise to --coarse vertices, for i = 0 .. --topologies - 1 (the same vertex, face and hinge
counts, but each its own connectivity), then the full-resolution cactus (a different size). On
each, in one process: the Hessian blocks W_,11/12/22 (first call and the median of three more),
and the summed Hessian sum_i W_,22[S_i, t] for each number of shapes in --shapes (a polyhedron
with 2J + 1 corners uses J + 1). Printed per topology: the first call's time against the steady
state, the resident set's growth and the number of executables JAX compiled meanwhile (from the
kernels' jit caches). The first topology pays the compilation (or the load from the persistent
cache); the others should pay neither.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _data import data_file  # noqa: E402
from shellpga.core import (  # noqa: E402
    ShellEnergy,
    Topology,
    compiled_executables,
    decimate_groupwise,
    load_mesh_set,
)


def resident_mb() -> float:
    """The process's resident set, MB (Linux)."""
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def topologies(n: int, coarse: int):
    shapes, topology = load_mesh_set([data_file(f"goast/cactus/cactus{i}.ply") for i in range(15)])
    for i in range(n):
        train = np.delete(shapes, i, axis=0)
        dec = decimate_groupwise(train, topology.faces, coarse)
        yield f"leave out {i}", Topology.from_faces(dec.faces, dec.n_vertices), train[:, dec.kept]
    yield "full cactus", topology, shapes


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--topologies", type=int, default=8)
    p.add_argument("--coarse", type=int, default=1000)
    p.add_argument("--shapes", default="3,5,7")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    counts = [int(x) for x in args.shapes.split(",")]
    rows = []
    for name, topology, x in topologies(args.topologies, args.coarse):
        energy = ShellEnergy(topology)
        s, t = x[1], x[0]
        start, compiled = resident_mb(), compiled_executables()
        t0 = time.perf_counter()
        energy.hessian_blocks(s, t)
        first = time.perf_counter() - t0
        steady = []
        for _ in range(3):
            t0 = time.perf_counter()
            energy.hessian_blocks(s, t)
            steady.append(time.perf_counter() - t0)
        for b in counts:
            energy.hessian22_sum_blocks(x[1 : b + 1], t, np.ones(b))
        row = {
            "topology": name,
            "vertices": topology.n_vertices,
            "first_s": first,
            "steady_s": statistics.median(steady),
            "grew_mb": resident_mb() - start,
            "resident_mb": resident_mb(),
            "compiled": compiled_executables() - compiled,
        }
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps({"rows": rows}))
        return
    print(
        f"{'topology':>12} {'vertices':>8} {'first s':>8} {'steady s':>8} {'first/steady':>12} "
        f"{'grew MB':>8} {'resident MB':>11} {'compiled':>8}"
    )
    for r in rows:
        print(
            f"{r['topology']:>12} {r['vertices']:>8} {r['first_s']:>8.2f} {r['steady_s']:>8.3f} "
            f"{r['first_s'] / r['steady_s']:>12.1f} {r['grew_mb']:>8.0f} {r['resident_mb']:>11.0f} "
            f"{r['compiled']:>8}"
        )


if __name__ == "__main__":
    main()
