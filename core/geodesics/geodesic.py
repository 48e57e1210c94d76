r"""Discrete geodesic calculus (paper sections 3 and 8): K-geodesics, interpolation and extrapolation
for every real t, discrete exp / log, reflection, and the distance estimate sqrt(path energy).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from ..energy.deformation_energy import DeformationEnergy
from ..errors import ParameterError, SolverError
from ..mesh.topology import check_vertices
from ..solvers.gauge import align_to_references, stacked_gauge_dofs
from ..solvers.newton import NewtonOptions, NewtonReport, newton_minimize
from .elastic_average import ElasticAverageObjective, minimize_single_shape, weighted_midpoint
from .initial_paths import INITIAL_PATHS
from .path_energy import PathObjective, euler_lagrange_residual, path_energy
from .shooting import shoot_backward, shoot_forward

#: Newton's cap for a geodesic: the trust region descends at every step, and far poses of real
#: articulated shapes (limbs swung, hinges folded sharply) take 100-200 steps from the starts.
GEODESIC_MAX_ITER = 300


def _check_K(K) -> int:
    if int(K) != K or K < 1:
        raise ParameterError(f"K must be a positive integer, got {K}")
    return int(K)


@dataclass
class Geodesic:
    """A discrete K-geodesic: nodes s_0..s_K (K+1, M, 3), extendable beyond both ends by shooting."""

    energy: DeformationEnergy
    nodes: np.ndarray
    report: NewtonReport | None = None
    _extra: dict = field(default_factory=dict, repr=False)

    @property
    def K(self) -> int:
        return self.nodes.shape[0] - 1

    @property
    def path_energy(self) -> float:
        """K sum_k W[s_{k-1}, s_k] (eq. 7)."""
        return path_energy(self.energy, self.nodes)

    @property
    def distance(self) -> float:
        """sqrt(path energy): the discrete geodesic distance estimate."""
        return math.sqrt(max(self.path_energy, 0.0))

    @property
    def residual(self) -> float:
        """2-norm of the Euler-Lagrange residual (eq. 23) over the inner nodes."""
        if self.K < 2:
            return 0.0
        return float(np.linalg.norm(euler_lagrange_residual(self.energy, self.nodes)))

    def node(self, m: int) -> np.ndarray:
        """s_m for any integer m: inner nodes, or extrapolated by shooting beyond 0 and K."""
        m = int(m)
        if 0 <= m <= self.K:
            return self.nodes[m]
        if m in self._extra:
            return self._extra[m]
        if m > self.K:
            prev, cur = self.node(m - 2), self.node(m - 1)
            self._extra[m] = shoot_forward(self.energy, prev, cur)[0]
        else:
            cur, nxt = self.node(m + 1), self.node(m + 2)
            self._extra[m] = shoot_backward(self.energy, cur, nxt)[0]
        return self._extra[m]

    def at(self, t: float, options: NewtonOptions = NewtonOptions()) -> np.ndarray:
        """I(s_0, s_K, t) for real t (eq. 24 between neighbouring nodes, shooting outside [0, 1])."""
        if not np.isfinite(t):
            raise ParameterError(f"t must be a finite number, got {t}")
        x = t * self.K
        m = math.floor(x + 1e-12)
        tau = x - m
        if tau < 1e-12:
            return self.node(m).copy()
        if tau > 1.0 - 1e-12:
            return self.node(m + 1).copy()
        return weighted_midpoint(self.energy, self.node(m), self.node(m + 1), tau, options)


def initial_path(energy: DeformationEnergy, a, b, K: int, init="rotation") -> np.ndarray:
    """Starting nodes (K+1, M, 3) for a geodesic solve: 'linear', 'rotation', 'nric' or given inner
    nodes (see `initial_paths.py`)."""
    faces = energy.topology.faces
    if isinstance(init, str):
        if init not in INITIAL_PATHS:
            raise ParameterError(f"init must be one of {sorted(INITIAL_PATHS)}, got '{init}'")
        inner = (
            INITIAL_PATHS[init](a, b, np.arange(1, K) / K, faces)
            if K > 1
            else np.zeros((0,) + a.shape)
        )
    else:
        inner = np.asarray(init, dtype=np.float64).reshape((K - 1,) + a.shape)
    return np.concatenate([a[None], inner, b[None]])


def geodesic(
    energy: DeformationEnergy,
    a: np.ndarray,
    b: np.ndarray,
    K: int = 4,
    init="rotation",
    options: NewtonOptions = NewtonOptions(max_iter=GEODESIC_MAX_ITER),
    callback=None,
    cascade: bool = False,
) -> Geodesic:
    """The discrete K-geodesic from a to b: minimiser of E over s_1..s_{K-1} (eqs. 7, 23).

    All inner shapes are solved at once by Newton on the block-tridiagonal system, each with its
    rigid gauge fixed by 6 constraints against its starting shape. options.tol bounds the 2-norm of
    the Euler-Lagrange residual (eq. 23). init: 'rotation' (default; per-face rotation blending),
    'linear' (vertex blend after rigid alignment), 'nric' (edge lengths and dihedral angles
    blended, shapes reconstructed) or an array of the K-1 inner shapes.
    cascade (even K >= 4): start from the K/2-geodesic (solved the same way, from `init`) with
    the midpoints of its segments added; the report is the final level's.
    """
    K = _check_K(K)
    topo = energy.topology
    a = check_vertices(a, topo, name="start shape")
    b = check_vertices(b, topo, name="end shape")
    if cascade and K >= 4 and K % 2 == 0:
        # The K/2-geodesic (itself by the cascade), its nodes kept and the midpoints between
        # them solved as elastic averages: a start on the K-geodesic's own path.
        half = geodesic(energy, a, b, K // 2, init, options, cascade=True)
        nodes = np.empty((K + 1,) + a.shape)
        nodes[0::2] = half.nodes
        for k in range(K // 2):
            nodes[2 * k + 1] = weighted_midpoint(energy, half.nodes[k], half.nodes[k + 1], 0.5)
        init = nodes[1:-1]
    nodes = initial_path(energy, a, b, K, init)
    if K == 1:
        return Geodesic(energy, nodes, NewtonReport(converged=True))
    inner = nodes[1:-1]
    objective = PathObjective(energy, a, b, K)
    # The path gradient is K times the Euler-Lagrange residual of eq. 23.
    newton_options = dataclasses.replace(options, tol=options.tol * K)
    x, report = newton_minimize(
        objective, inner.ravel(), stacked_gauge_dofs(inner), newton_options, callback
    )
    report.gradient_norm /= K
    report.initial_gradient_norm /= K
    report.round_off_floor /= K
    nodes = objective.nodes(x)
    nodes[1:-1] = align_to_references(nodes[1:-1], inner, topo.faces)
    return Geodesic(energy, nodes, report)


def interpolate(
    energy: DeformationEnergy,
    a,
    b,
    t: float,
    K: int = 4,
    init="rotation",
    options: NewtonOptions = NewtonOptions(),
) -> np.ndarray:
    """I(a, b, t) for any real t: the K-geodesic's nodes, eq. 24 in between, shooting outside."""
    return geodesic(energy, a, b, K, init, options).at(t, options)


def discrete_log(energy: DeformationEnergy, a, b, K: int = 4, **kwargs) -> np.ndarray:
    """LOG_a(b) = K (s_1 - a) with s_1 the first inner node of the K-geodesic from a to b."""
    g = geodesic(energy, a, b, K, **kwargs)
    return g.K * (g.nodes[1] - g.nodes[0])


def discrete_exp(energy: DeformationEnergy, a, v, K: int = 4) -> np.ndarray:
    """EXP_a(v) = s_K by K-1 shooting steps from s_0 = a, s_1 = a + v / K."""
    K = _check_K(K)
    nodes = [np.asarray(a, dtype=np.float64), np.asarray(a, dtype=np.float64) + np.asarray(v) / K]
    for _ in range(K - 1):
        nodes.append(shoot_forward(energy, nodes[-2], nodes[-1])[0])
    return nodes[K]


def variational_reflection(
    energy: DeformationEnergy,
    mean,
    p,
    options: NewtonOptions = NewtonOptions(),
    unbounded_below: float = 10.0,
) -> np.ndarray:
    """argmin_q 2 W[mean, q] - W[p, q], from the mean: an approximate reflection of p at mean.

    For W[x, q] = |x - q|^2 the objective is |q - (2 mean - p)|^2 + const, so this is exact in the
    Euclidean limit and second-order accurate for p near the mean; it needs no 3-geodesic
    through the mean to exist, which is where it serves (`principal_variations` falls back to it
    where shooting fails and reports it). Raises SolverError when Newton does not converge, or as
    soon as the objective falls below `unbounded_below` times its Euclidean minimum -2 W[p, mean]
    (far from p the objective is unbounded below; the guard spares Newton's whole cap there)."""
    mean = np.asarray(mean, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    objective = ElasticAverageObjective(energy, undeformed=[(2.0, mean), (-1.0, p)], signed=True)
    floor = -2.0 * unbounded_below * max(energy.energy(p, mean), 0.0)

    def running_off(report):
        if floor < 0.0 and report.energy < floor:  # p == mean: W is round-off, no guard
            raise SolverError(
                f"objective {report.energy:.3e} fell below {floor:.3e} after {report.iterations} "
                "Newton steps (unbounded below)"
            )

    try:
        return minimize_single_shape(energy, objective, mean, options, callback=running_off)[0]
    except SolverError as exc:
        raise SolverError(f"variational reflection at the mean did not converge: {exc}") from exc


def reflect(
    energy: DeformationEnergy, mean, p, options: NewtonOptions = NewtonOptions()
) -> np.ndarray:
    """Discrete reflection of p at mean: I(mean, p, -1).

    One backward shooting step, so that (reflection, mean, p) is a discrete 3-geodesic. When p is
    too far from the mean for one step to converge (or it folds a triangle), the K-geodesic from
    the mean to p is extrapolated to t = -1 in K short steps instead, K = 2, 4, 8: the same point
    up to the time discretisation.
    """
    mean = np.asarray(mean, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    try:
        return shoot_backward(energy, mean, p)[0]
    except SolverError as exc:
        failure = exc
    for K in (2, 4, 8):
        try:
            return geodesic(energy, mean, p, K, options=options).node(-K)
        except SolverError as exc:
            failure = exc
    raise SolverError(f"reflection at the mean failed in 1 to 8 shooting steps: {failure}")
