"""Projection time per shape and marker-fitting time per frame on the cactus model.

    .venv/bin/python benchmarks/bench_projection.py [--model cactus.spga] [--markers 40]
        [--frames 8] [--levels coarse,full] [--no-cold] [--json]

The model: K = 4, J = 10, 1000 coarse vertices on the 15 cactus poses (read from --model when
the file exists, else built and written there). Projection: every pose, twice (the first call of
a process compiles the kernels; the second is reported). Fitting: `--markers` vertex markers
(random, seed 0) sampled from a motion through poses the model has not seen exactly (vertex
blends of rigidly aligned poses 0 -> 3 -> 8), each frame fitted cold (a fresh start) and in a
warm-started stream; per frame the time, the rounds of the alternation, the RMS marker error of
the reconstruction and its mean vertex error to the true frame (% of the bounding-box diagonal).
More frames make a smoother motion (closer frames: what a capture stream gives); --no-cold skips
the cold fits (the stream alone).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _data import data_file  # noqa: E402
from shellpga.core import (  # noqa: E402
    BuildOptions,
    FitOptions,
    Fitter,
    MarkerLayout,
    ModelSpace,
    align_rigidly,
    apply_rigid,
    build_model,
    load_mesh_set,
    load_model,
    project,
    reconstruct,
    save_model,
)


def cactus_model(path: str | None):
    """(the 15 cactus poses, faces, the K = 4, J = 10, 1,000-coarse model of them): read from
    `path` when that file exists, else built (and written there when a path is given)."""
    shapes, topology = load_mesh_set([data_file(f"goast/cactus/cactus{i}.ply") for i in range(15)])
    faces = topology.faces
    if path and Path(path).exists():
        return shapes, faces, load_model(path)
    model = build_model(shapes, faces, BuildOptions(K=4, J=10, coarse_vertices=1000))
    if path:
        save_model(model, path)
    return shapes, faces, model


def motion(shapes, faces, poses, frames):
    """`frames` vertex blends along the rigidly aligned poses."""
    keys = [shapes[poses[0]]]
    for k in poses[1:]:
        keys.append(align_rigidly(shapes[k], keys[-1], faces))
    t = np.linspace(0.0, len(keys) - 1, frames)
    out = []
    for x in t:
        k = min(int(x), len(keys) - 2)
        u = x - k
        out.append((1 - u) * keys[k] + u * keys[k + 1])
    return np.stack(out)


def marker_stream(model, shapes, faces, frames: int, markers: int, noise: float = 0.0):
    """(truth (frames, M, 3), layout, marker frames (frames, markers, 3), the first frame's
    bounding-box diagonal): `markers` vertex markers drawn with seed 0 on the motion through the
    cactus poses 0 -> 3 -> 8, with Gaussian noise of `noise` times that diagonal."""
    truth = motion(shapes, faces, [0, 3, 8], frames)
    diagonal = float(np.linalg.norm(np.ptp(truth[0], axis=0)))
    rng = np.random.default_rng(0)
    layout = MarkerLayout.from_vertex_ids(rng.choice(model.vertices, markers, replace=False))
    x = layout.positions(truth)
    if noise:
        x = x + rng.normal(scale=noise * diagonal, size=x.shape)
    return truth, layout, x, diagonal


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--model", default=None)
    p.add_argument("--markers", type=int, default=40)
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--levels", default="coarse,full")
    p.add_argument("--no-cold", action="store_true", help="fit the warm stream only")
    p.add_argument(
        "--tracking",
        type=float,
        default=None,
        metavar="RADIUS",
        help="the warm stream tracks frames on the last exact frame's linearisation "
        "(FitOptions.tracking, tracking_radius RADIUS)",
    )
    p.add_argument(
        "--check-every",
        type=int,
        default=0,
        metavar="N",
        help="every N-th tracked frame: reconstruct its (alpha, rho) and report the distance "
        "to the streamed (linearised) mesh",
    )
    p.add_argument("--no-projection", action="store_true", help="skip the projection timings")
    p.add_argument(
        "--gaps",
        action="store_true",
        help="occlusions: marker 5 missing in frames 10-24 and, in 30 %% of the frames, one more "
        "at random (seed 1); fitted with allow_missing",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    shapes, faces, model = cactus_model(args.model)
    space = ModelSpace(model)
    diagonal = float(np.linalg.norm(np.ptp(model.mean, axis=0)))

    def error(x, target):
        return (
            100
            * float(np.mean(np.linalg.norm(align_rigidly(x, target, faces) - target, axis=1)))
            / diagonal
        )

    out = {"projection": [], "fitting": {}}
    for i, s in enumerate([] if args.no_projection else shapes):
        project(space, s)
        t0 = time.perf_counter()
        proj = project(space, s)
        out["projection"].append(
            {
                "pose": i,
                "seconds": time.perf_counter() - t0,
                "residual": proj.residual,
                "mean_residual": proj.mean_residual,
                "error": error(proj.aligned_mesh, s),
                "mean_error": error(model.mean, s),
                "rho": proj.rho,
                "fell_back_to_mean": proj.stats.fell_back_to_mean,
                **{
                    k: v
                    for k, v in dataclasses.asdict(proj.stats).items()
                    if k.startswith("seconds_")
                },
            }
        )
        print(json.dumps(out["projection"][-1]), file=sys.stderr, flush=True)
    truth, layout, frames, _ = marker_stream(model, shapes, faces, args.frames, args.markers)
    if args.gaps:
        gaps = np.random.default_rng(1)
        for k in range(1, len(frames)):
            if 10 <= k < 25:
                frames[k, 5] = np.nan
            if gaps.random() < 0.3:
                frames[k, gaps.integers(args.markers)] = np.nan
    for level in args.levels.split(","):
        opts = FitOptions(level=level)
        stream_opts = opts
        if args.tracking is not None:
            stream_opts = FitOptions(level=level, tracking=True, tracking_radius=args.tracking)
        stream, cold = Fitter(space, layout, stream_opts), Fitter(space, layout, opts)
        stream.fit(frames[0])  # compile
        stream.reset()
        rows = []
        for k, x in enumerate(frames):
            fc, tc = None, float("nan")
            if not args.no_cold:
                cold.reset()
                t0 = time.perf_counter()
                fc = cold.fit(x, allow_missing=args.gaps)
                tc = time.perf_counter() - t0
            t0 = time.perf_counter()
            fw = stream.fit(x, allow_missing=args.gaps)
            tw = time.perf_counter() - t0
            check = {}
            tracked_so_far = sum(r.get("tracked", False) for r in rows) + fw.tracked
            if fw.tracked and args.check_every and tracked_so_far % args.check_every == 0:
                exact = apply_rigid(fw.rigid, reconstruct(space, fw.alpha, fw.rho, level="full"))
                check = {
                    "reconstruction_vs_stream": 100
                    * float(np.mean(np.linalg.norm(exact - fw.mesh, axis=1)))
                    / diagonal,
                    "reconstruction_error": error(exact, truth[k]),
                }
            rows.append(
                {
                    "frame": k,
                    "cold_seconds": tc,
                    "warm_seconds": tw,
                    "cold_rounds": fc.rounds if fc else None,
                    "warm_rounds": fw.rounds,
                    "tracked": fw.tracked,
                    **check,
                    "cold_marker_rms": fc.marker_rms if fc else None,
                    "warm_marker_rms": fw.marker_rms,
                    "warm_error": error(fw.mesh, truth[k]),
                    "mean_error": error(model.mean, truth[k]),
                }
            )
            print(json.dumps({"level": level, **rows[-1]}), file=sys.stderr, flush=True)
        out["fitting"][level] = rows
    if args.json:
        print(json.dumps(out))
        return
    proj = out["projection"]
    secs = [r["seconds"] for r in proj] or [np.nan]
    print(
        f"projection: {np.median(secs):.2f} s median, {max(secs):.2f} s max over {len(proj)} poses; "
        f"error {np.mean([r['error'] for r in proj]):.3f} % (mean {np.mean([r['mean_error'] for r in proj]):.3f} %); "
        f"fell back to the mean {sum(r['fell_back_to_mean'] for r in proj)}x"
    )
    for level, rows in out["fitting"].items():
        warm = [r["warm_seconds"] for r in rows[1:]]
        cold = [r["cold_seconds"] for r in rows]
        print(
            f"fitting ({level}, {args.markers} markers): cold {np.median(cold):.2f} s/frame, "
            f"warm {np.median(warm):.2f} s/frame (median, frames 2..; p90 "
            f"{np.percentile(warm, 90):.2f}); rounds cold "
            f"{np.mean([r['cold_rounds'] or np.nan for r in rows]):.1f}, warm "
            f"{np.mean([r['warm_rounds'] for r in rows[1:]]):.1f}; error "
            f"{np.mean([r['warm_error'] for r in rows]):.3f} % (mean {np.mean([r['mean_error'] for r in rows]):.3f} %), "
            f"marker rms {np.mean([r['warm_marker_rms'] for r in rows]):.2e}"
        )
        tracked = [r for r in rows[1:] if r["tracked"]]
        if args.tracking is not None:
            exact = [r["warm_seconds"] for r in rows[1:] if not r["tracked"]]
            checked = [r for r in tracked if "reconstruction_vs_stream" in r]
            print(
                f"tracking (radius {args.tracking}): {len(tracked)} of {len(rows) - 1} warm frames "
                f"tracked, {1000 * np.median([r['warm_seconds'] for r in tracked] or [np.nan]):.1f} ms "
                f"median (p90 {1000 * np.percentile([r['warm_seconds'] for r in tracked] or [np.nan], 90):.1f} ms); "
                f"exact frames {np.median(exact or [np.nan]):.2f} s median; "
                f"all warm frames {np.mean(warm):.3f} s mean"
            )
            if checked:
                print(
                    f"  reconstruct(alpha, rho) of {len(checked)} tracked frames: "
                    f"{np.mean([r['reconstruction_vs_stream'] for r in checked]):.4f} % mean "
                    f"(max {max(r['reconstruction_vs_stream'] for r in checked):.4f} %) from the "
                    f"streamed mesh; error to the true frame "
                    f"{np.mean([r['reconstruction_error'] for r in checked]):.3f} % "
                    f"(streamed {np.mean([r['warm_error'] for r in checked]):.3f} %)"
                )


if __name__ == "__main__":
    main()
