"""Time a whole model build: decimation, Fréchet mean, variations, prolongation.

    .venv/bin/python benchmarks/bench_build.py [--data cactus|horse] [--n 15] [--K 4] [--J 10]
        [--coarse 1000] [--repeat 2] [--json]

cactus: ../shared/data/goast/cactus (15 poses, 5261 vertices); horse: the 48 gallop frames of
../shared/data/sumner-horse. The build runs `--repeat` times in one process: the first includes
JAX compilation for the coarse mesh size (the persistent cache removes part of it on later runs),
the others are the steady-state cost. Peak memory is the process's maximum resident set.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _data import data_file  # noqa: E402
from shellpga.core import BuildOptions, NewtonOptions, build_model, load_mesh_set  # noqa: E402


def dataset(name: str, n: int | None):
    if name == "cactus":
        paths = [data_file(f"goast/cactus/cactus{i}.ply") for i in range(n or 15)]
    elif name == "horse":
        folder = data_file("sumner-horse/gallop")
        paths = sorted(folder.glob("*.obj.gz"))[: n or None]
    else:
        raise SystemExit(f"unknown data set {name}")
    return load_mesh_set(paths)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", default="cactus", choices=["cactus", "horse"])
    p.add_argument("--n", type=int, default=None)
    p.add_argument("--K", type=int, default=4)
    p.add_argument("--J", type=int, default=10)
    p.add_argument("--coarse", type=int, default=1000)
    p.add_argument("--tol", type=float, default=1e-8)
    p.add_argument("--max-iter", type=int, default=200)
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    shapes, topology = dataset(args.data, args.n)
    options = BuildOptions(
        K=args.K,
        J=min(args.J, shapes.shape[0] - 1),
        coarse_vertices=args.coarse,
        newton=NewtonOptions(tol=args.tol, max_iter=args.max_iter),
    )
    rows = []
    for run in range(args.repeat):
        t0 = time.perf_counter()
        model = build_model(shapes, topology.faces, options)
        s = model.stats
        rows.append(
            {
                "run": run + 1,
                "data": args.data,
                "n": model.n,
                "vertices": model.vertices,
                "coarse_vertices": model.coarse_vertices,
                "K": model.K,
                "J": model.J,
                "seconds": time.perf_counter() - t0,
                **{f"s_{k}": v for k, v in s["seconds"].items() if k != "total"},
                "arm_residual": s["arm_residual"],
                "mean_residual": s["mean_residual"],
                "rounds": s["rounds"],
                "energy": s["energy"],
                "compactness_J": s["compactness"][-1],
                "peak_memory_mb": s["peak_memory_mb"],
            }
        )
        row = rows[-1]
        print(
            json.dumps(row)
            if args.json
            else " ".join(
                f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
