"""The acceptance table of the solvers on every shared dataset, at default settings.

    .venv/bin/python benchmarks/bench_acceptance.py [--datasets cat,horse-poses,...]
        [--what geodesic2,geodesic4,mean1,mean4,build] [--pairs 10] [--coarse N] [--json out.json]

For each dataset: K = 2 and K = 4 geodesics from its first shape (or reference) to every other
shape, or to `--pairs` shapes spread over a long sequence; the K = 1 and K = 4 means of all its
shapes; a full build at K = 4, J = min(10, n - 1), 1,000 coarse vertices. One row per dataset and
task: solves converged, Newton iterations (median and max), seconds (in all and per iteration) and
the largest final residual. Every solve runs in this process at the library's defaults (the
energy's unit of length from the shapes solved, as the CLI and the service choose it); the first
solve of a topology includes its compilation, so the seconds of the first row of a dataset are a
cold start. A solve that fails counts as not converged, with its message. `--coarse N`: the
geodesics coarse to fine (`multiresolution_geodesic`, at its cap of 1,000 steps a stage); their
iterations are the full-resolution solve's, the coarse solve's in `coarse_iterations`.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _data import data_dir  # noqa: E402
from shellpga.core import (  # noqa: E402
    BuildOptions,
    ShellEnergy,
    build_model,
    geodesic,
    load_mesh_set,
    multiresolution_geodesic,
    multiresolution_mean,
    reference_length,
)
from shellpga.core.errors import SolverError  # noqa: E402

#: name -> (reference or None, folder or list of files), relative to the shared data folder
DATASETS = {
    "cactus": (None, "goast/cactus"),
    "faces": (None, "goast/faces"),
    "sphere": (None, [f"goast/sphere/defSphere{i}.ply" for i in range(10)]),
    "horse-poses": ("sumner-horse/reference.obj.gz", "sumner-horse/poses"),
    "horse-gallop": (None, "sumner-horse/gallop"),
    "cat": ("sumner-cat-poses/reference.obj.gz", "sumner-cat-poses"),
    "lion": ("sumner-lion-poses/reference.obj.gz", "sumner-lion-poses"),
    "cow": (None, "briceno-pcow-every4"),
    "samba": (None, "vlasic-samba-every5"),
}
TASKS = ("geodesic2", "geodesic4", "mean1", "mean4", "build")


def dataset_files(name: str) -> tuple[list[Path], Path]:
    """(the dataset's shapes, the start of its geodesics): the reference where there is one."""
    root = data_dir()
    reference, source = DATASETS[name]
    if isinstance(source, list):
        files = [root / f for f in source]
    else:
        files = sorted(
            (p for p in (root / source).iterdir() if re.search(r"\.(ply|obj)(\.gz)?$", p.name)),
            key=lambda p: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)],
        )
        files = [p for p in files if "reference" not in p.name]
    start = root / reference if reference else files[0]
    return files, start


def spread(files: list[Path], count: int) -> list[Path]:
    """`count` of `files` spread evenly (all of them when there are no more)."""
    if len(files) <= count:
        return files
    step = (len(files) - 1) / (count - 1)
    return [files[round(i * step)] for i in range(count)]


def _row(dataset, task, results, seconds):
    iterations = [r["iterations"] for r in results if r["iterations"] is not None]
    return {
        "dataset": dataset,
        "task": task,
        "solves": len(results),
        "converged": sum(r["converged"] for r in results),
        "iterations_median": statistics.median(iterations) if iterations else None,
        "iterations_max": max(iterations) if iterations else None,
        "seconds": seconds,
        "seconds_per_iteration": seconds / sum(iterations) if iterations else None,
        "residual_max": max(
            (r["residual"] for r in results if r["residual"] is not None), default=None
        ),
        "coarse_iterations": [r["coarse_iterations"] for r in results if "coarse_iterations" in r],
        "failures": [r["message"] for r in results if not r["converged"]],
    }


def _solve(energy, a, b, K, coarse):
    """The K-geodesic (coarse to fine when `coarse`): (geodesic, extra fields of its row)."""
    if coarse is None:
        return geodesic(energy, a, b, K), {}
    result = multiresolution_geodesic(energy, a, b, K, coarse)
    return result.geodesic, {"coarse_iterations": result.coarse.report.iterations}


def run_geodesics(name, K, pairs, coarse=None):
    files, start = dataset_files(name)
    targets = spread([f for f in files if f != start], pairs)
    results, t0 = [], time.perf_counter()
    for target in targets:
        shapes, topology = load_mesh_set([start, target])
        unit = reference_length(shapes, topology.faces)  # the pair's, as the CLI chooses it
        energy = ShellEnergy(topology, length_scale=unit)
        try:
            g, extra = _solve(energy, shapes[0], shapes[1], K, coarse)
            r = {"converged": True, "iterations": g.report.iterations, "residual": g.residual}
            r.update(extra)
        except SolverError as exc:
            report = getattr(exc, "report", None)
            its = getattr(report, "iterations", None)
            r = {"converged": False, "iterations": its, "residual": None, "message": str(exc)}
        r["target"] = target.name
        print(f"  {name} K={K} -> {target.name}: {r}", file=sys.stderr, flush=True)
        results.append(r)
    return _row(name, f"geodesic K={K}", results, time.perf_counter() - t0)


def run_mean(name, K):
    files, _ = dataset_files(name)
    shapes, topology = load_mesh_set(files)
    t0 = time.perf_counter()
    try:
        result = multiresolution_mean(shapes, topology.faces, BuildOptions(K=K))
        spider = result.spider
        residual = max(float(spider.arm_residuals.max()) if K > 1 else 0.0, spider.mean_residual)
        r = {"converged": True, "iterations": None, "residual": residual}
    except SolverError as exc:
        r = {"converged": False, "iterations": None, "residual": None, "message": str(exc)}
    print(f"  {name} mean K={K}: {r}", file=sys.stderr, flush=True)
    return _row(name, f"mean K={K}", [r], time.perf_counter() - t0)


def run_build(name):
    files, _ = dataset_files(name)
    shapes, topology = load_mesh_set(files)
    t0 = time.perf_counter()
    try:
        options = BuildOptions(K=4, J=min(10, shapes.shape[0] - 1), coarse_vertices=1000)
        model = build_model(shapes, topology.faces, options)
        stats = model.stats
        residual = max(stats.get("arm_residual", 0.0), stats.get("mean_residual", 0.0))
        r = {"converged": True, "iterations": None, "residual": residual}
    except SolverError as exc:
        r = {"converged": False, "iterations": None, "residual": None, "message": str(exc)}
    print(f"  {name} build: {r}", file=sys.stderr, flush=True)
    return _row(name, "build K=4", [r], time.perf_counter() - t0)


def _median_max(values) -> str:
    return f"{statistics.median(values):g}, {max(values)}" if values else "-"


def markdown(rows) -> str:
    lines = [
        "| dataset | task | converged | iterations (median, max) | coarse iterations (median, "
        "max) | s | s / iteration | residual |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        its = (
            f"{r['iterations_median']:g}, {r['iterations_max']}"
            if r["iterations_median"] is not None
            else "-"
        )
        per = f"{r['seconds_per_iteration']:.2f}" if r["seconds_per_iteration"] else "-"
        res = f"{r['residual_max']:.1e}" if r["residual_max"] is not None else "-"
        coarse = _median_max(r.get("coarse_iterations", []))
        lines.append(
            f"| {r['dataset']} | {r['task']} | {r['converged']}/{r['solves']} | {its} | {coarse} | "
            f"{r['seconds']:.0f} | {per} | {res} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", default=",".join(DATASETS), help="comma-separated names")
    parser.add_argument("--what", default=",".join(TASKS), help="comma-separated tasks")
    parser.add_argument("--pairs", type=int, default=10, help="geodesics per dataset and K")
    parser.add_argument("--coarse", type=int, help="geodesics coarse to fine from N vertices")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = parser.parse_args(argv)
    rows = []
    for name in args.datasets.split(","):
        if name not in DATASETS:
            parser.error(f"unknown dataset {name!r}; one of {', '.join(DATASETS)}")
        for task in args.what.split(","):
            if task.startswith("geodesic"):
                rows.append(run_geodesics(name, int(task[-1]), args.pairs, args.coarse))
            elif task.startswith("mean"):
                rows.append(run_mean(name, int(task[-1])))
            elif task == "build":
                rows.append(run_build(name))
            else:
                parser.error(f"unknown task {task!r}; one of {', '.join(TASKS)}")
            if args.json:
                args.json.write_text(json.dumps(rows, indent=1))
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
