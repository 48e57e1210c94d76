"""Memory that compiled Hessian kernels take per mesh topology, with and without the bound.

    .venv/bin/python benchmarks/bench_kernel_memory.py [--topologies 8] [--coarse 1000]
        [--shapes 3,5,7] [--limit N]

Topologies like those of a cactus leave-one-out run: the 15 poses less pose i, decimated
groupwise to --coarse vertices, for i = 0 .. --topologies - 1 (every one has the same vertex,
face and hinge counts, but its own connectivity). On each: the Hessian blocks W_,11/12/22 once,
then the summed Hessian sum_i W_,22[S_i, t] for each number of shapes in --shapes (a polyhedron
with 2J + 1 corners uses J + 1). Printed per topology: the resident set's growth from each, the
total, and how often `kernel_cache` cleared a kernel. --limit sets SHELLPGA_KERNEL_TOPOLOGIES for
this run (default: the environment's, else 6); a large one shows the unbounded growth.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _data import data_file  # noqa: E402
from shellpga.core import ShellEnergy, Topology, kernel_cache, load_mesh_set  # noqa: E402
from shellpga.core.decimation import decimate_groupwise  # noqa: E402


def resident_mb() -> float:
    """The process's resident set, MB (Linux)."""
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--topologies", type=int, default=8)
    p.add_argument("--coarse", type=int, default=1000)
    p.add_argument("--shapes", default="3,5,7")
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    if args.limit is not None:
        kernel_cache.set_max_topologies(args.limit)
    counts = [int(x) for x in args.shapes.split(",")]
    shapes, topology = load_mesh_set([data_file(f"goast/cactus/cactus{i}.ply") for i in range(15)])
    rows = []
    for i in range(args.topologies):
        train = np.delete(shapes, i, axis=0)
        dec = decimate_groupwise(train, topology.faces, args.coarse)
        coarse = train[:, dec.kept]
        energy = ShellEnergy(Topology.from_faces(dec.faces, dec.n_vertices))
        t = coarse[0]
        start = resident_mb()
        energy.hessian_blocks(coarse[1], t)
        row = {"topology": i, "blocks_mb": resident_mb() - start}
        for b in counts:
            before = resident_mb()
            energy.hessian22_sum_blocks(coarse[1 : b + 1], t, np.ones(b))
            row[f"sum{b}_mb"] = resident_mb() - before
        row["resident_mb"] = resident_mb()
        row["clears"] = kernel_cache.clears()
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps({"limit": kernel_cache.max_topologies(), "rows": rows}))
        return
    print(f"limit {kernel_cache.max_topologies()} topologies")
    head = "".join(f" {'+sum ' + str(b):>8}" for b in counts)
    print(f"{'topology':>8} {'+blocks':>8}{head} {'resident':>9} {'clears':>6}  (MB)")
    for r in rows:
        sums = "".join(f" {r[f'sum{b}_mb']:>8.0f}" for b in counts)
        print(
            f"{r['topology']:>8} {r['blocks_mb']:>8.0f}{sums} {r['resident_mb']:>9.0f} "
            f"{r['clears']:>6}"
        )


if __name__ == "__main__":
    main()
