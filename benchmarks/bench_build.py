"""Time a whole model build: decimation, Fréchet mean, variations, prolongation.

    .venv/bin/python benchmarks/bench_build.py [--data cactus|horse] [--n 15] [--K 4] [--J 10]
        [--coarse 1000] [--repeat 2] [--json] [--progress] [--executor local|dask-local:N|dask:ADDR]
        [--profile-tasks]

cactus: ../shared/data/goast/cactus (15 poses, 5261 vertices); horse: the 48 gallop frames of
../shared/data/sumner-horse. The build runs `--repeat` times in one process: the first includes
JAX compilation for the coarse mesh size (the persistent cache removes part of it on later runs),
the others are the steady-state cost. Peak memory is the process's maximum resident set.
--progress prints the build's progress reports (stage, overall fraction, seconds) to stderr.
--max-dihedral sets the decimation's crease guard (`decimate_groupwise(max_dihedral_degrees=)`;
"none" turns it and the crease removal off: the decimation before the guard), for comparisons.
--executor runs the independent tasks in this process (local, the default), on a LocalCluster of N
worker processes with one thread each (dask-local:N; started before the first run, so its start is
not timed, but its workers' first compilation is), or on the scheduler at ADDR (dask:tcp://...).
Every row reports the 1-minute load average before and after the run (other processes share the
cores). --profile-tasks (local executor) times every task and pickles its parts: per task kind the
count, seconds per task, bytes of the round's shared part, of an item and of a result, and the
seconds spent outside tasks (the client's serial work), the inputs of the scaling estimate.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _data import data_file  # noqa: E402
from shellpga.core import (  # noqa: E402
    BuildOptions,
    LocalExecutor,
    NewtonOptions,
    build_model,
    load_mesh_set,
)


def dataset(name: str, n: int | None):
    if name == "cactus":
        paths = [data_file(f"goast/cactus/cactus{i}.ply") for i in range(n or 15)]
    elif name == "horse":
        folder = data_file("sumner-horse/gallop")
        paths = sorted(folder.glob("*.obj.gz"))[: n or None]
    else:
        raise SystemExit(f"unknown data set {name}")
    return load_mesh_set(paths)


class ProfilingExecutor:
    """LocalExecutor(1) that times every task and measures the pickled size of its parts."""

    def __init__(self):
        self.kinds = defaultdict(
            lambda: {"rounds": 0, "tasks": 0, "seconds": 0.0, "shared": 0, "item": 0, "result": 0}
        )
        self.seconds = 0.0

    def map(self, fn, items, progress=None):
        from shellpga.core import task_name

        items = list(items)
        k = self.kinds[task_name(fn)]
        k["rounds"] += 1
        k["shared"] = max(k["shared"], len(pickle.dumps(fn)))
        out = []
        for item in items:
            t0 = time.perf_counter()
            out.append(fn(item))
            dt = time.perf_counter() - t0
            k["tasks"] += 1
            k["seconds"] += dt
            self.seconds += dt
            k["item"] = max(k["item"], len(pickle.dumps(item)))
            k["result"] = max(k["result"], len(pickle.dumps(out[-1])))
            if progress is not None:
                progress(len(out), len(items))
        return out

    def summary(self, total: float) -> dict:
        kinds = {
            name: {**k, "s_per_task": k["seconds"] / max(k["tasks"], 1)}
            for name, k in self.kinds.items()
        }
        return {"tasks": kinds, "s_in_tasks": self.seconds, "s_outside_tasks": total - self.seconds}


def make_executor(spec: str):
    """(executor, close) for --executor."""
    if spec == "local":
        return LocalExecutor(), lambda: None
    from shellpga.core import DaskExecutor

    if spec.startswith("dask-local:"):
        ex = DaskExecutor.connect("local:" + spec.split(":", 1)[1])
    elif spec.startswith("dask:"):
        ex = DaskExecutor.connect(spec.split(":", 1)[1])
    else:
        raise SystemExit(f"--executor: local, dask-local:N or dask:ADDRESS, got {spec!r}")
    return ex, ex.close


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
    p.add_argument("--progress", action="store_true", help="print progress reports to stderr")
    p.add_argument("--max-dihedral", default=None, help="crease guard in degrees, or 'none'")
    p.add_argument("--executor", default="local", help="local, dask-local:N or dask:ADDRESS")
    p.add_argument("--profile-tasks", action="store_true", help="per-task times and sizes")
    args = p.parse_args()
    if args.profile_tasks and args.executor != "local":
        raise SystemExit("--profile-tasks times tasks in this process: use --executor local")
    limit = None
    if args.max_dihedral is not None and args.max_dihedral.lower() != "none":
        limit = float(args.max_dihedral)
    shapes, topology = dataset(args.data, args.n)
    options = BuildOptions(
        K=args.K,
        J=min(args.J, shapes.shape[0] - 1),
        coarse_vertices=args.coarse,
        max_dihedral_degrees=limit,
        newton=NewtonOptions(tol=args.tol, max_iter=args.max_iter),
    )
    executor, close = make_executor(args.executor)
    rows = []
    for run in range(args.repeat):
        profiler = ProfilingExecutor() if args.profile_tasks else None
        load_before = os.getloadavg()[0]
        t0 = time.perf_counter()
        last = [None]

        def progress(stage, fraction, t0=t0, last=last):
            if (stage, round(fraction, 3)) != last[0]:
                last[0] = (stage, round(fraction, 3))
                elapsed = time.perf_counter() - t0
                print(f"  [{elapsed:7.1f} s] {stage} {fraction:.3f}", file=sys.stderr, flush=True)

        model = build_model(
            shapes,
            topology.faces,
            options,
            executor=profiler or executor,
            progress=progress if args.progress else None,
        )
        seconds = time.perf_counter() - t0
        s = model.stats
        rows.append(
            {
                "run": run + 1,
                "data": args.data,
                "executor": args.executor,
                "n": model.n,
                "vertices": model.vertices,
                "coarse_vertices": model.coarse_vertices,
                "K": model.K,
                "J": model.J,
                "seconds": seconds,
                **{f"s_{k}": v for k, v in s["seconds"].items() if k != "total"},
                "arm_residual": s["arm_residual"],
                "mean_residual": s["mean_residual"],
                "rounds": s["rounds"],
                "energy": s["energy"],
                "compactness_J": s["compactness"][-1],
                "peak_memory_mb": s["peak_memory_mb"],
                "approximate_reflections": {
                    k: v for k, v in s["approximate_reflections"].items() if k != "reasons"
                },
                "load_before": load_before,
                "load_after": os.getloadavg()[0],
            }
        )
        row = rows[-1]
        print(
            json.dumps(row)
            if args.json
            else " ".join(
                f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}".replace(" ", "")
                for k, v in row.items()
            ),
            flush=True,
        )
        if profiler is not None:
            print(json.dumps(profiler.summary(seconds)), flush=True)
    close()


if __name__ == "__main__":
    main()
