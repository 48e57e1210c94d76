"""The viewer's first render of a 5,000-vertex model (issue 26: under 1 s once the model is
loaded), in Debian's headless Chromium through Playwright, as the browser tests run it.

The page is the built viewer (service/viewer_static, scripts/build_viewer.sh); its API answers
are a synthetic model whose mean is a 5,000-vertex tube (100 around, 50 along), given by
Playwright's request routing, so no model of that size needs building. Measured by the page
itself (`window.shellpgaViewer.timings.firstRenderMs`): from the mean's answer arriving to its
first frame drawn (JSON parsed, geometry and normals built, shaders compiled, a pixel read
back), over fresh tabs.

    PYTHONPATH=src .venv/bin/python benchmarks/bench_viewer.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np
from shellpga.core import tube_faces, tube_vertices

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from service_tests.test_viewer import CHROMIUM_ARGS, STATIC, chromium_path  # noqa: E402

MODEL_ID = "5" * 64
GRID = (100, 50)  # 5,000 vertices


def answers() -> dict[str, bytes]:
    faces = tube_faces(*GRID)
    mean = tube_vertices(*GRID, bend=0.6, twist=0.2)
    mesh = json.dumps({"vertices": mean.tolist(), "faces": faces.tolist()}).encode()
    summary = {
        "id": MODEL_ID, "name": "tube5000", "n": 5, "vertices": len(mean), "coarse_vertices": 1000,
        "K": 4, "J": 3, "source": "build", "dataset_id": None, "job_id": None, "bytes": 1 << 22,
        "created": "2026-01-01T00:00:00Z",
    }  # fmt: skip
    info = {
        **summary, "faces": len(faces), "coarse_faces": 1996,
        "eigenvalues": [4e-3, 2e-3, 1e-3, 5e-4, 0.0], "compactness": [0.53, 0.8, 0.93, 1.0, 1.0],
        "energy_params": {}, "parameters": {}, "stats": {"seconds": {"total": 100.0}},
        "format_version": 1,
    }  # fmt: skip
    return {
        "/v1/models": json.dumps({"models": [summary]}).encode(),
        f"/v1/models/{MODEL_ID}": json.dumps(info).encode(),
        "mesh": mesh,
        "/v1/jobs": b'{"jobs": []}',
        "/v1/datasets": b'{"datasets": []}',
        "/v1/fits": b'{"sessions": []}',
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright
    from shellpga.service.routers.viewer import HEADERS, MEDIA_TYPES

    if not STATIC.is_file() or chromium_path() is None:
        sys.exit("needs the built viewer (scripts/build_viewer.sh) and Chromium")
    api = answers()

    def handle(route):
        path = route.request.url.split("127.0.0.1:9", 1)[1].split("?")[0]
        if path.startswith("/viewer/"):
            f = STATIC.parent / Path(path.removeprefix("/viewer/") or "index.html").name
            return route.fulfill(
                body=f.read_bytes(), headers={**HEADERS, "content-type": MEDIA_TYPES[f.suffix]}
            )
        body = api["mesh"] if ("/mean" in path or "/variations/" in path) else api[path]
        route.fulfill(body=body, headers={"content-type": "application/json"})

    times = []
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            tempfile.mkdtemp(), executable_path=chromium_path(), args=CHROMIUM_ARGS, headless=True
        )
        ctx.route("**/*", handle)
        for _ in range(args.repeats):
            page = ctx.new_page()
            page.goto("http://127.0.0.1:9/viewer/")
            page.wait_for_selector("#model-view[data-first-render-ms]")
            times.append(float(page.get_attribute("#model-view", "data-first-render-ms")))
            page.close()
        ctx.close()
    print(f"first render, {np.prod(GRID)} vertices: median {statistics.median(times):.0f} ms,")
    print(f"  all (ms): {', '.join(f'{t:.0f}' for t in times)}")


if __name__ == "__main__":
    main()
