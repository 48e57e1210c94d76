"""Sparse direct solvers for one Newton step on the discrete geodesic path Hessian (cactus, K = 4).

Builds the path Hessian H and gradient g of E = K sum_k W[s_{k-1}, s_k] at the vertex-linear blend
between two meshes (core.path_energy.PathObjective, exactly what Newton assembles; 3 free shapes for
K = 4) and compares, per Newton step, for tau = 0 (the blend itself) and a tau that makes H + tau I
positive definite (tau in units of alpha = mean diag H, as core.newton.ReducedSystem scales it):

  (C) the default of core.newton: the 6 gauge dofs per shape (core.gauge.stacked_gauge_dofs)
      eliminated (rows / columns zeroed, diagonal alpha), the reduced SPD matrix factorised by
      core.linear_solvers.SPDSolver on each backend: symbolic analysis once per Newton solve
      (`ReducedSystem(...)`), numeric refactorisation per step with the analysis reused, one solve;
  (A) the KKT matrix [[H + tau I, C^T], [C, 0]] with the 6 mass-weighted rigid constraints per shape
      (core.rigid.rigid_constraint_matrix) factorised directly by PARDISO, real symmetric
      indefinite (mtype -2, Bunch-Kaufman + pivot perturbation + iterative refinement); needs
      pypardiso (skipped without it);
  (B) "pinned + Woodbury", the former core.kkt (a local copy here, for comparison only):
      A = H + tau I + alpha E E^T (E: the 9 dofs of 3 far-apart vertices per shape) factorised by
      SPDSolver, Z = A^{-1} [E, C^T] (45 right-hand sides), a 45 x 45 dense correction: the exact
      KKT step of (A) without an indefinite factorisation.

(C) and (A) use different gauges, so their steps differ by (per shape) an infinitesimal rigid motion
and, away from a critical point, by more: W is rigid-invariant, so H r_rot = omega x g != 0 where
g != 0, and the two constrained steps differ to first order in |g|. "dx vs A" is
|dx - dx_A| / |dx_A|; "mod rigid" the same after projecting dx - dx_A off the rigid fields
(core.gauge.rigid_fields, per shape); both vanish only where the rigid fields span null(H) (see
tests/core_tests/test_linear_solvers.py::test_reduced_step_is_kkt_step_modulo_rigid_motions). The exact
check of (C) is against PARDISO on the KKT matrix with the gauge-dof constraints [[H, E_g], [E_g^T,
0]] (E_g: unit vectors of the eliminated dofs), the same step by another route: "dx vs KKT(E_g)".

Times are medians over --repeat runs (wall clock; CPU time in brackets where it differs by > 15 %,
since PARDISO and CHOLMOD-with-BLAS use both cores and the machine may be shared). "symbolic" is the
per-pattern analysis, once per Newton solve (for C: building ReducedSystem; for A: phase 11);
"numeric" the factorisation with the analysis reused (for backends without reuse, a full one);
"step" = numeric + solves (+ the reduced matrix, for C), what each further Newton step costs;
"fresh" = symbolic + step. Peak memory is the growth of the process high-water mark (VmHWM, reset
through /proc/self/clear_refs) during one factorisation.

    .venv/bin/python benchmarks/bench_linear_solvers.py --repeat 3
    .venv/bin/python benchmarks/bench_linear_solvers.py --repeat 3 --backends cvxopt,scipy --taus 0
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import scipy
import scipy.sparse as sp

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _data import data_file  # noqa: E402
from shellpga.core import (  # noqa: E402
    BACKEND_PREFERENCE,
    PathObjective,
    ReducedSystem,
    ShellEnergy,
    SPDSolver,
    available_backends,
    factorize_spd,
    far_apart_vertices,
    load_mesh,
    rigid_constraint_matrix,
    rigid_fields,
    stacked_gauge_dofs,
)
from shellpga.core.errors import FactorizationError  # noqa: E402

# --- problem ---


def build_problem(path0, path1, K: int = 4) -> dict:
    """Path Hessian H, gradient g, gauge dofs, constraints C, pins, rigid fields at the blend."""
    m0, m1 = load_mesh(path0), load_mesh(path1)
    objective = PathObjective(ShellEnergy(m0.topology), m0.vertices, m1.vertices, K)
    inner = np.stack([(1 - k / K) * m0.vertices + (k / K) * m1.vertices for k in range(1, K)])
    x = inner.ravel()
    H = objective.hessian(x).tocsr()
    H.sort_indices()
    nf, M = K - 1, m0.vertices.shape[0]
    faces = m0.topology.faces
    pins = np.concatenate(
        [3 * (k * M + far_apart_vertices(s))[:, None] + np.arange(3) for k, s in enumerate(inner)]
    ).ravel()
    return {
        "H": H,
        "g": objective.gradient(x),
        "fixed": stacked_gauge_dofs(inner),
        "C": sp.block_diag([rigid_constraint_matrix(s, faces) for s in inner], format="csr"),
        "R": sp.block_diag([rigid_fields(s) for s in inner], format="csr").toarray(),
        "pins": pins,
        "alpha": float(np.mean(np.abs(H.diagonal()))),
        "M": M,
        "nf": nf,
    }


def selection(n, dofs) -> sp.csr_matrix:
    """(len(dofs), n) rows of the identity."""
    return sp.csr_matrix((np.ones(len(dofs)), (np.arange(len(dofs)), dofs)), shape=(len(dofs), n))


# --- measuring ---


def _hwm_kb() -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _reset_hwm() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_mb(fn):
    """(result, MB the high-water mark grew during fn) - None where /proc does not allow it."""
    base = _hwm_kb() if _reset_hwm() else None
    out = fn()
    top = _hwm_kb()
    return out, (None if base is None or top is None else (top - base) / 1024)


class Timer:
    def __init__(self):
        self.wall: dict[str, list[float]] = {}
        self.cpu: dict[str, list[float]] = {}

    def __call__(self, key, fn, *args):
        w, c = time.perf_counter(), time.process_time()
        out = fn(*args)
        self.wall.setdefault(key, []).append(time.perf_counter() - w)
        self.cpu.setdefault(key, []).append(time.process_time() - c)
        return out

    def med(self, key) -> float:
        return statistics.median(self.wall[key])

    def fmt(self, key) -> str:
        if key not in self.wall:
            return "-"
        w, c = statistics.median(self.wall[key]), statistics.median(self.cpu[key])
        s = f"{w:.3f}" if w < 10 else f"{w:.1f}"
        return s if abs(c - w) < 0.15 * w + 0.005 else f"{s} ({c:.2f})"

    def derive(self, key, parts) -> None:
        """self[key] := sum of the medians of the parts present."""
        parts = [p for p in parts if p in self.wall]
        self.wall[key] = [sum(statistics.median(self.wall[p]) for p in parts)]
        self.cpu[key] = [sum(statistics.median(self.cpu[p]) for p in parts)]


def rel(a, b) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), np.finfo(float).tiny))


def off_rigid(d, R) -> np.ndarray:
    """d minus its least-squares projection onto the columns of R."""
    return d - R @ np.linalg.lstsq(R, d, rcond=None)[0]


# --- (C) gauge elimination + SPDSolver ---


def bench_reduced(backend, P, tau_rel, repeat):
    t = Timer()
    H, fixed = P["H"], P["fixed"]
    row = {"method": f"C gauge elimination / {backend}"}
    for _ in range(repeat):
        system = t("symbolic", ReducedSystem, H, fixed, backend)
    A = t("matrix", system.matrix, H, tau_rel)
    rhs = -P["g"].copy()
    rhs[fixed] = 0.0
    try:
        factor, row["mem"] = peak_mb(lambda: t("numeric", system.solver.factorize, A))
    except FactorizationError as exc:
        row["note"] = f"reduced matrix not PD: {exc}"
        return row
    for _ in range(repeat - 1):
        t("matrix", system.matrix, H, tau_rel)
        factor = t("numeric", system.solver.factorize, A)
    for _ in range(repeat):
        dx = t("solve", factor.solve, rhs)
    row["res"] = rel(A @ dx, rhs)
    dx[fixed] = 0.0
    t.derive("step", ("matrix", "numeric", "solve"))
    t.derive("fresh", ("symbolic", "step"))
    row.update(dx=dx, t=t, reuse="yes" if system.solver.reuses_analysis else "no")
    return row


# --- (A) KKT by PARDISO, symmetric indefinite ---


def _upper_with_diagonal(Kf):
    """Upper triangle in CSR with every diagonal entry stored (explicit zeros where the KKT matrix
    has its zero block): PARDISO's symmetric modes need the full diagonal."""
    U = sp.triu(Kf, k=1, format="coo")
    N = Kf.shape[0]
    idx = np.arange(N)
    Ku = sp.csr_matrix(
        (
            np.concatenate([U.data, Kf.diagonal()]),
            (np.concatenate([U.row, idx]), np.concatenate([U.col, idx])),
        ),
        shape=Kf.shape,
    )
    Ku.sort_indices()
    return Ku


def _pardiso_phase(ps, Ku, phase, b):
    ps.set_phase(phase)
    return ps._call_pardiso(Ku, np.asfortranarray(b))


def bench_kkt_pardiso(P, Hs, C, repeat, label):
    """PARDISO mtype -2 on [[Hs, C^T], [C, 0]] (phases 11 / 22 / 33, pypardiso's private API)."""
    import pypardiso

    t = Timer()
    r = -P["g"]
    Kf = sp.bmat([[Hs, C.T], [C, None]], format="csr")
    Ku = _upper_with_diagonal(Kf)
    b = np.concatenate([r, np.zeros(C.shape[0])])[:, None]
    row = {"method": label}
    ps = pypardiso.PyPardisoSolver(mtype=-2)
    ps._check_A(Ku)
    try:
        t("symbolic", _pardiso_phase, ps, Ku, 11, b)
        _, row["mem"] = peak_mb(lambda: t("numeric", _pardiso_phase, ps, Ku, 22, b))
        for _ in range(repeat - 1):
            t("numeric", _pardiso_phase, ps, Ku, 22, b)
        for _ in range(repeat):
            x = t("solve", _pardiso_phase, ps, Ku, 33, b)[:, 0]
        npos, nneg, npert = ps.get_iparm(22), ps.get_iparm(23), ps.get_iparm(14)
        row["note"] = (
            f"inertia (+{npos}, -{nneg}) of n + m = {Kf.shape[0]}; {npert} perturbed pivots; "
            f"{ps.get_iparm(7)} refinement steps"
        )
    finally:
        ps.free_memory(everything=True)
    t.derive("step", ("numeric", "solve"))
    t.derive("fresh", ("symbolic", "step"))
    row.update(res=rel(Kf @ x, b[:, 0]), dx=x[: Hs.shape[0]], t=t, reuse="yes")
    return row


# --- (B) pinned + Woodbury (the former core.kkt.GaugedSystem), for comparison only ---


class PinnedWoodbury:
    """Exact solve of [[Hs, C^T], [C, 0]] [dx; lam] = [r; 0] with SPD factorisations only.

    A = Hs + alpha E E^T is SPD when Hs is PD on ker E^T. With U = [E, C^T] and
    D = diag(I / alpha, 0): A dx + U y = r, U^T dx = D y, y = [-alpha E^T dx; lam], so
    (U^T A^{-1} U - D) y = U^T A^{-1} r and dx = A^{-1} (r - U y).
    """

    def __init__(self, Hs, C, pins, alpha, solver: SPDSolver):
        n = Hs.shape[0]
        self.A = (Hs + alpha * selection(n, pins).T @ selection(n, pins)).tocsr()
        self.A.sort_indices()
        self.U = np.zeros((n, pins.size + C.shape[0]))
        self.U[pins, np.arange(pins.size)] = 1.0
        self.U[:, pins.size :] = C.T.toarray()
        self.D = np.zeros(self.U.shape[1])
        self.D[: pins.size] = 1.0 / alpha
        self.p = pins.size
        self.solver = solver

    def factorize(self):
        self.factor = self.solver.factorize(self.A)
        self.Z = self.factor.solve(self.U)
        self.S = self.U.T @ self.Z - np.diag(self.D)

    def solve(self, r):
        x0 = self.factor.solve(r)
        y = np.linalg.solve(self.S, self.U.T @ x0)
        return x0 - self.Z @ y, y[self.p :]


def bench_pinned(backend, P, Hs, repeat):
    t = Timer()
    C, pins, alpha, r = P["C"], P["pins"], P["alpha"], -P["g"]
    row = {"method": f"B pinned + Woodbury / {backend}"}
    A = (Hs + alpha * selection(Hs.shape[0], pins).T @ selection(Hs.shape[0], pins)).tocsr()
    for _ in range(repeat):
        solver = t("symbolic", SPDSolver, A, backend)
    pw = PinnedWoodbury(Hs, C, pins, alpha, solver)
    try:
        _, row["mem"] = peak_mb(lambda: t("numeric", solver.factorize, pw.A))
    except FactorizationError as exc:
        row["note"] = f"pinned A not PD: {exc}"
        return row
    for _ in range(repeat - 1):
        t("numeric", solver.factorize, pw.A)
    for _ in range(repeat):
        t("numeric + 45 rhs + 45x45", pw.factorize)
        dx, lam = t("solve", pw.solve, r)
    t.wall["solve 45 rhs"] = [
        w - n for w, n in zip(t.wall["numeric + 45 rhs + 45x45"], t.wall["numeric"], strict=False)
    ]
    t.cpu["solve 45 rhs"] = [
        w - n for w, n in zip(t.cpu["numeric + 45 rhs + 45x45"], t.cpu["numeric"], strict=False)
    ]
    t.derive("step", ("numeric + 45 rhs + 45x45", "solve"))
    t.derive("fresh", ("symbolic", "step"))
    kkt = np.concatenate([Hs @ dx + C.T @ lam, C @ dx])
    row.update(res=rel(kkt, np.concatenate([r, 0 * lam])), dx=dx, t=t)
    row["reuse"] = "yes" if solver.reuses_analysis else "no"
    return row


# --- driver ---


COLUMNS = (
    ("symbolic", "symbolic s"),
    ("numeric", "numeric s"),
    ("solve", "solve s"),
    ("solve 45 rhs", "+45 rhs s"),
    ("step", "step s"),
    ("fresh", "fresh s"),
)


def print_table(rows, tau_rel, P):
    ref = next(
        (r["dx"] for r in rows if r["method"].startswith("A KKT / pardiso") and "dx" in r), None
    )
    exact = next((r["dx"] for r in rows if r["method"].startswith("A' ") and "dx" in r), None)
    print(f"\n#### tau = {tau_rel:g} alpha\n")
    print(
        "| method / backend | "
        + " | ".join(h for _, h in COLUMNS)
        + " | peak MB | residual | dx vs A | mod rigid | dx vs KKT(E_g) | reuse | note |"
    )
    print("|" + "---|" * (len(COLUMNS) + 8))
    for r in rows:
        t = r.get("t") or Timer()
        mem = r.get("mem")
        dx = r.get("dx")

        def cmp(other, dx=dx, rigid=False):
            if dx is None or other is None or dx is other:
                return "-"
            d = dx - other
            if rigid:
                d = off_rigid(d, P["R"])
            return f"{np.linalg.norm(d) / np.linalg.norm(other):.1e}"

        res = r.get("res")
        print(
            f"| {r['method']} | "
            + " | ".join(t.fmt(c) for c, _ in COLUMNS)
            + f" | {'-' if mem is None else f'{mem:.0f}'} | {'-' if res is None else f'{res:.1e}'}"
            f" | {cmp(ref)} | {cmp(ref, rigid=True)} | {cmp(exact)} | {r.get('reuse', '-')}"
            f" | {r.get('note', '')} |"
        )
    sys.stdout.flush()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement (median)")
    ap.add_argument("--mesh0", default="goast/cactus/cactus0.ply", help="under ../shared/data")
    ap.add_argument("--mesh1", default="goast/cactus/cactus1.ply", help="under ../shared/data")
    ap.add_argument("--K", type=int, default=4, help="path segments (K - 1 free shapes)")
    ap.add_argument(
        "--backends", default=",".join(BACKEND_PREFERENCE), help="SPD backends for method C"
    )
    ap.add_argument(
        "--woodbury-backends", default="cvxopt,pardiso", help="SPD backends for method B"
    )
    ap.add_argument("--taus", default="0,auto", help="tau values (x alpha), or 'auto'")
    ap.add_argument("--mkl-threads", type=int, default=None, help="MKL threads for PARDISO")
    args = ap.parse_args(argv)
    available = available_backends()

    def usable(names):
        out = []
        for b in (s for s in names.split(",") if s):
            if b in available:
                out.append(b)
            else:
                print(f"skipping backend {b!r}: not available here (available: {available})")
        return out

    backends, woodbury = usable(args.backends), usable(args.woodbury_backends)
    have_pardiso = "pardiso" in available
    if not have_pardiso:
        print("pypardiso not available: skipping method A (KKT / PARDISO); no reference step")
    if args.mkl_threads and have_pardiso:
        import pypardiso

        pypardiso.PyPardisoSolver().libmkl.MKL_Set_Num_Threads(args.mkl_threads)

    load0 = os.getloadavg()
    t0 = time.perf_counter()
    P = build_problem(data_file(args.mesh0), data_file(args.mesh1), args.K)
    H, alpha, n = P["H"], P["alpha"], P["H"].shape[0]
    print(
        f"path Hessian: n = {n:,} ({P['nf']} free shapes x {P['M']} vertices x 3), "
        f"nnz = {H.nnz:,}, {P['fixed'].size} gauge dofs, m = {P['C'].shape[0]} constraints, "
        f"alpha = mean |diag| = {alpha:.4g}; built in {time.perf_counter() - t0:.1f} s"
    )
    versions = []
    for mod in ("cvxopt", "pypardiso", "cholespy", "qdldl"):
        try:
            versions.append(f"{mod} {__import__(mod).__version__}")
        except Exception:  # absent, or no __version__
            pass
    print(
        f"python {platform.python_version()}, {platform.machine()}, numpy {np.__version__}, "
        f"scipy {scipy.__version__}, {', '.join(versions)}; {os.cpu_count()} CPUs, "
        f"load average at start {load0[0]:.2f} / {load0[1]:.2f} / {load0[2]:.2f} (1/5/15 min); "
        f"repeat {args.repeat}; backends available: {available}"
    )
    taus = []
    for tok in args.taus.split(","):
        if tok == "auto":  # smallest tau (decades of alpha) with H + tau I PD
            for f in (1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0):
                try:
                    factorize_spd(H + f * alpha * sp.eye(n))
                    taus.append(f)
                    break
                except FactorizationError:
                    continue
        else:
            taus.append(float(tok))
    for tau_rel in taus:
        Hs = (H + tau_rel * alpha * sp.eye(n)).tocsr() if tau_rel else H
        try:
            factorize_spd(Hs)
            pd = "H + tau I is PD"
        except FactorizationError:
            pd = "H + tau I is not PD"
        print(f"\ntau = {tau_rel:g} alpha = {tau_rel * alpha:.4g}: {pd}")
        rows = []
        if have_pardiso:
            rows.append(bench_kkt_pardiso(P, Hs, P["C"], args.repeat, "A KKT / pardiso mtype -2"))
            # (C)'s own constraints: the reduced step by another route (exactness check)
            Eg = selection(n, P["fixed"])
            rows.append(bench_kkt_pardiso(P, Hs, Eg, 1, "A' KKT, gauge-dof constraints / pardiso"))
        for b in backends:
            rows.append(bench_reduced(b, P, tau_rel, args.repeat))
        for b in woodbury:
            rows.append(bench_pinned(b, P, Hs, args.repeat))
        print_table(rows, tau_rel, P)
    load1 = os.getloadavg()
    print(
        f"\nload average at end {load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f}; "
        f"total {time.perf_counter() - t0:.0f} s"
    )


if __name__ == "__main__":
    main()
