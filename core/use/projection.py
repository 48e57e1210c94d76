r"""Nonlinear projection onto a model's submanifold, and reconstruction from (alpha, rho).

P[s] (paper section 5) in three steps, all on the model's coarse mesh:
  scaling        s_loc = I(mean, s, rho)                                         (eq. 17)
  local proj.    q = argmin_{q in C^J} W[s_loc, q],  q = q[alpha]                 (eqs. 18, 19)
  rescaling      P[s] = I(mean, q, 1 / rho)                                       (eq. 20)
and (alpha, rho), 2J + 1 numbers, name the result: `reconstruct(alpha, rho)` = P[s].

Where this departs from the paper, and why:
- The scale. Eq. 17 takes rho = kappa min_j dist(mean, p_j) / dist(mean, s); on the cactus the
  weakest variations lie so close to the mean that 1/rho reached 73-239 and the rescaling folded
  triangles. Here rho starts at min(1, kappa max_j dist(mean, p_j) / dist(mean, s)), kappa = 1 by
  default (C^J lies within max_j dist(mean, p_j) of the mean, so a farther s_loc cannot project to
  an interior point), and is reduced while the local projection ends on the boundary of C^J
  (alpha_0 = 0), each time by the factor that brings the Gauss-Newton model's unconstrained
  minimiser to |beta|_1 = 0.8: about the largest scale at which s_loc projects to an interior
  point, so that the rescaling is as short as it can be. dist is estimated by sqrt(W).
- The local projection is solved to a stopping rule by Gauss-Newton on the canonical coordinates
  beta (`polyhedron.py`): gradient from the adjoint equations 27-28, curvature
  T^T W_,22[s_loc, q] T with T = dq/dbeta, Levenberg damping and an Armijo line search, projected
  onto |beta|_1 <= 1; converged when the predicted decrease falls below tol * W, or when three
  accepted steps in a row move W by less than 1e-5 of it (the precision of the inner solves).
- The rescaling shoots from the mean in equal steps no longer than the model's own scale
  max_k dist(mean, p_k) (the first node an eq. 24 point between mean and q), each checked for
  folded triangles, halving the steps on failure.
- The result is never worse than the mean: if W[s, P[s]] > W[s, mean] the projection returns the
  mean (alpha = 0, rho = 1) and says so in its statistics.
- An option, not the paper's: metric 'vertex' has the local projection minimise the mass-weighted
  squared vertex distance to s_loc after rigid alignment (`closeness.py`), and the mean check
  compare vertex distances. The scale is searched with W first, then reduced for the vertex
  metric down to VERTEX_SCALE_FLOOR times it. Where that scale cannot be rescaled, the smallest
  scale from the energy's down that can (`_vertex_walk`), else the energy's projection. The
  model, the scaling and the rescaling are unchanged. Cactus leave-one-out (BENCHMARKS.md):
  vertex errors at or below PCA's where the energy's are above, but shapes with more elastic
  energy; best with a model whose modes are ordered by the vertex product too
  (`BuildOptions(modes_by="vertex")`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConvergenceError, ParameterError, SolverError
from ..geodesics.elastic_average import weighted_midpoint
from ..geodesics.shooting import shoot_forward, shoot_fraction
from ..mesh.rigid import align_rigidly, rigid_alignment
from ..mesh.topology import lumped_masses
from ..model.model_space import ModelSpace, as_model_space
from ..model.polyhedron import (
    Polyhedron,
    alpha_from_coordinates,
    check_alpha,
    coordinates_from_alpha,
)
from ..solvers.newton import NewtonOptions
from .closeness import METRICS, VertexCloseness, closeness


@dataclass(frozen=True)
class ProjectionOptions:
    """kappa: scale factor of eq. 17 (see the module docstring); max_iter, tol: Gauss-Newton on
    beta, stopped when the predicted decrease falls below tol * W[s_loc, q]; max_step: longest
    rescaling step in units of the model's scale max_k dist(mean, p_k); scale_reductions: most
    reductions of rho; metric: what the local projection minimises and the mean check compares,
    'energy' (W, the paper's) or 'vertex' (the mass-weighted squared vertex distance after rigid
    alignment, `closeness.py`); newton: the inner solves (polyhedron points, scaling)."""

    kappa: float = 1.0
    max_iter: int = 50
    tol: float = 1e-8
    max_step: float = 1.0
    scale_reductions: int = 8
    metric: str = "energy"
    newton: NewtonOptions = NewtonOptions(tol=1e-9, max_iter=100)

    def __post_init__(self):
        if self.metric not in METRICS:
            raise ParameterError(f"metric must be one of {METRICS}, got {self.metric!r}")
        for name in ("kappa", "tol", "max_step"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ParameterError(f"{name} must be a positive number, got {value}")
        if self.kappa > 1:
            raise ParameterError(f"kappa must lie in (0, 1], got {self.kappa}")
        if int(self.max_iter) != self.max_iter or self.max_iter < 1:
            raise ParameterError(f"max_iter must be a positive integer, got {self.max_iter}")
        if int(self.scale_reductions) != self.scale_reductions or self.scale_reductions < 0:
            raise ParameterError(
                f"scale_reductions must be a non-negative integer, got {self.scale_reductions}"
            )


@dataclass
class LocalProjection:
    """argmin over C^J of W[s_loc, q] (or of the vertex closeness, `ProjectionOptions.metric`;
    `energy` is the value minimised): coordinates beta, weights alpha, the point q, and whether
    the minimiser lies on the boundary |beta|_1 = 1 of the polyhedron; unconstrained_l1 is
    |beta|_1 of the last Gauss-Newton model's unconstrained minimiser (how far outside C^J the
    best point would lie: `project` shrinks rho by it)."""

    beta: np.ndarray
    q: np.ndarray
    energy: float
    on_boundary: bool
    iterations: int
    converged: bool
    unconstrained_l1: float = float("nan")

    @property
    def alpha(self) -> np.ndarray:
        return alpha_from_coordinates(self.beta)


def project_l1_ball(v: np.ndarray, radius: float = 1.0) -> np.ndarray:
    """Euclidean projection of v onto {|x|_1 <= radius} (sort-based, Duchi et al. 2008)."""
    if np.abs(v).sum() <= radius:
        return v.copy()
    u = np.sort(np.abs(v))[::-1]
    cs = np.cumsum(u)
    k = np.arange(1, u.size + 1)
    r = np.nonzero(u * k > cs - radius)[0][-1]
    theta = (cs[r] - radius) / (r + 1.0)
    return np.sign(v) * np.maximum(np.abs(v) - theta, 0.0)


#: the local projection counts as converged after STALL_ITERATIONS consecutive accepted steps
#: that decrease f by less than STALL_DECREASE f
STALL_ITERATIONS, STALL_DECREASE = 3, 1e-5


def local_projection(
    poly: Polyhedron,
    s_loc: np.ndarray,
    beta0: np.ndarray | None = None,
    q0: np.ndarray | None = None,
    options: ProjectionOptions = ProjectionOptions(),
    stop_at_boundary: bool = False,
) -> LocalProjection:
    """argmin_{|beta|_1 <= 1} W[s_loc, q[alpha(beta)]] (eq. 18; with options.metric 'vertex' the
    vertex closeness of `closeness.py` instead) by projected Gauss-Newton.

    stop_at_boundary: return as soon as an iterate is on |beta|_1 = 1 with the unconstrained
    minimiser beyond it (the caller will shrink the scale and solve again anyway)."""
    J = poly.J
    measure = closeness(options.metric, poly.energy, s_loc, poly.mean)
    beta = np.zeros(J) if beta0 is None else project_l1_ball(np.asarray(beta0, dtype=np.float64))
    q, _ = poly.point(alpha_from_coordinates(beta), q0, options.newton)
    f = f0 = measure.value(q)
    damping, converged, it, unconstrained = 1e-6, False, 0, float("nan")
    stalled = 0  # consecutive short steps that barely decrease f (see STALL_* below)
    # A trial point far from q either converges in a few Newton steps from q or is backtracked.
    trial_newton = dataclasses.replace(options.newton, max_iter=min(options.newton.max_iter, 25))
    for it in range(1, options.max_iter + 1):  # noqa: B007 (it is reported)
        T = poly.tangents(beta, q).reshape(J, -1)
        g_s, H_s = measure.derivatives(q)
        grad = T @ g_s
        B = T @ (H_s @ T.T)
        # W_,22[s_loc, q] is indefinite away from s_loc: keep the model convex (eigenvalues
        # clipped), so that every step descends and a small predicted decrease means converged.
        lam, V = np.linalg.eigh(0.5 * (B + B.T))
        lam = np.maximum(lam, 1e-6 * max(float(lam.max()), 1e-300))
        B = (V * lam) @ V.T
        scale = max(float(np.max(np.diag(B))), 1e-300)
        try:
            unconstrained = float(np.abs(beta + np.linalg.solve(B, -grad)).sum())
        except np.linalg.LinAlgError:
            unconstrained = float("inf")
        accepted = False
        while damping < 1e8:
            try:
                d = np.linalg.solve(B + damping * scale * np.eye(J), -grad)
            except np.linalg.LinAlgError:
                damping *= 10.0
                continue
            target = project_l1_ball(beta + d)
            clipped = not np.allclose(target, beta + d, rtol=0.0, atol=1e-14)
            d = target - beta
            predicted = -(grad @ d + 0.5 * d @ B @ d)
            if predicted <= options.tol * max(f, 1e-300):
                if clipped:  # the projected step overshot along the boundary: shorten it
                    damping *= 10.0
                    continue
                converged = True
                break
            step = 1.0
            while step > 1e-4:
                trial = beta + step * d
                try:
                    q_new, _ = poly.point(alpha_from_coordinates(trial), q, trial_newton)
                    f_new = measure.value(q_new)
                except (ConvergenceError, SolverError):
                    f_new = np.inf
                if np.isfinite(f_new) and f_new <= f - 1e-4 * step * predicted:
                    accepted = True
                    break
                step *= 0.5
            if accepted:
                break
            damping *= 10.0
        if converged or not accepted:
            # no step decreases f any more: converged when what is left is round-off of f0
            converged = converged or f <= 1e-12 * f0 or predicted <= 1e-10 * f0
            break
        # Near the minimiser the predicted decrease can stay above tol * f while f moves only in
        # its 6th digit: at the precision of the inner solves (an inexact gradient: steps cut to
        # 1e-3) or zigzagging at half steps (the Gauss-Newton curvature too low). Cactus,
        # vertex-ordered modes: 50 such iterations, then an error.
        stalled = stalled + 1 if f - f_new < STALL_DECREASE * f else 0
        beta, q, f = trial, q_new, f_new
        if stalled >= STALL_ITERATIONS:
            converged = True
            break
        damping = max(damping / 10.0, 1e-9)
        if stop_at_boundary and np.abs(beta).sum() >= 1.0 - 1e-9 and unconstrained > 1.0:
            break
    on_boundary = bool(np.abs(beta).sum() >= 1.0 - 1e-9)
    if not converged and not on_boundary:
        raise ConvergenceError(
            f"local projection did not converge in {it} Gauss-Newton iterations "
            f"({options.metric} closeness {f:.6e})"
        )
    return LocalProjection(beta, q, float(f), on_boundary, it, converged, unconstrained)


def _search_scale(
    space, s_coarse, rho, beta0, q0, s_loc_start, options, cold, stats, floor=0.0, tried=None
):
    """(rho, s_loc, local projection) from the scale rho down: reduced while the local projection
    (in `options.metric`) ends on the boundary of C^J, at most options.scale_reductions times and
    never below `floor`. Timings and counts go into `stats`; `tried`, a list, gets every
    (rho, s_loc, local projection) solved, in order."""
    energy, poly = space.coarse_energy, space.coarse_polyhedron
    t0 = time.perf_counter()
    for reduction in range(options.scale_reductions + 1):
        s_loc = (
            s_coarse
            if rho == 1.0
            else weighted_midpoint(energy, poly.mean, s_coarse, rho, options.newton, s_loc_start)
        )
        s_loc_start = None  # a warm start serves the first scale only
        stats["seconds_scaling"] = stats.get("seconds_scaling", 0.0) + time.perf_counter() - t0
        t0 = time.perf_counter()
        last_try = reduction == options.scale_reductions or rho <= floor * (1.0 + 1e-9)
        local = local_projection(poly, s_loc, beta0, q0, options, not last_try)
        stats["seconds_local"] = stats.get("seconds_local", 0.0) + time.perf_counter() - t0
        stats["iterations"] += local.iterations
        if tried is not None:
            tried.append((rho, s_loc, local))
        t0 = time.perf_counter()
        if not local.on_boundary or last_try:
            break
        stats["scale_reductions"] += 1
        # beta grows about linearly with rho: aim at |beta|_1 = 0.8 (at least halve when
        # the estimate is unusable, at most shrink by 0.9 so the loop makes progress). A
        # cold start's first estimate comes from one iterate far from the result and falls
        # short (measured on the cactus: the next projection's ends at 1.0-1.6): aim at 0.6
        # there, which saves a third local projection on most poses.
        b = local.unconstrained_l1
        aim = 0.6 if cold and stats["scale_reductions"] == 1 else 0.8
        factor = float(np.clip(aim / b, 0.05, 0.9)) if np.isfinite(b) and b > 0 else 0.5
        factor = max(factor, floor / rho)
        rho *= factor
        beta0, q0 = factor * local.beta, local.q
    return rho, s_loc, local


#: the vertex metric's scale search stops at this fraction of the energy's scale
VERTEX_SCALE_FLOOR = 0.05


def _vertex_search(space, s_coarse, rho, s_loc, local, options, stats, tried=None):
    """The vertex metric's (rho, s_loc, local projection), searched from the energy's result: its
    scale first, reduced while the vertex-closest point lies beyond C^J, down to
    VERTEX_SCALE_FLOOR times it. Searched on its own, the vertex metric shrank rho without
    bound along variations that barely move the vertices (cactus: 1/rho = 1000, and the
    rescaling failed). Where it does not converge: the energy's result, said in `stats`."""
    try:
        return _search_scale(
            space,
            s_coarse,
            rho,
            local.beta,
            local.q,
            s_loc,
            options,
            False,
            stats,
            floor=VERTEX_SCALE_FLOOR * rho,
            tried=tried,
        )
    except ConvergenceError as exc:
        stats["message"] = f"vertex metric: {exc}; kept the energy's local projection"
        return rho, s_loc, local


#: the scale factor between the steps of `_vertex_walk`
VERTEX_WALK_FACTOR = 0.7
#: refinements of the rescaling's steps tried in turn (`rescale_path`): the default, and the
#: walk's, which gives up sooner (a scale that fails at twice the steps is left for a smaller one)
RESCALE_REFINEMENTS = (1, 2, 4)
VERTEX_WALK_REFINEMENTS = (1, 2)


def _vertex_walk(space, s_coarse, energy_choice, rho_failed, options, stats, first=None):
    """Where the vertex metric's scale rho_failed cannot be rescaled: the vertex-closest points
    at the scales rho_E, 0.7 rho_E, 0.7^2 rho_E, ... above rho_failed (rho_E the energy's scale,
    whose projection rescales), each rescaled, until one does not rescale or lies inside C^J
    (the search's optimum). (rho, s_loc, local projection, P, path) of the last that rescaled,
    or None. `first`: the vertex search's local projection at rho_E (stopped where it met the
    boundary), where the walk's first one starts. On the cactus's distant pose 3 (J = 7) the
    vertex search's 1/rho = 48 folds; the walk stops at 1/rho = 30, 1.55 % of the diagonal from
    the pose against the energy's 2.65 %."""
    energy, poly = space.coarse_energy, space.coarse_polyhedron
    rho, s_loc, local = energy_choice
    beta, q = (local.beta, local.q) if first is None else (first.beta, first.q)
    found = None
    t0 = time.perf_counter()
    stats["vertex_walk_scales"] = 0
    while rho > rho_failed * (1.0 + 1e-9):
        if rho != energy_choice[0]:
            s_loc = weighted_midpoint(energy, poly.mean, s_coarse, rho, options.newton)
        try:
            local = local_projection(poly, s_loc, beta, q, options)
        except ConvergenceError:
            break
        stats["vertex_walk_scales"] += 1
        P, path, _ = _try_rescale(space, local.q, rho, options, refinements=VERTEX_WALK_REFINEMENTS)
        if P is None:
            break
        found = (rho, s_loc, local, P, path)
        if not local.on_boundary:
            break
        beta, q = VERTEX_WALK_FACTOR * local.beta, local.q
        rho *= VERTEX_WALK_FACTOR
    stats["seconds_vertex_walk"] = time.perf_counter() - t0
    return found


def _try_rescale(space, q, rho, options, warm_path=None, refinements=RESCALE_REFINEMENTS):
    """(P, its path, None), or (None, None, the SolverError) where the rescaling fails."""
    energy, mean = space.coarse_energy, space.coarse_polyhedron.mean
    try:
        path = rescale_path(
            energy,
            mean,
            q,
            1.0 / rho,
            space.rescale_step(options),
            options,
            warm_path,
            refinements,
        )
    except SolverError as exc:
        return None, None, exc
    return path[-1], path, None


def rescale_path(
    energy,
    mean: np.ndarray,
    q: np.ndarray,
    t: float,
    step_length: float,
    options: ProjectionOptions = ProjectionOptions(),
    warm: list[np.ndarray] | None = None,
    refinements: tuple[int, ...] = RESCALE_REFINEMENTS,
) -> list[np.ndarray]:
    """The nodes [mean, y_1, ..., y_N] of I(mean, q, t), t >= 1, by geodesic shooting from the
    mean in N equal steps of length at most `step_length` (in sqrt(W) units),
    N = ceil(t dist(mean, q) / step_length): y_1 = I(mean, q, h), h = t / N (an eq. 24 point if
    h < 1, a fractional shooting step from q if h > 1), then N - 1 shooting steps from
    (mean, y_1). If one folds a triangle or fails to converge, N is multiplied by the next of
    `refinements` (the steps halved, then quartered, by default). y_N is rigidly placed onto the
    mean (the model frame). `warm`: the nodes for a nearby q and the same t; with the same N each
    node's Newton solve starts from its counterpart (a stream of projections moves little between
    calls), and a failure retries cold."""
    if t < 1.0:
        raise ParameterError(f"rescaling factor 1/rho must be >= 1, got {t}")
    faces = energy.topology.faces
    q = align_rigidly(q, mean, faces)  # the model frame: every result placed onto the mean
    if t - 1.0 < 1e-12:
        return [mean, q]
    length = t * math.sqrt(max(energy.energy(mean, q), 0.0))
    failure = None
    steps = max(1, math.ceil(length / step_length - 1e-6))
    tries = [(1, warm)] if warm is not None and len(warm) == steps + 1 else []
    for refine, start in tries + [(r, None) for r in refinements]:
        steps = max(1, math.ceil(length / step_length * refine - 1e-6))
        h = t / steps
        guess = [None] * (steps + 1) if start is None else start
        try:
            if abs(h - 1.0) < 1e-12:
                first = q
            elif h < 1.0:
                first = weighted_midpoint(energy, mean, q, h, options.newton, guess[1])
            else:
                first = shoot_fraction(energy, mean, q, h - 1.0, x0=guess[1])[0]
            nodes = [mean, first]
            for k in range(2, steps + 1):
                nodes.append(shoot_forward(energy, nodes[-2], nodes[-1], x0=guess[k])[0])
            nodes[-1] = align_rigidly(nodes[-1], mean, faces)
            return nodes
        except SolverError as exc:
            failure = exc
    raise SolverError(f"rescaling by 1/rho = {t:.4g} failed even in small steps: {failure}")


def rescale(
    energy,
    mean: np.ndarray,
    q: np.ndarray,
    t: float,
    step_length: float,
    options: ProjectionOptions = ProjectionOptions(),
) -> np.ndarray:
    """I(mean, q, t), t >= 1: the last node of `rescale_path`, in the model frame."""
    return rescale_path(energy, mean, q, t, step_length, options)[-1]


def rigid_transform(source: np.ndarray, target: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """4x4 matrix of the mass-weighted rigid motion taking `source` onto `target`."""
    R, b = rigid_alignment(source, target, lumped_masses(target, faces))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, b
    return T


def apply_rigid(T: np.ndarray, x: np.ndarray) -> np.ndarray:
    return x @ T[:3, :3].T + T[:3, 3]


@dataclass
class Projection:
    """P[s] and its name (alpha, rho).

    mesh: P[s] in the model's frame, at the resolution of the input (fine, or coarse when a coarse
    shape was given); rigid: the 4x4 motion placing it onto the input (`aligned_mesh`);
    residual: W[s, P[s]] at that resolution; mean_residual: W[s, mean] there; coarse: P[s] on the
    coarse mesh; local: q = P_loc[s_loc] on the coarse mesh; scaled: s_loc (None when rho = 1);
    path: the rescaling's nodes from the mean to P[s] (coarse; warm starts the next rescaling);
    stats: iterations, timings, scale
    halvings and a note when the projection fell back to the mean.
    """

    alpha: np.ndarray
    rho: float
    mesh: np.ndarray
    rigid: np.ndarray
    residual: float
    mean_residual: float
    coarse: np.ndarray
    local: np.ndarray
    stats: dict = field(default_factory=dict)
    scaled: np.ndarray | None = None
    path: list[np.ndarray] | None = field(default=None, repr=False)

    @property
    def beta(self) -> np.ndarray:
        return coordinates_from_alpha(self.alpha)

    @property
    def aligned_mesh(self) -> np.ndarray:
        """P[s] rigidly placed onto the input shape."""
        return apply_rigid(self.rigid, self.mesh)


def _as_levels(space: ModelSpace, shape) -> tuple[np.ndarray, np.ndarray | None]:
    """(coarse shape, fine shape or None) from a shape at either resolution."""
    x = np.asarray(shape, dtype=np.float64)
    if x.ndim == 2 and x.shape[0] == space.model.vertices:
        fine = space.check_fine(x, name="shape to project")
        return space.restrict(fine), fine if space.is_multiresolution else None
    if x.ndim == 2 and x.shape[0] == space.model.coarse_vertices:
        from ..mesh.topology import check_vertices

        return check_vertices(x, space.coarse_topology, name="coarse shape to project"), None
    from ..errors import TopologyMismatchError

    raise TopologyMismatchError(
        f"shape to project has shape {x.shape}; the model's meshes have {space.model.vertices} "
        f"(input) or {space.model.coarse_vertices} (coarse) vertices"
    )


def project(
    model,
    shape: np.ndarray,
    options: ProjectionOptions = ProjectionOptions(),
    warm: Projection | None = None,
) -> Projection:
    """P[s] for a shape s at the model's input (or coarse) resolution; `warm`, a previous
    projection of a similar shape, starts the scale and the local projection: its scale is kept
    (reduced if needed) unless the result would use less than 0.4 of C^J, then chosen afresh."""
    space = as_model_space(model)
    start = time.perf_counter()
    by_energy = dataclasses.replace(options, metric="energy")
    s_coarse, s_fine = _as_levels(space, shape)
    energy, poly = space.coarse_energy, space.coarse_polyhedron
    mean = poly.mean
    stats = {"scale_reductions": 0, "iterations": 0, "fell_back_to_mean": False, "message": ""}
    vertex_tried = []  # the vertex search's (rho, s_loc, local projection)s, in order
    distance = math.sqrt(max(energy.energy(mean, s_coarse), 0.0))
    if distance == 0.0:
        beta, q, rho = np.zeros(space.J), mean, 1.0
        local, energy_choice = None, None
    else:
        rule = min(1.0, options.kappa * float(space.corner_distances.max()) / distance)
        rho, beta0, q0, s_loc_start = rule, None, None, None
        if warm is not None:
            # A similar shape's scale: its reductions need not be searched again (a stream of
            # frames would pay a second local projection per call).
            rho_warm = min(rho, warm.rho)
            s_loc_start = warm.scaled if rho_warm == warm.rho else None
            beta0 = warm.beta * min(rho_warm / warm.rho, 1.0)
            q0 = warm.local
            rho = rho_warm
        rho, s_loc, local = _search_scale(
            space, s_coarse, rho, beta0, q0, s_loc_start, by_energy, warm is None, stats
        )
        if warm is not None and rho < rule and np.abs(local.beta).sum() < 0.4:
            # the warm scale is much smaller than this shape needs: choose it afresh
            return project(space, shape, options)
        if local.on_boundary:
            stats["message"] = (
                "local projection on the boundary of the polyhedron at the smallest scale"
            )
        energy_choice = (rho, s_loc, local)
        if options.metric == "vertex":
            rho, s_loc, local = _vertex_search(
                space, s_coarse, rho, s_loc, local, options, stats, vertex_tried
            )
        beta, q = local.beta, local.q
    t0 = time.perf_counter()
    warm_path = warm.path if warm is not None and warm.rho == rho else None
    P, path, failure = _try_rescale(space, q, rho, options, warm_path)
    if P is None and energy_choice is not None and local is not energy_choice[2]:
        # the vertex metric's scale could not be rescaled: the smallest scale that can be, or
        # else the energy's projection
        first = vertex_tried[0][2] if vertex_tried else None
        found = _vertex_walk(space, s_coarse, energy_choice, rho, options, stats, first)
        if found is None:
            stats["message"] = (
                f"vertex metric: rescaling failed ({failure}); the energy's projection"
            )
            rho, s_loc, local = energy_choice
            beta, q = local.beta, local.q
            P, path, failure = _try_rescale(space, q, rho, options)
        else:
            stats["message"] = (
                f"vertex metric: rescaling by 1/rho = {1.0 / rho:.4g} failed ({failure}); "
                f"the vertex-closest point at 1/rho = {1.0 / found[0]:.4g} instead"
            )
            rho, s_loc, local, P, path = found
            beta, q, failure = local.beta, local.q, None
    stats["seconds_rescaling"] = time.perf_counter() - t0
    mean_residual_coarse = energy.energy(s_coarse, mean)
    residual_coarse = energy.energy(s_coarse, P) if P is not None else np.inf
    # never worse than the mean, in the measure the projection minimised
    if options.metric == "vertex":
        to_s = VertexCloseness(energy, s_coarse, mean)
        worse = to_s.distance(P) if P is not None else np.inf
        best = to_s.distance(mean)
        exceeded = f"the vertex distance {worse:.6e} exceeded the mean's, {best:.6e}; "
    else:
        worse, best = residual_coarse, mean_residual_coarse
        exceeded = f"W[s, P[s]] = {worse:.6e} exceeded W[s, mean] = {best:.6e}; "
    if not worse <= best * (1.0 + 1e-12):
        stats["fell_back_to_mean"] = True
        stats["message"] = (
            f"rescaling failed ({failure}); " if failure else exceeded
        ) + "returned the mean (alpha = 0, rho = 1)"
        beta, q, rho, P, residual_coarse = np.zeros(space.J), mean, 1.0, mean, mean_residual_coarse
        worse = best
    if options.metric == "vertex":  # of the shape returned (finite: the mean's at worst)
        stats["vertex_distance_coarse"], stats["mean_vertex_distance_coarse"] = worse, best
    alpha = alpha_from_coordinates(beta)
    stats["residual_coarse"] = float(residual_coarse)
    stats["mean_residual_coarse"] = float(mean_residual_coarse)
    if s_fine is None:
        mesh, residual, mean_residual, target = P, residual_coarse, mean_residual_coarse, s_coarse
        faces = space.model.coarse_faces
    else:
        fine = space.fine_energy
        mesh = space.prolong(P)
        mean_fine = space.prolong(mean)
        residual, mean_residual = fine.energy(s_fine, mesh), fine.energy(s_fine, mean_fine)
        target, faces = s_fine, space.model.faces
        if (
            residual > mean_residual
            and options.metric == "energy"
            and not stats["fell_back_to_mean"]
        ):
            # The coarse solve is better than the mean there (checked above); at the input
            # resolution the prolongation's detail error (the same for both) can dominate W.
            stats["message"] = (
                f"at the input resolution W[s, P[s]] = {residual:.4e} exceeds W[s, mean] = "
                f"{mean_residual:.4e} although the coarse solve improved on the mean "
                f"({residual_coarse:.4e} < {mean_residual_coarse:.4e}): the prolonged detail "
                "dominates W there; reconstruct(..., level='fine') solves at the input resolution"
            )
    stats["seconds"] = time.perf_counter() - start
    return Projection(
        alpha=alpha,
        rho=float(rho),
        mesh=mesh,
        rigid=rigid_transform(mesh, target, faces),
        residual=float(residual),
        mean_residual=float(mean_residual),
        coarse=P,
        local=q,
        stats=stats,
        scaled=None if local is None or rho == 1.0 else s_loc,
        path=None if stats["fell_back_to_mean"] else path,
    )


def reconstruct(
    model,
    alpha,
    rho: float,
    level: str = "coarse",
    options: ProjectionOptions = ProjectionOptions(),
) -> np.ndarray:
    """The mesh named by (alpha, rho): I(mean, q[alpha], 1 / rho), in the model's frame.

    level 'coarse': solved on the coarse mesh (as `project` does), returned coarse; 'full': that
    shape prolonged to the input resolution (what `project` returns for a full-resolution input);
    'fine': the polyhedron point and the rescaling solved again on the input mesh, started from
    the prolonged coarse solution (slower; more accurate where the prolongation's detail encoding
    is not enough)."""
    space = as_model_space(model)
    alpha = check_alpha(alpha, space.J)
    if not (np.isfinite(rho) and 0.0 < rho <= 1.0 + 1e-12):
        raise ParameterError(f"rho must lie in (0, 1], got {rho}")
    rho = min(float(rho), 1.0)
    if level not in ("coarse", "full", "fine"):
        raise ParameterError(f"level must be 'coarse', 'full' or 'fine', got {level!r}")
    poly = space.coarse_polyhedron
    q, _ = poly.point(alpha, None, options.newton)
    P = rescale(space.coarse_energy, poly.mean, q, 1.0 / rho, space.rescale_step(options), options)
    if level == "coarse":
        return P
    if level == "full" or not space.is_multiresolution:
        return space.prolong(P)
    fine = space.fine_polyhedron
    q_fine, _ = fine.point(alpha, space.prolong(q), options.newton)
    return rescale(
        space.fine_energy, fine.mean, q_fine, 1.0 / rho, space.rescale_step(options), options
    )
