"""Leave-one-out generalisation on the cactus (the paper's Fig. 9) against linear PCA.

    .venv/bin/python benchmarks/bench_generalisation.py [--n 15] [--leave-out 0,1,...] [--K 4]
        [--coarse 1000] [--eta 1e-3] [--models DIR] [--modes-by energy|vertex] [--scale-check]
        [--metric energy|vertex] [--json]

For every left-out pose i: a model of the other n-1 poses (K, J = n-2 modes, coarse vertices) is
built once (or read from --models DIR when a build of the same setting is there, its modes then
computed again from its spider by this code; new builds are written there), and for J = 1 .. n-2 the left-out pose is projected onto its first J modes
(`core.model.truncated`). Reported per J, averaged over the left-out poses:
  - mean vertex error of P[s] after rigid alignment, in % of the bounding-box diagonal, and the
    energy W[s, P[s]] (input resolution);
  - the same for linear PCA at the same J: the n-1 poses Procrustes-aligned to their mean,
    principal components of the vertex coordinates, the left-out pose aligned to the PCA mean
    and projected orthogonally;
  - the mean's error, and projection times.
--modes-by vertex: the same spider's modes taken from the vertex Gram matrix (the mass-weighted
L2 inner products of the arm nodes next to the mean, aligned onto it: PCA's order) instead of
eq. 11's, as `BuildOptions(modes_by="vertex")` builds them; variations by eq. 14 as before.
--scale-check: P[s] again at 0.5 and 0.7 times the projection's scale rho (interior points of C^J too); a W-closest point of the model does not move.
--metric vertex: project with `ProjectionOptions(metric="vertex")` (the vertex distance minimised).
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
    DEFAULT_ETA,
    BuildOptions,
    ModelSpace,
    ProjectionOptions,
    ShellEnergy,
    Spider,
    Topology,
    align_rigidly,
    build_model,
    gram_matrix,
    load_mesh_set,
    load_model,
    local_projection,
    principal_variations,
    project,
    rescale,
    save_model,
    truncated,
    weighted_midpoint,
)


def vertex_error(x, target, faces, diagonal):
    """Mean vertex distance after rigid alignment, % of the bounding-box diagonal."""
    aligned = align_rigidly(x, target, faces)
    return 100.0 * float(np.mean(np.linalg.norm(aligned - target, axis=1))) / diagonal


def pca_reconstruction(train, faces, s, J, rounds=5):
    """Linear PCA baseline: generalised Procrustes of `train`, J components, s projected."""
    mean = train[0]
    for _ in range(rounds):
        aligned = np.stack([align_rigidly(x, mean, faces) for x in train])
        mean = aligned.mean(0)
    X = (aligned - mean).reshape(len(train), -1)
    _, _, vt = np.linalg.svd(X, full_matrices=False)
    basis = vt[:J]
    y = (align_rigidly(s, mean, faces) - mean).ravel()
    return mean + (basis.T @ (basis @ y)).reshape(mean.shape)


def with_modes(model, modes_by):
    """The model with its modes computed again from its spider and mean by this code's
    `gram_matrix` and eq. 14 (`BuildOptions(modes_by=...)`), instead of a new build: a cached
    build keeps the modes of the code that made it."""
    space = ModelSpace(model)
    energy = space.coarse_energy
    spider = Spider(energy, model.weights, model.arms)
    G = gram_matrix(energy, spider, modes_by)
    pv = principal_variations(energy, spider, model.J, gram=G, modes_by=modes_by)
    return dataclasses.replace(
        model,
        gram=G,
        eigenvalues=pv.spectrum.eigenvalues,
        eigenvectors=pv.spectrum.eigenvectors,
        variations_coarse=pv.variations,
        reflections_coarse=pv.reflections,
        variations=space.prolong(pv.variations),
        reflections=space.prolong(pv.reflections),
        stats={**model.stats, "modes_by": modes_by},
    )


def scale_check(space, s, proj, faces, diagonal, factors=(0.5, 0.7)):
    """max over `factors` of |W change| / W and |vertex error change| (% points) of P[s] solved
    at factor * rho (scaling, local projection from the scaled beta, rescaling), coarse level."""
    options = ProjectionOptions()
    energy, poly = space.coarse_energy, space.coarse_polyhedron
    s_coarse = space.restrict(s)
    w0 = energy.energy(s_coarse, proj.coarse)
    err0 = vertex_error(space.prolong(proj.coarse), s, faces, diagonal)
    dw = derr = 0.0
    for f in factors:
        rho = f * proj.rho
        s_loc = weighted_midpoint(energy, poly.mean, s_coarse, rho, options.newton)
        local = local_projection(poly, s_loc, f * proj.beta, proj.local, options)
        P = rescale(energy, poly.mean, local.q, 1.0 / rho, space.rescale_step(options), options)
        dw = max(dw, abs(energy.energy(s_coarse, P) - w0) / w0)
        derr = max(derr, abs(vertex_error(space.prolong(P), s, faces, diagonal) - err0))
    return dw, derr


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n", type=int, default=15)
    p.add_argument("--leave-out", default=None, help="comma-separated poses (default: all)")
    p.add_argument("--K", type=int, default=4)
    p.add_argument("--coarse", type=int, default=1000)
    p.add_argument("--eta", type=float, default=DEFAULT_ETA, help="bending weight of W")
    p.add_argument("--models", default=None, help="folder to cache the leave-one-out builds")
    p.add_argument("--modes-by", choices=("energy", "vertex"), default="energy")
    p.add_argument("--scale-check", action="store_true")
    p.add_argument("--metric", choices=("energy", "vertex"), default="energy")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    paths = [data_file(f"goast/cactus/cactus{i}.ply") for i in range(args.n)]
    shapes, topology = load_mesh_set(paths)
    faces = topology.faces
    fine = ShellEnergy(Topology.from_faces(faces, shapes.shape[1]), eta=args.eta)
    Jmax = args.n - 2
    left_out = range(args.n) if args.leave_out is None else map(int, args.leave_out.split(","))
    folder = Path(args.models) if args.models else None
    if folder:
        folder.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in left_out:
        train = np.delete(shapes, i, axis=0)
        s = shapes[i]
        diagonal = float(np.linalg.norm(np.ptp(s, axis=0)))
        eta = "" if args.eta == DEFAULT_ETA else f"_eta{args.eta:g}"
        name = f"loo{i}_n{args.n}_K{args.K}_c{args.coarse}{eta}.spga"
        cached = folder / name if folder else None
        t0 = time.perf_counter()
        loaded = cached is not None and cached.exists()
        if loaded:
            model = load_model(cached)
        else:
            model = build_model(
                train,
                faces,
                BuildOptions(K=args.K, J=Jmax, coarse_vertices=args.coarse, eta=args.eta),
            )
            if cached is not None:
                save_model(model, cached)
        build_seconds = time.perf_counter() - t0
        if loaded or args.modes_by != "energy":
            model = with_modes(model, args.modes_by)
        mean_err = vertex_error(model.mean, s, faces, diagonal)
        mean_energy = fine.energy(s, model.mean)
        for J in range(1, Jmax + 1):
            space = ModelSpace(truncated(model, J))
            t0 = time.perf_counter()
            proj = project(space, s, ProjectionOptions(metric=args.metric))
            seconds = time.perf_counter() - t0
            pca = pca_reconstruction(train, faces, s, J)
            row = {
                "left_out": i,
                "J": J,
                "pga_error": vertex_error(proj.aligned_mesh, s, faces, diagonal),
                "pga_energy": proj.residual,
                "pca_error": vertex_error(pca, s, faces, diagonal),
                "pca_energy": float(fine.energy(s, pca)),
                "mean_error": mean_err,
                "mean_energy": float(mean_energy),
                "rho": proj.rho,
                "fell_back_to_mean": proj.stats.fell_back_to_mean,
                "seconds": seconds,
                "build_seconds": build_seconds,
            }
            if args.scale_check and not proj.stats.fell_back_to_mean:
                row["scale_dW"], row["scale_derror"] = scale_check(space, s, proj, faces, diagonal)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    table = []
    for J in range(1, Jmax + 1):
        sel = [r for r in rows if r["J"] == J]
        table.append(
            {
                "J": J,
                "poses": len(sel),
                **{
                    k: float(np.mean([r[k] for r in sel]))
                    for k in (
                        "pga_error",
                        "pca_error",
                        "pga_energy",
                        "pca_energy",
                        "mean_error",
                        "mean_energy",
                        "seconds",
                    )
                },
                "pga_better": int(sum(r["pga_error"] < r["pca_error"] for r in sel)),
                "pga_better_energy": int(sum(r["pga_energy"] < r["pca_energy"] for r in sel)),
                "fell_back": int(sum(r["fell_back_to_mean"] for r in sel)),
            }
        )
        checked = [r for r in sel if "scale_dW" in r]
        if checked:
            table[-1]["scale_dW_max"] = max(r["scale_dW"] for r in checked)
            table[-1]["scale_derror_max"] = max(r["scale_derror"] for r in checked)
    if args.json:
        print(json.dumps({"table": table, "rows": rows}))
    else:
        print(
            f"{'J':>3} {'PGA err %':>10} {'PCA err %':>10} {'PGA W':>10} {'PCA W':>10} "
            f"{'mean err %':>10} {'better':>7} {'better W':>8} {'s/proj':>7}"
        )
        for r in table:
            print(
                f"{r['J']:>3} {r['pga_error']:>10.3f} {r['pca_error']:>10.3f} "
                f"{r['pga_energy']:>10.3e} {r['pca_energy']:>10.3e} {r['mean_error']:>10.3f} "
                f"{r['pga_better']:>3}/{r['poses']:<3} {r['pga_better_energy']:>4}/{r['poses']:<3} "
                f"{r['seconds']:>7.2f}"
                + (
                    f"  scale check: W {r['scale_dW_max']:.1e}, error {r['scale_derror_max']:.4f}"
                    if "scale_dW_max" in r
                    else ""
                )
            )


if __name__ == "__main__":
    main()
