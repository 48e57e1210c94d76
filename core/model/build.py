r"""Building a PGA shape model from n meshes of one connectivity (paper sections 4 and 8).

Stages, each timed in the model's build statistics:
  1. decimation   all n inputs decimated together to about `coarse_vertices` (`decimation.py`);
  2. mean         the discrete Fréchet mean with K-geodesic arms on the coarse mesh
                  (`frechet_mean.py`: cascadic in K, alternating rounds, coupled Newton);
  3. variations   Gram matrix (eq. 11, or the vertex one: `BuildOptions.modes_by`), spectrum,
                  J principal variations and reflections (`pga.py`);
  4. prolongation mean and variations back to the input resolution (`prolongation.py`), optionally
                  relaxed there: the mean as argmin sum_i w_i W[s_i, x], the variations as
                  argmin W[mean, x], with the kept (coarse) vertices held.
`progress(stage, fraction)` reports the overall fraction done in [0, 1]; an exception raised from
it aborts the build (that is how a service cancels a job).
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from ..energy.shell_energy import (
    DEFAULT_ETA,
    DEFAULT_LAM,
    DEFAULT_MU,
    ShellEnergy,
    reference_length,
)
from ..errors import ConvergenceError, ParameterError, SolverError
from ..executors.executor import Executor, LocalExecutor
from ..geodesics.geodesic import Geodesic
from ..geodesics.path_energy import path_energy
from ..mesh.topology import Topology, check_vertices
from ..multiresolution.decimation import Decimation, decimate_groupwise
from ..multiresolution.prolongation import Prolongation, relax_fine
from ..solvers.newton import NewtonOptions
from ..statistics.frechet_mean import frechet_mean
from ..statistics.pga import (
    Spectrum,
    check_mode_metric,
    gram_matrix,
    principal_variations,
    spectrum,
)
from .model import ShapeModel

#: Overall progress at the start of each stage (the mean dominates the cost).
_STAGE_START = {"decimation": 0.0, "mean": 0.05, "variations": 0.8, "prolongation": 0.92}


@dataclass(frozen=True)
class BuildOptions:
    """Parameters of a model build.

    K: arm length of the Fréchet-mean spider (sigma = 1/K in eq. 11).
    J: number of principal variations, 1 <= J <= n - 1; or None with `variance` set: the smallest J
       capturing that fraction of the variance; both None: min(10, n - 1).
    coarse_vertices: target vertex count of the groupwise decimation; None or >= M: no decimation.
    max_dihedral_degrees: the decimation's crease guard (`decimate_groupwise`); None: off.
    mu, lam, eta: the shell energy's parameters.
    length_scale: the energy's unit of length (`ShellEnergy`); None (the default):
       `reference_length` of the input shapes (sqrt of their mean area), so that the model does
       not depend on the meshes' units; 1: the meshes' own units (GOAST's convention).
    fine_relaxation: relax the prolonged mean and variations at the input resolution.
    modes_by: the inner product of the arm nodes whose Gram matrix orders the modes
       (`pga.MODE_METRICS`): 'energy', eq. 11 (the paper's), or 'vertex', the lumped-mass L2
       product (linear PCA's), which ranks large vertex motions earlier.
    """

    K: int = 4
    J: int | None = None
    variance: float | None = None
    coarse_vertices: int | None = 1000
    max_dihedral_degrees: float | None = None
    mu: float = DEFAULT_MU
    lam: float = DEFAULT_LAM
    eta: float = DEFAULT_ETA
    length_scale: float | None = None
    # A cap, not a target: an elastic average of many distant poses needs many trust-region
    # steps from the medoid.
    newton: NewtonOptions = field(default_factory=lambda: NewtonOptions(max_iter=200))
    alternating_rounds: int = 3
    coupled: bool = True
    fine_relaxation: bool = False
    modes_by: str = "energy"
    name: str = "model"

    def __post_init__(self):
        check_mode_metric(self.modes_by)
        if int(self.K) != self.K or self.K < 1:
            raise ParameterError(f"K must be a positive integer, got {self.K}")
        if self.J is not None and (int(self.J) != self.J or self.J < 1):
            raise ParameterError(f"J must be a positive integer, got {self.J}")
        if self.J is not None and self.variance is not None:
            raise ParameterError("give J or a variance fraction, not both")
        if self.variance is not None and not 0 < self.variance <= 1:
            raise ParameterError(f"variance fraction must lie in (0, 1], got {self.variance}")
        if self.length_scale is not None and not (
            np.isfinite(self.length_scale) and self.length_scale > 0
        ):
            raise ParameterError(
                f"length_scale must be a finite number > 0 (or None), got {self.length_scale}"
            )
        if self.coarse_vertices is not None and (
            int(self.coarse_vertices) != self.coarse_vertices or self.coarse_vertices < 4
        ):
            raise ParameterError(
                f"coarse_vertices must be an integer >= 4 (or None), got {self.coarse_vertices}"
            )
        if int(self.alternating_rounds) != self.alternating_rounds or self.alternating_rounds < 1:
            raise ParameterError(
                f"alternating_rounds must be a positive integer, got {self.alternating_rounds}"
            )


def _mean_rounds(K: int, rounds: int, schur: bool) -> int:
    """About how many callbacks the Fréchet mean makes for the cascade 1, 2, 4, ..., K."""
    levels, k = 0, 2
    while k < K:
        levels, k = levels + 1, 2 * k
    levels += K > 1
    # one alternating round a level, then ~4 Newton steps; or up to `rounds` rounds a level
    return 1 + levels + 4 * (K > 1) if schur else 1 + levels * rounds


def _choose_J(options: BuildOptions, eigenvalues: np.ndarray, n: int) -> int:
    if options.J is not None:
        if options.J > max(n - 1, 1):
            raise ParameterError(f"J must be an integer in [1, {max(n - 1, 1)}], got {options.J}")
        return int(options.J)
    if options.variance is not None:
        if not eigenvalues.sum() > 0:
            raise ParameterError(
                "the data has no variation (all shapes equal up to rigid motions?)"
            )
        J = Spectrum(eigenvalues, np.eye(eigenvalues.size)).modes_for(options.variance)
        return min(J, max(n - 1, 1))
    return min(10, max(n - 1, 1))


def _peak_memory_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


@dataclass
class MultiresolutionMean:
    """The Fréchet mean of a set solved on its groupwise-decimated version, and what it took."""

    decimation: Decimation
    energy: ShellEnergy  # on the coarse mesh
    spider: object  # frechet_mean.Spider, on the coarse mesh
    prolongation: Prolongation
    mean: np.ndarray  # (M, 3), prolonged
    seconds: dict

    @property
    def energy_value(self) -> float:
        """The spider functional with unit weights: sum_i E[arm_i] (K = 1: sum_i W[s_i, mean])."""
        return float(sum(path_energy(self.energy, a) for a in self.spider.arms))


def _check_shapes(shapes, faces) -> tuple[np.ndarray, Topology]:
    shapes = np.asarray(shapes)
    if shapes.ndim != 3 or shapes.shape[0] < 2:
        raise ParameterError(f"need at least 2 shapes (n, M, 3), got shape {shapes.shape}")
    topology = Topology.from_faces(np.asarray(faces), shapes.shape[1])
    shapes = np.stack(
        [check_vertices(s, topology, name=f"shape {i}") for i, s in enumerate(shapes)]
    )
    return shapes, topology


def _reporter(progress):
    def report(stage: str, within: float = 0.0):
        if progress is None:
            return
        stages = list(_STAGE_START)
        lo = _STAGE_START[stage]
        i = stages.index(stage)
        hi = _STAGE_START[stages[i + 1]] if i + 1 < len(stages) else 1.0
        progress(stage, lo + (hi - lo) * min(max(within, 0.0), 1.0))

    return report


class _ReportingExecutor:
    """`executor` whose every finished task calls `on_task(done, total)`: the build's progress
    moves (and a cancel raised from it takes effect) within a round, not only between rounds: a
    round of many long arms takes minutes."""

    def __init__(self, executor: Executor):
        self.executor = executor
        self.on_task: Callable[[int, int], None] | None = None

    def map(self, fn, items, progress=None):
        def each(done, total):
            if self.on_task is not None:
                self.on_task(done, total)
            if progress is not None:
                progress(done, total)

        return self.executor.map(fn, items, progress=each)


def _reporting(executor: Executor | None) -> _ReportingExecutor:
    executor = executor or LocalExecutor()
    return executor if isinstance(executor, _ReportingExecutor) else _ReportingExecutor(executor)


def multiresolution_mean(
    shapes,
    faces,
    options: BuildOptions = BuildOptions(),
    executor: Executor | None = None,
    progress: Callable[[str, float], None] | None = None,
) -> MultiresolutionMean:
    """Stages 1-2 (and the prolongation of the mean): decimate all shapes together, solve the
    Fréchet mean on the coarse mesh, prolong it to the input resolution."""
    shapes, topology = _check_shapes(shapes, faces)
    return _multiresolution_mean(shapes, topology, options, executor, progress)


def _multiresolution_mean(shapes, topology, options, executor, progress) -> MultiresolutionMean:
    """`multiresolution_mean` on shapes already checked against `topology`."""
    M = shapes.shape[1]
    report = _reporter(progress)
    seconds: dict[str, float] = {}

    t0 = time.perf_counter()
    report("decimation")
    target = options.coarse_vertices
    decimation = decimate_groupwise(
        shapes,
        topology.faces,
        target_vertices=M if target is None or target >= M else int(target),
        progress=lambda done, total: report("decimation", done / max(total, 1)),
        max_dihedral_degrees=options.max_dihedral_degrees,
    )
    coarse = decimation.restrict(shapes)
    coarse_topology = decimation.topology()
    energy = ShellEnergy(coarse_topology, **_energy_params(options, shapes, topology))
    seconds["decimation"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    report("mean")
    total_rounds = _mean_rounds(options.K, options.alternating_rounds, options.coupled)
    done, reported = [0], [0.0]

    def report_mean(rounds):
        # `rounds` (callbacks done) against the estimate; past it (a Newton fallback) the bar
        # keeps creeping towards the stage's end instead of sitting on it
        r = rounds / total_rounds
        fraction = 0.9 * r if r <= 1.0 else 1.0 - 0.1 / r
        reported[0] = max(reported[0], fraction)  # never backwards
        report("mean", reported[0])

    last_step = ["the elastic average from the medoid (K = 1)"]

    def on_round(stage, spider):
        done[0] += 1
        last_step[0] = f"the step after '{stage}'"
        report_mean(done[0])

    executor = _reporting(executor)
    # within a round: the fraction of its tasks done (up to the next round's start)
    executor.on_task = lambda d, t: report_mean(done[0] + 0.99 * d / max(t, 1))

    with stage_failure("mean", lambda: f"{last_step[0]} of the K = {options.K} Fréchet mean"):
        spider = frechet_mean(
            energy,
            coarse,
            K=options.K,
            options=options.newton,
            alternating_rounds=options.alternating_rounds,
            coupled=options.coupled,
            executor=executor,
            callback=on_round,
        )
    seconds["mean"] = time.perf_counter() - t0
    prolongation = Prolongation.fit(decimation, shapes)
    return MultiresolutionMean(
        decimation, energy, spider, prolongation, prolongation(spider.mean), seconds
    )


def build_model(
    shapes,
    faces,
    options: BuildOptions = BuildOptions(),
    executor: Executor | None = None,
    progress: Callable[[str, float], None] | None = None,
) -> ShapeModel:
    """A `ShapeModel` from n >= 2 shapes (n, M, 3) on the connectivity `faces` (see module doc)."""
    t_start = time.perf_counter()
    shapes, topology = _check_shapes(shapes, faces)
    n = shapes.shape[0]
    executor = _reporting(executor)
    report = _reporter(progress)
    base = _multiresolution_mean(shapes, topology, options, executor, progress)
    decimation, energy, spider, prolong = (
        base.decimation,
        base.energy,
        base.spider,
        base.prolongation,
    )
    seconds = dict(base.seconds)

    # 3. Gram matrix, spectrum, principal variations
    t0 = time.perf_counter()
    report("variations")
    G = gram_matrix(energy, spider, options.modes_by)
    spec = spectrum(G)
    J = _choose_J(options, spec.eigenvalues, n)
    executor.on_task = None
    with stage_failure("variations", lambda: f"the {J} principal variations and reflections"):
        pv = principal_variations(
            energy,
            spider,
            J,
            options=options.newton,
            executor=executor,
            progress=lambda f: report("variations", 0.99 * f),
            gram=G,
            modes_by=options.modes_by,
        )
    seconds["variations"] = time.perf_counter() - t0

    # 4. prolongation
    t0 = time.perf_counter()
    report("prolongation")
    executor.on_task = lambda d, t: report("prolongation", 0.99 * d / max(t, 1))
    mean = base.mean
    variations, reflections = prolong(pv.variations), prolong(pv.reflections)
    if options.fine_relaxation and decimation.removed.size:
        with stage_failure("prolongation", lambda: "the fine-level relaxation"):
            mean, variations, reflections = _relax_fine(
                shapes,
                topology,
                options,
                decimation,
                spider.weights,
                mean,
                variations,
                reflections,
                executor,
            )
    seconds["prolongation"] = time.perf_counter() - t0
    seconds["total"] = time.perf_counter() - t_start
    report("prolongation", 1.0)

    target = options.coarse_vertices
    stats = {
        "seconds": seconds,
        "functional": spider.functional,
        "energy": base.energy_value,
        "arm_residual": float(spider.arm_residuals.max()),
        "mean_residual": spider.mean_residual,
        "rounds": spider.rounds,
        "history": [[int(k), float(v), float(r)] for k, v, r in spider.history],
        "tolerance": options.newton.tol,
        "compactness": [float(c) for c in spec.compactness[:J]],
        "approximate_reflections": pv.approximate.as_dict(),
        "decimation": {
            "target": None if target is None else int(target),
            "reached": bool(decimation.reached),
            "collapses": int(decimation.collapses),
            "small_faces": int(decimation.small_faces),
            "max_cost": float(decimation.max_cost),
        },
        "fine_relaxation": bool(options.fine_relaxation),
        "modes_by": options.modes_by,
        "peak_memory_mb": _peak_memory_mb(),
    }
    return ShapeModel(
        faces=topology.faces,
        coarse_faces=np.asarray(decimation.faces, dtype=np.int64),
        kept=np.asarray(decimation.kept, dtype=np.int64),
        energy_params=energy.params,
        K=int(options.K),
        inputs=shapes,
        weights=np.asarray(spider.weights, dtype=np.float64),
        arms=spider.arms,
        mean=mean,
        gram=G,
        eigenvalues=spec.eigenvalues,
        eigenvectors=spec.eigenvectors,
        variations_coarse=pv.variations,
        reflections_coarse=pv.reflections,
        variations=variations,
        reflections=reflections,
        prolongation=prolong.to_arrays(),
        name=options.name,
        stats=stats,
    )


def _relax_fine(shapes, topology, options, decimation, weights, mean, variations, reflections, ex):
    """Fine-level relaxation, kept vertices held: the mean as the elastic average of the inputs,
    every variation against the relaxed mean."""
    fine = ShellEnergy(topology, **_energy_params(options, shapes, topology))
    mean = relax_fine(
        fine, list(zip(weights, shapes, strict=True)), mean, decimation.kept, options.newton
    )
    relaxed = ex.map(
        partial(relax_fine, fine, mean, kept=decimation.kept, options=options.newton),
        list(variations) + list(reflections),
    )
    J = variations.shape[0]
    return mean, np.stack(relaxed[:J]), np.stack(relaxed[J:])


@contextmanager
def stage_failure(stage: str, what: Callable[[], str]):
    """Re-raise a solver failure inside a build stage with the stage and what it was solving
    (the same error class, the Newton report kept): 'build stage mean, <what>: <why>'."""
    try:
        yield
    except ConvergenceError as exc:
        raise ConvergenceError(f"build stage {stage}, {what()}: {exc}", exc.report) from exc
    except SolverError as exc:
        raise type(exc)(f"build stage {stage}, {what()}: {exc}") from exc


def _energy_params(options: BuildOptions, shapes, topology) -> dict:
    """The shell energy's parameters of a build: the options', the unit of length from the
    input shapes (n, M, 3) where the options leave it open."""
    unit = options.length_scale
    if unit is None:
        unit = reference_length(shapes, topology.faces)
    return {"mu": options.mu, "lam": options.lam, "eta": options.eta, "length_scale": unit}


def model_decimation(model: ShapeModel) -> Decimation:
    """The model's decimation map (kept ids and coarse faces) as a `Decimation`."""
    return Decimation(
        kept=model.kept,
        faces=model.coarse_faces,
        fine_vertices=model.vertices,
        fine_faces=model.faces,
    )


def model_prolongation(model: ShapeModel) -> Prolongation:
    """The model's coarse -> fine operator."""
    return Prolongation.from_arrays(model.prolongation, model_decimation(model))


def coarse_energy(model: ShapeModel) -> ShellEnergy:
    """The shell energy on the model's coarse mesh, with the model's parameters."""
    return ShellEnergy(
        Topology.from_faces(model.coarse_faces, model.coarse_vertices), **model.energy_params
    )


def principal_geodesic_point(
    model: ShapeModel, j: int, t: float, options: NewtonOptions | None = None
) -> np.ndarray:
    """The shape at parameter t on the j-th principal geodesic (p_-j, mean, p_j), t in [-1, 1] or
    beyond: nodes at t = -1, 0, 1, eq. 24 between them, shooting outside. Solved on the coarse
    mesh and prolonged; the stored (possibly fine-relaxed) shapes at the nodes themselves."""
    if not 1 <= j <= model.J:
        raise ParameterError(f"variation index must lie in [1, {model.J}], got {j}")
    if not np.isfinite(t):
        raise ParameterError(f"t must be a finite number, got {t}")
    for node, fine in (
        (-1.0, model.reflections[j - 1]),
        (0.0, model.mean),
        (1.0, model.variations[j - 1]),
    ):
        if abs(t - node) < 1e-12:
            return fine
    nodes = np.stack(
        [model.reflections_coarse[j - 1], model.mean_coarse, model.variations_coarse[j - 1]]
    )
    path = Geodesic(coarse_energy(model), nodes)
    coarse = path.at((t + 1.0) / 2.0, options or NewtonOptions())
    return model_prolongation(model)(coarse)
