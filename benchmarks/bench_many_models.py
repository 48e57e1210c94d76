"""A server holding models of many mesh topologies: its memory and its compilations.

    .venv/bin/python benchmarks/bench_many_models.py [--models 20] [--json]

Builds --models small tube models in-process (`core.build_model`, K = 1, J = 2, four demo tubes
each), every one on its own grid (n_around x n_along: its own vertex count and connectivity),
starts `shellpga serve --no-demo` (as `bench_service.py` does), uploads them all, then projects
one training shape on each model in turn over REST (JSON vertices), and once more on each.
Printed per model: the first and the second projection's latency, the server's resident set
(VmRSS) and its `shellpga_compiled_kernels` gauge (executables of the element kernels) after
the first projection. The element kernels do not depend on the mesh, so the gauge should stop
growing after the first model and the resident set grow by a few MB a model.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_service import Serve, log  # noqa: E402
from shellpga.core import (  # noqa: E402
    BuildOptions,
    build_model,
    demo_tubes,
    save_model,
)

GRIDS = [(a, b) for b in (16, 20, 24, 28) for a in (8, 9, 10, 11, 12)]


def resident_mb(pid: int) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"VmRSS:\s+(\d+) kB", status).group(1)) / 1024


def compiled_kernels(url: str) -> int:
    text = httpx.get(url + "/metrics", timeout=30.0).text
    return int(float(re.search(r"^shellpga_compiled_kernels (\S+)$", text, re.M).group(1)))


def build_models(folder: Path, n: int) -> list[tuple[Path, object]]:
    out = []
    for i, (n_around, n_along) in enumerate(GRIDS[:n]):
        shapes, faces = demo_tubes(4, n_around, n_along, seed=i)
        t0 = time.perf_counter()
        model = build_model(shapes, faces, BuildOptions(K=1, J=2, coarse_vertices=None))
        path = folder / f"tube_{n_around}x{n_along}.spga"
        save_model(model, path)
        log(f"built {path.name} ({shapes.shape[1]} vertices) in {time.perf_counter() - t0:.1f} s")
        out.append((path, shapes[1]))
    return out


def project(url: str, model_id: str, vertices) -> float:
    t0 = time.perf_counter()
    r = httpx.post(
        f"{url}/v1/models/{model_id}/project", json={"vertices": vertices.tolist()}, timeout=600.0
    )
    r.raise_for_status()
    return time.perf_counter() - t0


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--models", type=int, default=20, choices=range(1, len(GRIDS) + 1))
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        models = build_models(tmp, args.models)
        server = Serve(tmp / "data", demo=False).start()
        try:
            ids = []
            for path, _ in models:
                with open(path, "rb") as f:
                    r = httpx.post(
                        f"{server.url}/v1/models/upload",
                        files={"file": (path.name, f, "application/octet-stream")},
                        timeout=600.0,
                    )
                r.raise_for_status()
                ids.append(r.json()["id"])
            pid = server.proc.pid
            rows = [
                {"model": path.stem, "resident_mb_before": resident_mb(pid)} for path, _ in models
            ]
            for row, model_id, (_, shape) in zip(rows, ids, models, strict=True):
                row["first_s"] = project(server.url, model_id, shape)
                row["resident_mb"] = resident_mb(pid)
                row["compiled_kernels"] = compiled_kernels(server.url)
                log(json.dumps(row))
            for row, model_id, (_, shape) in zip(rows, ids, models, strict=True):
                row["second_s"] = project(server.url, model_id, shape)
        finally:
            server.stop()
    if args.json:
        print(json.dumps({"rows": rows}))
        return
    print(f"{'model':>14} {'first s':>8} {'second s':>8} {'resident MB':>11} {'compiled':>8}")
    for r in rows:
        print(
            f"{r['model']:>14} {r['first_s']:>8.2f} {r['second_s']:>8.3f} "
            f"{r['resident_mb']:>11.0f} {r['compiled_kernels']:>8}"
        )


if __name__ == "__main__":
    main()
