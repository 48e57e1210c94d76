"""Playback of a fitted sequence (`PlaybackPlan`): frames a second at the coarse and full level,
first pass (keyframes solved) and replay (plan kept), and the interpolated frames' errors against
the exact decode.

    .venv/bin/python benchmarks/bench_playback.py [--model cactus.spga] [--sequence seq.npz]
        [--frames 60] [--tolerance 1e-3] [--json]

The cactus model of bench_projection (K = 4, J = 10, 1,000 coarse vertices). The sequence: read
from --sequence when that file exists, else bench_stream's motion (cactus poses 0 -> 3 -> 8,
`--frames` frames, 40 markers, noise 1e-3 of the diagonal) fitted exactly frame by frame and
written there. Reported: seconds and frames a second of the first pass and of replays at each
level, keyframes used, and over the interpolated frames: the largest error against
`decode_frames` (the exact, warm-started decode), the largest stated error, and the largest
ratio of the two (<= 1: every stated error held).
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
    PlaybackPlan,
    decode_frames,
    enable_compilation_cache,
    load_sequence,
    save_sequence,
)


def fitted_sequence(space, shapes, faces, path, frames):
    if path and Path(path).exists():
        return load_sequence(path)
    _, layout, x, _ = marker_stream(space.model, shapes, faces, frames, 40, 1e-3)
    seq = Fitter(space, layout, FitOptions()).fit_frames(x)
    if path:
        save_sequence(seq, path)
    return seq


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--model", default=None)
    p.add_argument("--sequence", default=None)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--tolerance", type=float, default=1e-3)
    p.add_argument("--cache", default=None, help="a persistent compilation cache folder")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    if args.cache:
        enable_compilation_cache(args.cache)
    shapes, faces, model = cactus_model(args.model)
    space = ModelSpace(model)
    seq = fitted_sequence(space, shapes, faces, args.sequence, args.frames)
    F = seq.frames
    out = {"frames": F, "tolerance": args.tolerance}
    t = time.perf_counter()
    exact = {lv: list(decode_frames(space, seq, level=lv)) for lv in ("coarse",)}
    out["exact_decode_fps_coarse"] = F / (time.perf_counter() - t)
    plan = PlaybackPlan(space, seq, args.tolerance)
    t = time.perf_counter()
    first = list(plan.play(0, F, "coarse"))
    s = time.perf_counter() - t
    out["first_pass"] = {"seconds": s, "fps": F / s, "keyframes": len(plan.keys)}
    for level in ("coarse", "full"):
        t = time.perf_counter()
        reps = 3
        for _ in range(reps):
            played = list(plan.play(0, F, level))
        s = (time.perf_counter() - t) / reps
        out[f"replay_{level}"] = {"seconds": s, "fps": F / s}
    diag = plan.diagonal
    errs, stated = [], []
    for f in first:
        if not f.exact:
            errs.append(float(np.linalg.norm(f.vertices - exact["coarse"][f.frame], axis=1).max()))
            stated.append(f.error * diag)
    full = list(plan.play(0, F, "full"))
    full_exact = list(decode_frames(space, seq, level="full"))
    ferrs = [
        float(np.linalg.norm(f.vertices - full_exact[f.frame], axis=1).max()) / diag
        for f in full
        if not f.exact
    ]
    del played
    out["interpolated_frames"] = len(errs)
    if errs:
        errs, stated = np.array(errs) / diag, np.array(stated) / diag
        out["coarse_error"] = {
            "max": float(errs.max()),
            "mean": float(errs.mean()),
            "max_stated": float(stated.max()),
            "max_actual_over_stated": float((errs / stated).max()),
        }
        out["full_error_max"] = float(max(ferrs))
        out["full_max_actual_over_stated"] = float(
            max(e / f.error for e, f in zip(ferrs, [f for f in full if not f.exact], strict=True))
        )
    print(json.dumps(out, indent=None if args.json else 2))


if __name__ == "__main__":
    main()
