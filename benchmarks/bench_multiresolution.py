"""Time groupwise decimation and prolongation; compare the prolongation errors of (a) and (b).

    .venv/bin/python benchmarks/bench_multiresolution.py [--target 1000] [--relax 3] [--json]

Decimation: the 15 cactus poses (5261 vertices) and the 48 horse-gallop frames to `--target`.
Prolongation on the cactus: (a) the detail encoding fitted on all poses (in-sample) and without
the pose it reproduces (leave-one-out); (b) the elastic relaxation W[ref, x] with the kept vertices
pinned, ref = the nearest other pose (coarse RMS after rigid alignment), started from (a), for the
first `--relax` poses (a first solve compiles the kernels and is not timed). Errors: vertex
distance / bounding-box diagonal of the reproduced pose, max and RMS (the RMS over the poses).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _data import data_dir, data_file  # noqa: E402
from shellpga.core import (  # noqa: E402
    Prolongation,
    ShellEnergy,
    decimate_groupwise,
    load_mesh_set,
    relax_fine,
    rigid_alignment,
)
from shellpga.core.errors import ConvergenceError  # noqa: E402


def errors(x, s):
    e = np.linalg.norm(x - s, axis=-1) / np.linalg.norm(np.ptp(s, axis=0))
    return float(e.max()), float(np.mean(e**2))


def summary(rows):
    """(max of max, RMS over all vertices of all poses) from per-pose (max, mean square)."""
    rows = np.asarray(rows)
    return float(rows[:, 0].max()), float(np.sqrt(rows[:, 1].mean()))


def time_decimation(shapes, faces, target):
    t0 = time.perf_counter()
    dec = decimate_groupwise(shapes, faces, target)
    return dec, time.perf_counter() - t0


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--target", type=int, default=1000)
    p.add_argument("--relax", type=int, default=3, help="poses relaxed by (b)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    out = {}

    cactus, topology = load_mesh_set([data_file(f"goast/cactus/cactus{i}.ply") for i in range(15)])
    dec, secs = time_decimation(cactus, topology.faces, args.target)
    out["decimation"] = [
        {"set": "cactus", "n": 15, "M": cactus.shape[1], "m": dec.n_vertices, "seconds": secs}
    ]
    gallop = sorted((data_dir() / "sumner-horse" / "gallop").glob("*.obj.gz"))
    if gallop:
        horse, htop = load_mesh_set(gallop)
        hdec, hsecs = time_decimation(horse, htop.faces, args.target)
        out["decimation"].append(
            {
                "set": "horse gallop",
                "n": len(gallop),
                "M": horse.shape[1],
                "m": hdec.n_vertices,
                "seconds": hsecs,
            }
        )

    coarse = dec.restrict(cactus)
    t0 = time.perf_counter()
    prolong = Prolongation.fit(dec, cactus)
    fit_secs = time.perf_counter() - t0
    t0 = time.perf_counter()
    fine = prolong(coarse)
    prolong_secs = (time.perf_counter() - t0) / 15
    in_sample = [errors(fine[s], cactus[s]) for s in range(15)]
    loo = []
    for s in range(15):
        others = [k for k in range(15) if k != s]
        loo.append(errors(Prolongation.fit(dec, cactus[others])(coarse[s]), cactus[s]))

    energy = ShellEnergy(topology)
    relaxed, relaxed_loo, relax_secs, failures = [], [], [], 0
    a_rows = []
    for s in range(-1, args.relax):
        target = max(s, 0)
        rms = [
            np.inf if k == target else _aligned_rms(coarse[k], coarse[target]) for k in range(15)
        ]
        ref = int(np.argmin(rms))
        others = [k for k in range(15) if k != target]
        start_loo = Prolongation.fit(dec, cactus[others])(coarse[target])
        t0 = time.perf_counter()
        try:
            x = relax_fine(energy, cactus[ref], fine[target], dec.kept)
            x_loo = relax_fine(energy, cactus[ref], start_loo, dec.kept)
        except ConvergenceError:
            failures += 1
            continue
        if s < 0:
            continue  # compile run
        relax_secs.append((time.perf_counter() - t0) / 2)
        relaxed.append(errors(x, cactus[target]))
        relaxed_loo.append(errors(x_loo, cactus[target]))
        a_rows.append((in_sample[target], loo[target]))

    a_in, a_loo = summary(in_sample), summary(loo)
    sub_in = summary([r[0] for r in a_rows])
    sub_loo = summary([r[1] for r in a_rows])
    out["prolongation"] = {
        "fit_seconds": fit_secs,
        "prolong_seconds_per_shape": prolong_secs,
        "a_in_sample": a_in,
        "a_leave_one_out": a_loo,
        "a_in_sample_relaxed_poses": sub_in,
        "a_leave_one_out_relaxed_poses": sub_loo,
        "b_from_a_in_sample": summary(relaxed) if relaxed else None,
        "b_from_a_leave_one_out": summary(relaxed_loo) if relaxed_loo else None,
        "b_seconds_per_shape": float(np.mean(relax_secs)) if relax_secs else None,
        "b_failures": failures,
        "b_poses": args.relax,
    }
    if args.json:
        print(json.dumps(out))
        return
    print("| set | n | M | m | decimation s |\n|---|---|---|---|---|")
    for r in out["decimation"]:
        print(f"| {r['set']} | {r['n']} | {r['M']} | {r['m']} | {r['seconds']:.2f} |")
    pr = out["prolongation"]
    print(
        f"\nfit (a): {fit_secs:.3f} s; prolong (a): {1e3 * prolong_secs:.2f} ms/shape; "
        f"relax (b): {pr['b_seconds_per_shape'] or float('nan'):.2f} s/shape "
        f"({failures} failed)\n"
    )
    print("| cactus, error / bbox diagonal | poses | max | RMS |\n|---|---|---|---|")
    rows = [
        ("(a) in-sample", "all 15", a_in),
        ("(a) leave-one-out", "all 15", a_loo),
        ("(a) in-sample", f"0..{args.relax - 1}", sub_in),
        ("(a) leave-one-out", f"0..{args.relax - 1}", sub_loo),
        ("(b) from (a), in-sample", f"0..{args.relax - 1}", pr["b_from_a_in_sample"]),
        ("(b) from (a), leave-one-out", f"0..{args.relax - 1}", pr["b_from_a_leave_one_out"]),
    ]
    for name, poses, v in rows:
        if v is not None:
            print(f"| {name} | {poses} | {v[0]:.2e} | {v[1]:.2e} |")


def _aligned_rms(source, target):
    R, b = rigid_alignment(source, target)
    return float(np.sqrt(np.mean((source @ R.T + b - target) ** 2)))


if __name__ == "__main__":
    main()
