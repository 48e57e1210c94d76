r"""Time-discrete PGA from a Fréchet-mean spider: approximate Gram matrix, spectrum, principal
variations and their reflections (paper section 4, eqs. 11 and 14).

With a_i = the node of arm i one step from the mean m (sigma = 1/K),
    G_ij = ( W[m, a_i] + W[m, a_j] - (W[a_i, a_j] + W[a_j, a_i]) / 2 ) / (2 n sigma^2)     (eq. 11)
is symmetric by construction. For an eigenvector w_j (scaled so that sum_i |w_ji| = 1)
    p_j = argmin_p sum_i |w_ji| W[b_i, p],   b_i = a_i if w_ji >= 0, else a_i reflected at m  (eq. 14)
and p_-j = the reflection of p_j at m, so that (p_-j, m, p_j) is a discrete 3-geodesic.

Where no 3-geodesic continues a point through the mean (shooting stalls: between distant poses
with near-folded hinges), the reflection falls back to the variational one,
argmin_q 2 W[m, q] - W[a, q] (exact in the Euclidean limit, `geodesic.variational_reflection`);
where that has no minimiser either (it is unbounded below for distant a), the arm node drops out
of eq. 14 for the modes that weigh it negatively (the other weights renormalised).
`PrincipalVariations.approximate` lists both and the largest weight fraction dropped from a mode;
the model's stats carry it. A variation p_j that cannot be reflected is an error.

Which inner product orders the modes (`MODE_METRICS`, a build option): 'energy' is eq. 11 (the
metric of W at the mean, the paper's); 'vertex' is the lumped-mass L2 product of the arm nodes
aligned onto the mean,
    G_ij = K^2 / n <a_i - m, a_j - m>_M,
the inner product linear PCA maximises variance in. W prices a limb's swing about its base at the
hinges there, while the swing moves every vertex of the limb: eq. 11 ranks such a mode late, the
vertex product early. Eq. 14 builds the variations from
either's eigenvectors alike.

Eq. 11's matrix is centred by the spider's weights omega (`centred_gram`), a departure from the
paper: at the Frechet mean sum_i omega_i log_m(s_i) = 0, which eq. 11 keeps only to first order.
Uncentred, the near-null direction omega can rank among the leading modes, and its variation is
the mean again.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from ..energy.deformation_energy import DeformationEnergy
from ..errors import ParameterError, SolverError
from ..executors.executor import Executor, LocalExecutor
from ..geodesics.elastic_average import ElasticAverageObjective, minimize_single_shape
from ..geodesics.geodesic import reflect, variational_reflection
from ..mesh.rigid import align_rigidly
from ..mesh.topology import lumped_masses
from ..solvers.newton import NewtonOptions
from .spider import Spider

#: the inner products of the arm nodes that can order the modes (`gram_matrix`)
MODE_METRICS = ("energy", "vertex")


def check_mode_metric(metric: str) -> str:
    if metric not in MODE_METRICS:
        raise ParameterError(f"modes_by must be one of {MODE_METRICS}, got {metric!r}")
    return metric


def gram_matrix(energy: DeformationEnergy, spider: Spider, metric: str = "energy") -> np.ndarray:
    """The Gram matrix G (n, n) of the arm nodes next to the mean in `metric` (module docstring):
    'energy', eq. 11 (`energy_gram_matrix`) centred by the spider's weights (`centred_gram`);
    'vertex', `vertex_gram_matrix`."""
    if check_mode_metric(metric) == "vertex":
        return vertex_gram_matrix(energy, spider)
    return centred_gram(energy_gram_matrix(energy, spider), spider.weights)


def centred_gram(G: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """C G C^T with C = I - 1 omega^T, omega = weights / sum(weights): the Gram matrix of the
    centred nodes a_i - sum_k omega_k a_k.

    At a Frechet mean sum_i omega_i log_m(s_i) = 0 in W's metric, so omega spans a null direction
    of the Gram matrix of the logs in that metric. Eq. 11 keeps that only to first order, so an
    eigenvector close to omega can rank among the leading modes, and its eq. 14 variation, an
    elastic average of every arm node with about equal weights, is the mean again (a mode spent on
    nothing). Centred, omega gets eigenvalue 0 (ranked
    last) and every other eigenvector w is orthogonal to it (sum_i w_i = 0 for equal weights).
    The vertex product is left as it is: the Frechet mean is not the L2 centroid of the nodes,
    and the offset between them is a direction the model can use (centring it made held-out
    poses reconstruct worse)."""
    w = np.asarray(weights, dtype=np.float64)
    C = np.eye(len(w)) - np.outer(np.ones(len(w)), w / w.sum())
    G = C @ np.asarray(G, dtype=np.float64) @ C.T
    return 0.5 * (G + G.T)


def energy_gram_matrix(energy: DeformationEnergy, spider: Spider) -> np.ndarray:
    """Eq. 11 (n, n) with sigma = 1/K, from W evaluations only, as the paper has it (uncentred)."""
    n, K = spider.arms.shape[0], spider.K
    near = spider.arms[:, -2]
    mean = np.broadcast_to(spider.mean, near.shape)
    to_mean = energy.energy_batch(mean, near)  # W[m, a_i]
    i, j = np.triu_indices(n, k=1)
    cross = np.zeros((n, n))
    if i.size:
        cross[i, j] = energy.energy_batch(near[i], near[j])
        cross[j, i] = energy.energy_batch(near[j], near[i])
    sym = 0.5 * (cross + cross.T)
    return (to_mean[:, None] + to_mean[None, :] - sym) * K**2 / (2.0 * n)


def vertex_gram_matrix(energy: DeformationEnergy, spider: Spider) -> np.ndarray:
    """G_ij = K^2 / n <a_i - m, a_j - m>_M (n, n): the arm nodes a_i next to the mean m, each
    rigidly aligned onto m, in the L2 product with the mean's lumped vertex masses M."""
    n, K = spider.arms.shape[0], spider.K
    m, faces = spider.mean, energy.topology.faces
    mass = np.repeat(lumped_masses(m, faces), 3)
    D = np.stack([(align_rigidly(a, m, faces) - m).ravel() for a in spider.arms[:, -2]])
    G = (D * mass) @ D.T * K**2 / n
    return 0.5 * (G + G.T)


def _unit_eigenvalue(energy: DeformationEnergy, spider: Spider, metric: str) -> float:
    """About the Gram eigenvalue of a unit stretch of the mean, in `metric` (scale-aware floor)."""
    m = spider.mean
    if metric == "vertex":
        mass = lumped_masses(m, energy.topology.faces)
        centred = m - (mass[:, None] * m).sum(0) / mass.sum()
        return float((mass[:, None] * centred**2).sum())
    return float(1e4 * energy.energy(m, 1.01 * m))


@dataclass
class Spectrum:
    """Eigenvalues (descending, clipped at 0) and orthonormal eigenvectors (columns) of G."""

    eigenvalues: np.ndarray
    eigenvectors: np.ndarray

    @property
    def compactness(self) -> np.ndarray:
        """Fraction of the total variance captured by the first J modes, J = 1..n."""
        total = self.eigenvalues.sum()
        return np.cumsum(self.eigenvalues) / total if total > 0 else np.zeros_like(self.eigenvalues)

    def modes_for(self, fraction: float) -> int:
        """The smallest J whose modes capture at least `fraction` of the variance."""
        if not 0 < fraction <= 1:
            raise ParameterError(f"variance fraction must lie in (0, 1], got {fraction}")
        return int(np.searchsorted(self.compactness, fraction - 1e-12) + 1)


def spectrum(G: np.ndarray) -> Spectrum:
    """Eigenpairs of G, descending; each eigenvector's largest entry made positive (a fixed sign)."""
    values, vectors = np.linalg.eigh(G)
    order = np.argsort(values)[::-1]
    values, vectors = values[order], vectors[:, order]
    signs = np.sign(vectors[np.argmax(np.abs(vectors), axis=0), np.arange(vectors.shape[1])])
    return Spectrum(np.clip(values, 0.0, None), vectors * np.where(signs == 0, 1.0, signs))


@dataclass(frozen=True)
class ApproximateReflections:
    """Where eq. 14 was approximated (`principal_variations`); all empty when nothing was."""

    #: arm nodes (0-based) reflected variationally, and arm nodes dropped from the modes
    variational: tuple[int, ...] = ()
    dropped: tuple[int, ...] = ()
    #: principal variations j (1-based) whose reflection p_-j is the variational one
    variations: tuple[int, ...] = ()
    #: the largest fraction of a mode's weight |w_j| that the dropped arm nodes carried
    dropped_weight: float = 0.0
    #: the solvers' messages
    reasons: tuple[str, ...] = ()

    def as_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}


@dataclass
class PrincipalVariations:
    """p_j (J, M, 3) and their reflections p_-j (J, M, 3) at the mean, for the first J modes."""

    variations: np.ndarray
    reflections: np.ndarray
    spectrum: Spectrum
    approximate: ApproximateReflections = field(default_factory=ApproximateReflections)


def _reflection(energy, mean, options, p):
    """(reflection of p at mean, None); where no 3-geodesic continues p through the mean,
    (its variational reflection, why the shooting failed), or (None, why both failed) (an
    executor task)."""
    try:
        return reflect(energy, mean, p), None
    except SolverError as exc:
        why = str(exc)
    try:
        return variational_reflection(energy, mean, p, options), why
    except SolverError as exc:
        return None, f"{why}; {exc}"


def _variation(energy, mean, near, reflected, options, w) -> np.ndarray:
    """p_j of eq. 14 for the eigenvector w (an executor task: module-level, picklable).

    near (n, M, 3) are the arm nodes next to the mean, reflected {i: a_i reflected at the mean}
    for the i with a negative weight somewhere."""
    anchors = [near[i] if w[i] >= 0 else reflected[i] for i in range(len(w))]
    # an arm node that cannot be reflected at all drops out (the rest renormalised)
    weights = np.array([abs(x) if a is not None else 0.0 for x, a in zip(w, anchors, strict=True)])
    weights = weights / weights.sum()
    terms = [(c, a) for c, a in zip(weights, anchors, strict=True) if a is not None]
    objective = ElasticAverageObjective(energy, undeformed=terms)
    return minimize_single_shape(energy, objective, mean, options)[0]


def principal_variations(
    energy: DeformationEnergy,
    spider: Spider,
    J: int,
    options: NewtonOptions = NewtonOptions(),
    executor: Executor | None = None,
    relative_floor: float = 1e-10,
    progress: Callable[[float], None] | None = None,
    gram: np.ndarray | None = None,
    modes_by: str = "energy",
) -> PrincipalVariations:
    """The first J principal variations (eq. 14) and their reflections; 1 <= J <= n - 1.

    `gram`: the symmetric (n, n) Gram matrix whose eigenvectors weigh eq. 14 (default
    `gram_matrix(energy, spider, modes_by)`); `modes_by` names its inner product ('energy', eq. 11,
    or 'vertex'), which sets the units of the eigenvalue floor below.
    `progress(fraction)` is called as the executor's tasks finish (an exception from it stops
    the work).

    Raises ParameterError when J is out of range or the data has no variation there: the J-th
    eigenvalue below `relative_floor` times the largest, or below 1e-12 times that of a unit
    stretch of the mean (n rigid copies of one shape).
    """
    n = spider.arms.shape[0]
    if int(J) != J or not 1 <= J <= max(n - 1, 1):
        raise ParameterError(f"J must be an integer in [1, {max(n - 1, 1)}], got {J}")
    J = int(J)
    check_mode_metric(modes_by)
    if gram is None:
        gram = gram_matrix(energy, spider, modes_by)
    gram = np.asarray(gram, dtype=np.float64)
    if gram.shape != (n, n) or not np.all(np.isfinite(gram)) or not np.allclose(gram, gram.T):
        raise ParameterError(f"gram must be a finite symmetric ({n}, {n}) matrix")
    spec = spectrum(gram)
    top = spec.eigenvalues[0]
    unit = _unit_eigenvalue(energy, spider, modes_by)
    floor = max(relative_floor * top, 1e-12 * unit)
    if not top > 0 or spec.eigenvalues[J - 1] <= floor:
        raise ParameterError(
            f"the data has fewer than {J} modes of variation: eigenvalues "
            f"{np.array2string(spec.eigenvalues[:J], precision=3)} (all shapes equal up to rigid "
            "motions?)"
        )
    executor = executor or LocalExecutor()

    # three maps (reflections of arm nodes, variations, their reflections): a third each
    def stage(k):
        return None if progress is None else lambda d, t: progress((k + d / max(t, 1)) / 3)

    mean, near = spider.mean, spider.arms[:, -2]
    needs_reflection = sorted(
        {i for j in range(J) for i in np.flatnonzero(spec.eigenvectors[:, j] < 0)}
    )
    task = partial(_reflection, energy, mean, options)
    arm_results = executor.map(task, [near[i] for i in needs_reflection], progress=stage(0))
    reflected = {i: x for i, (x, _) in zip(needs_reflection, arm_results, strict=True)}
    variations = np.stack(
        executor.map(
            partial(_variation, energy, mean, near, reflected, options),
            [spec.eigenvectors[:, j] for j in range(J)],
            progress=stage(1),
        )
    )
    results = executor.map(task, list(variations), progress=stage(2))
    failed = [j + 1 for j, (x, _) in enumerate(results) if x is None]
    if failed:
        why = next(why for x, why in results if x is None)
        raise SolverError(f"principal variation(s) {failed} cannot be reflected at the mean: {why}")
    reflections = np.stack([x for x, _ in results])
    arms = list(zip(needs_reflection, arm_results, strict=True))
    dropped = tuple(int(i) for i, (x, _) in arms if x is None)
    weights = np.abs(spec.eigenvectors[:, :J])
    negative = weights * (spec.eigenvectors[:, :J] < 0)
    approximate = ApproximateReflections(
        variational=tuple(int(i) for i, (x, why) in arms if why and x is not None),
        dropped=dropped,
        variations=tuple(j + 1 for j, (_, why) in enumerate(results) if why),
        dropped_weight=float((negative[list(dropped)].sum(axis=0) / weights.sum(axis=0)).max())
        if dropped
        else 0.0,
        reasons=tuple(why for _, why in arm_results + results if why),
    )
    return PrincipalVariations(variations, reflections, spec, approximate)
