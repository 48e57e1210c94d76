"""A marker stream answered at once (`StreamFitter`) against the exact fit of every frame.

    .venv/bin/python benchmarks/bench_stream.py [--model cactus.spga] [--frames 60] [--rate 0]
        [--radius 0.01] [--markers 40] [--noise 1e-3] [--json]

The cactus model of bench_projection (K = 4, J = 10, 1,000 coarse vertices; read from --model when
the file exists, else built and written there). The stream: `--markers` vertex markers (random,
seed 0) with Gaussian noise of `--noise` times the bounding-box diagonal, on `--frames` vertex
blends of the rigidly aligned cactus poses 0 -> 3 -> 8. Frames are sent as fast as they are
answered (`--rate 0`) or at a fixed rate in frames a second (each frame waits for its time).

Reported:
- answers: frames a second over the stream, and the latency of each answer (median, p99, max);
- how many frames were tracked within the radius and how many answered provisional;
- the time from the last answer until every provisional frame is replaced by its exact fit;
- the mean vertex error (% of the bounding-box diagonal, after rigid alignment to the true frame)
  of the first answers, of the final sequence, and of an exact fit of every frame (a `Fitter`
  without tracking, warm-started from the frame before: the reference the targets are set in).

The exact fits are measured in the same process, after the stream.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_projection import cactus_model, marker_stream  # noqa: E402
from shellpga.core import (  # noqa: E402
    FitOptions,
    Fitter,
    ModelSpace,
    StreamFitter,
    align_rigidly,
    enable_compilation_cache,
)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--model", default=None)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--rate", type=float, default=0.0, help="frames a second (0: as answered)")
    p.add_argument("--radius", type=float, default=0.01)
    p.add_argument("--markers", type=int, default=40)
    p.add_argument("--noise", type=float, default=1e-3)
    p.add_argument("--cache", default=None, help="a persistent compilation cache folder")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    if args.cache:
        enable_compilation_cache(args.cache)
    shapes, faces, model = cactus_model(args.model)
    space = ModelSpace(model)
    truth, layout, frames, diagonal = marker_stream(
        model, shapes, faces, args.frames, args.markers, args.noise
    )

    def error(mesh, k):
        target = truth[k]
        miss = align_rigidly(mesh, target, faces) - target
        return 100 * float(np.mean(np.linalg.norm(miss, axis=1))) / diagonal

    refined = {}
    options = FitOptions(tracking=True, tracking_radius=args.radius)
    stream = StreamFitter(space, layout, options, on_refined=refined.__setitem__)
    stream.answer(frames[0])  # the first frame is fitted before it is answered: not timed
    first, latency = [None], []
    t0 = time.perf_counter()
    for k in range(1, args.frames):
        if args.rate > 0:
            time.sleep(max(0.0, t0 + k / args.rate - time.perf_counter()))
        t = time.perf_counter()
        first.append(stream.answer(frames[k]))
        latency.append(time.perf_counter() - t)
    answered = time.perf_counter()
    stream.wait()
    final_s = time.perf_counter() - answered
    stream.close(wait=True)

    exact_fitter = Fitter(space, layout, FitOptions())
    t = time.perf_counter()
    exact = [exact_fitter.fit(x) for x in frames]
    exact_s = (time.perf_counter() - t) / args.frames
    first[0] = exact[0]
    final = [refined.get(k, f) for k, f in enumerate(first)]
    ms = np.asarray(latency) * 1e3
    e_first = np.array([error(f.mesh, k) for k, f in enumerate(first)])
    e_final = np.array([error(f.mesh, k) for k, f in enumerate(final)])
    e_exact = np.array([error(f.mesh, k) for k, f in enumerate(exact)])
    out = {
        "frames": args.frames,
        "rate": args.rate,
        "radius": args.radius,
        "answers_per_second": (args.frames - 1) / (answered - t0),
        "latency_ms": {
            "median": float(np.median(ms)),
            "p99": float(np.percentile(ms, 99)),
            "max": float(ms.max()),
        },
        "tracked_within_radius": sum(f.tracked and not f.provisional for f in first[1:]),
        "provisional": sum(f.provisional for f in first),
        "refit_failed": sum("refit_failed" in f.flags for f in final),
        "seconds_to_final": final_s,
        "exact_seconds_per_frame": exact_s,
        "error_percent": {
            "first_answers": float(e_first.mean()),
            "final": float(e_final.mean()),
            "exact": float(e_exact.mean()),
        },
        "first_over_exact": float(e_first.mean() / e_exact.mean()),
        "final_over_exact": float(e_final.mean() / e_exact.mean()),
    }
    print(json.dumps(out, indent=None if args.json else 2))


if __name__ == "__main__":
    main()
