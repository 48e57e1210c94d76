r"""Nonlinear projection onto a model's submanifold, and reconstruction from (alpha, rho).

P[s] (paper section 5) in three steps, all on the model's coarse mesh:
  scaling        s_loc = I(mean, s, rho)                                         (eq. 17)
  local proj.    q = argmin_{q in C^J} W[s_loc, q],  q = q[alpha]                 (eqs. 18, 19)
  rescaling      P[s] = I(mean, q, 1 / rho)                                       (eq. 20)
and (alpha, rho), 2J + 1 numbers, name the result: `reconstruct(alpha, rho)` = P[s].

Where this departs from the paper, and why:
- The scale. Eq. 17 takes rho = kappa min_j dist(mean, p_j) / dist(mean, s); where the
  weakest variations lie close to the mean, 1/rho grows to hundreds and the rescaling folds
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
  model, the scaling and the rescaling are unchanged. It gives lower vertex errors than W's
  projection at more elastic energy; best with a model whose modes are ordered by the vertex
  product too (`BuildOptions(modes_by="vertex")`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConvergenceError, ParameterError, SolverError
from ..geodesics.elastic_average import weighted_midpoint
from ..mesh.rigid import rigid_alignment
from ..mesh.topology import lumped_masses
from ..model.model_space import ModelSpace, as_model_space
from ..model.polyhedron import (
    alpha_from_coordinates,
    check_alpha,
    coordinates_from_alpha,
)
from .closeness import VertexCloseness
from .local_projection import LocalProjection, local_projection
from .projection_options import ProjectionOptions
from .rescaling import RESCALE_REFINEMENTS, rescale, rescale_path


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
        stats.seconds_scaling += time.perf_counter() - t0
        t0 = time.perf_counter()
        last_try = reduction == options.scale_reductions or rho <= floor * (1.0 + 1e-9)
        local = local_projection(poly, s_loc, beta0, q0, options, not last_try)
        stats.seconds_local += time.perf_counter() - t0
        stats.iterations += local.iterations
        if tried is not None:
            tried.append((rho, s_loc, local))
        t0 = time.perf_counter()
        if not local.on_boundary or last_try:
            break
        stats.scale_reductions += 1
        # beta grows about linearly with rho: aim at |beta|_1 = 0.8 (at least halve when
        # the estimate is unusable, at most shrink by 0.9 so the loop makes progress). A
        # cold start's first estimate comes from one iterate far from the result and falls
        # short (the next projection ends beyond the boundary again): aim at 0.6 there, which
        # saves a third local projection on most shapes.
        b = local.unconstrained_l1
        aim = 0.6 if cold and stats.scale_reductions == 1 else 0.8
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
    VERTEX_SCALE_FLOOR times it. Searched on its own, the vertex metric shrinks rho without
    bound along variations that barely move the vertices, and the rescaling fails. Where it does
    not converge: the energy's result, said in `stats`."""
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
        stats.message = f"vertex metric: {exc}; kept the energy's local projection"
        return rho, s_loc, local


#: the scale factor between the steps of `_vertex_walk`
VERTEX_WALK_FACTOR = 0.7
#: refinements of the rescaling's steps the walk tries: it gives up sooner than the default
#: (a scale that fails at twice the steps is left for a smaller one)
VERTEX_WALK_REFINEMENTS = (1, 2)


def _vertex_walk(space, s_coarse, energy_choice, rho_failed, options, stats, first=None):
    """Where the vertex metric's scale rho_failed cannot be rescaled: the vertex-closest points
    at the scales rho_E, 0.7 rho_E, 0.7^2 rho_E, ... above rho_failed (rho_E the energy's scale,
    whose projection rescales), each rescaled, until one does not rescale or lies inside C^J
    (the search's optimum). (rho, s_loc, local projection, P, path) of the last that rescaled,
    or None. `first`: the vertex search's local projection at rho_E (stopped where it met the
    boundary), where the walk's first one starts. For a distant shape this finds a point closer
    in vertex terms than the energy's projection where the vertex search's own scale folds.
    energy_choice: the energy's `_ScaledLocal`."""
    energy, poly = space.coarse_energy, space.coarse_polyhedron
    rho, s_loc, local = energy_choice.rho, energy_choice.s_loc, energy_choice.local
    beta, q = (local.beta, local.q) if first is None else (first.beta, first.q)
    found = None
    t0 = time.perf_counter()
    stats.vertex_walk_scales = 0
    while rho > rho_failed * (1.0 + 1e-9):
        if rho != energy_choice.rho:
            s_loc = weighted_midpoint(energy, poly.mean, s_coarse, rho, options.newton)
        try:
            local = local_projection(poly, s_loc, beta, q, options)
        except ConvergenceError:
            break
        stats.vertex_walk_scales += 1
        P, path, _ = _try_rescale(space, local.q, rho, options, refinements=VERTEX_WALK_REFINEMENTS)
        if P is None:
            break
        found = (rho, s_loc, local, P, path)
        if not local.on_boundary:
            break
        beta, q = VERTEX_WALK_FACTOR * local.beta, local.q
        rho *= VERTEX_WALK_FACTOR
    stats.seconds_vertex_walk = time.perf_counter() - t0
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


def rigid_transform(source: np.ndarray, target: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """4x4 matrix of the mass-weighted rigid motion taking `source` onto `target`."""
    R, b = rigid_alignment(source, target, lumped_masses(target, faces))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, b
    return T


def apply_rigid(T: np.ndarray, x: np.ndarray) -> np.ndarray:
    return x @ T[:3, :3].T + T[:3, 3]


@dataclass
class ProjectionStats:
    """What a projection did.

    iterations: Gauss-Newton iterations of the local projections, over all scales tried;
    scale_reductions: how often rho was reduced; fell_back_to_mean: the result is the mean
    (alpha = 0, rho = 1), for the reason in `message` (which also notes what is worth knowing about
    a usable result); residual_coarse, mean_residual_coarse: W[s, P[s]] and W[s, mean] on the
    coarse mesh; vertex_distance_coarse, mean_vertex_distance_coarse: the vertex closeness of P[s]
    and of the mean there (metric 'vertex' only, else None); vertex_walk_scales: the scales the
    vertex walk tried; seconds: wall time in all, seconds_<step>: per step.
    """

    iterations: int = 0
    scale_reductions: int = 0
    fell_back_to_mean: bool = False
    message: str = ""
    residual_coarse: float = float("nan")
    mean_residual_coarse: float = float("nan")
    vertex_distance_coarse: float | None = None
    mean_vertex_distance_coarse: float | None = None
    vertex_walk_scales: int = 0
    seconds: float = 0.0
    seconds_scaling: float = 0.0
    seconds_local: float = 0.0
    seconds_rescaling: float = 0.0
    seconds_vertex_walk: float = 0.0


@dataclass
class Projection:
    """P[s] and its name (alpha, rho).

    mesh: P[s] in the model's frame, at the resolution of the input (fine, or coarse when a coarse
    shape was given); rigid: the 4x4 motion placing it onto the input (`aligned_mesh`);
    residual: W[s, P[s]] at that resolution; mean_residual: W[s, mean] there; coarse: P[s] on the
    coarse mesh; local: q = P_loc[s_loc] on the coarse mesh; scaled: s_loc (None when rho = 1);
    path: the rescaling's nodes from the mean to P[s] (coarse; warm starts the next rescaling);
    stats: what the projection did (`ProjectionStats`).
    """

    alpha: np.ndarray
    rho: float
    mesh: np.ndarray
    rigid: np.ndarray
    residual: float
    mean_residual: float
    coarse: np.ndarray
    local: np.ndarray
    stats: ProjectionStats = field(default_factory=ProjectionStats)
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


@dataclass
class _ScaledLocal:
    """A scale rho, the scaled shape s_loc = I(mean, s, rho) there (None for s = mean) and the
    local projection of s_loc (None for s = mean)."""

    rho: float
    s_loc: np.ndarray | None
    local: LocalProjection | None

    def point(self, space: ModelSpace) -> tuple[np.ndarray, np.ndarray]:
        """(beta, q) of the local projection; the mean's where there is none."""
        if self.local is None:
            return np.zeros(space.J), space.coarse_polyhedron.mean
        return self.local.beta, self.local.q


def _scaled_local_projection(
    space: ModelSpace, s_coarse, options, warm, stats, vertex_tried
) -> tuple[_ScaledLocal, _ScaledLocal | None] | None:
    """Scaling and local projection (eqs. 17-18) on the coarse mesh: (the choice made, the
    energy's choice), the same unless options.metric is 'vertex'; the energy's is None for
    s = mean. `warm`'s scale and point start the search; None where that scale turned out much
    smaller than this shape needs (under 0.4 of C^J used): the caller starts afresh."""
    energy, poly = space.coarse_energy, space.coarse_polyhedron
    distance = math.sqrt(max(energy.energy(poly.mean, s_coarse), 0.0))
    if distance == 0.0:
        return _ScaledLocal(1.0, None, None), None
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
    by_energy = dataclasses.replace(options, metric="energy")
    rho, s_loc, local = _search_scale(
        space, s_coarse, rho, beta0, q0, s_loc_start, by_energy, warm is None, stats
    )
    if warm is not None and rho < rule and np.abs(local.beta).sum() < 0.4:
        return None
    if local.on_boundary:
        stats.message = "local projection on the boundary of the polyhedron at the smallest scale"
    energy_choice = _ScaledLocal(rho, s_loc, local)
    if options.metric != "vertex":
        return energy_choice, energy_choice
    vertex = _vertex_search(space, s_coarse, rho, s_loc, local, options, stats, vertex_tried)
    return _ScaledLocal(*vertex), energy_choice


@dataclass
class _Rescaled:
    """The choice rescaled (eq. 20): P = I(mean, q, 1 / rho) and its path, or P None and the
    failure."""

    choice: _ScaledLocal
    beta: np.ndarray
    q: np.ndarray
    P: np.ndarray | None
    path: list[np.ndarray] | None
    failure: SolverError | None


def _rescaled(
    space: ModelSpace, s_coarse, choice, energy_choice, options, warm, stats, vertex_tried
) -> _Rescaled:
    """The rescaling of `choice`; where the vertex metric's scale cannot be rescaled, the smallest
    scale that can (`_vertex_walk`), or else the energy's choice."""
    t0 = time.perf_counter()
    beta, q = choice.point(space)
    warm_path = warm.path if warm is not None and warm.rho == choice.rho else None
    P, path, failure = _try_rescale(space, q, choice.rho, options, warm_path)
    if P is None and energy_choice is not None and choice.local is not energy_choice.local:
        first = vertex_tried[0][2] if vertex_tried else None
        found = _vertex_walk(space, s_coarse, energy_choice, choice.rho, options, stats, first)
        if found is None:
            stats.message = f"vertex metric: rescaling failed ({failure}); the energy's projection"
            choice = energy_choice
            beta, q = choice.point(space)
            P, path, failure = _try_rescale(space, q, choice.rho, options)
        else:
            stats.message = (
                f"vertex metric: rescaling by 1/rho = {1.0 / choice.rho:.4g} failed ({failure}); "
                f"the vertex-closest point at 1/rho = {1.0 / found[0]:.4g} instead"
            )
            rho, s_loc, local, P, path = found
            choice = _ScaledLocal(rho, s_loc, local)
            beta, q, failure = local.beta, local.q, None
    stats.seconds_rescaling = time.perf_counter() - t0
    return _Rescaled(choice, beta, q, P, path, failure)


def _never_worse_than_mean(space: ModelSpace, s_coarse, result: _Rescaled, options, stats):
    """`result`, or the mean (alpha = 0, rho = 1) where P is missing or no closer to s than the
    mean in the measure the projection minimised; the coarse residuals (and vertex distances)
    go into `stats`."""
    energy, mean = space.coarse_energy, space.coarse_polyhedron.mean
    P = result.P
    mean_residual_coarse = energy.energy(s_coarse, mean)
    residual_coarse = energy.energy(s_coarse, P) if P is not None else np.inf
    if options.metric == "vertex":
        to_s = VertexCloseness(energy, s_coarse, mean)
        worse = to_s.distance(P) if P is not None else np.inf
        best = to_s.distance(mean)
        exceeded = f"the vertex distance {worse:.6e} exceeded the mean's, {best:.6e}; "
    else:
        worse, best = residual_coarse, mean_residual_coarse
        exceeded = f"W[s, P[s]] = {worse:.6e} exceeded W[s, mean] = {best:.6e}; "
    if not worse <= best * (1.0 + 1e-12):
        failure = result.failure
        stats.fell_back_to_mean = True
        stats.message = (
            f"rescaling failed ({failure}); " if failure else exceeded
        ) + "returned the mean (alpha = 0, rho = 1)"
        result = _Rescaled(
            _ScaledLocal(1.0, result.choice.s_loc, result.choice.local),
            np.zeros(space.J),
            mean,
            mean,
            result.path,
            failure,
        )
        residual_coarse, worse = mean_residual_coarse, best
    if options.metric == "vertex":  # of the shape returned (finite: the mean's at worst)
        stats.vertex_distance_coarse, stats.mean_vertex_distance_coarse = worse, best
    stats.residual_coarse = float(residual_coarse)
    stats.mean_residual_coarse = float(mean_residual_coarse)
    return result


def _at_input_resolution(space: ModelSpace, P, s_coarse, s_fine, options, stats):
    """(mesh, residual, mean residual, target, faces): P and W[s, P], W[s, mean] at the input's
    resolution (the coarse values where the input is coarse)."""
    if s_fine is None:
        return (
            P,
            stats.residual_coarse,
            stats.mean_residual_coarse,
            s_coarse,
            space.model.coarse_faces,
        )
    fine = space.fine_energy
    mesh = space.prolong(P)
    mean_fine = space.prolong(space.coarse_polyhedron.mean)
    residual, mean_residual = fine.energy(s_fine, mesh), fine.energy(s_fine, mean_fine)
    if residual > mean_residual and options.metric == "energy" and not stats.fell_back_to_mean:
        # The coarse solve is better than the mean there (checked before); at the input
        # resolution the prolongation's detail error (the same for both) can dominate W.
        stats.message = (
            f"at the input resolution W[s, P[s]] = {residual:.4e} exceeds W[s, mean] = "
            f"{mean_residual:.4e} although the coarse solve improved on the mean "
            f"({stats.residual_coarse:.4e} < {stats.mean_residual_coarse:.4e}): the prolonged "
            "detail dominates W there; reconstruct(..., level='fine') solves at the input "
            "resolution"
        )
    return mesh, residual, mean_residual, s_fine, space.model.faces


def project(
    model,
    shape: np.ndarray,
    options: ProjectionOptions = ProjectionOptions(),
    warm: Projection | None = None,
) -> Projection:
    """P[s] for a shape s at the model's input (or coarse) resolution; `warm`, a previous
    projection of a similar shape, starts the scale and the local projection: its scale is kept
    (reduced if needed) unless the result would use less than 0.4 of C^J, then chosen afresh.

    The steps: scaling and local projection (`_scaled_local_projection`), rescaling
    (`_rescaled`), the mean as the floor (`_never_worse_than_mean`), and the result at the input's
    resolution (`_at_input_resolution`)."""
    space = as_model_space(model)
    start = time.perf_counter()
    s_coarse, s_fine = _as_levels(space, shape)
    stats, vertex_tried = ProjectionStats(), []  # vertex_tried: the vertex search's solves
    chosen = _scaled_local_projection(space, s_coarse, options, warm, stats, vertex_tried)
    if chosen is None:  # the warm scale is much smaller than this shape needs: choose afresh
        warm, stats, vertex_tried = None, ProjectionStats(), []
        chosen = _scaled_local_projection(space, s_coarse, options, None, stats, vertex_tried)
    choice, energy_choice = chosen
    result = _rescaled(space, s_coarse, choice, energy_choice, options, warm, stats, vertex_tried)
    result = _never_worse_than_mean(space, s_coarse, result, options, stats)
    mesh, residual, mean_residual, target, faces = _at_input_resolution(
        space, result.P, s_coarse, s_fine, options, stats
    )
    stats.seconds = time.perf_counter() - start
    choice = result.choice
    return Projection(
        alpha=alpha_from_coordinates(result.beta),
        rho=float(choice.rho),
        mesh=mesh,
        rigid=rigid_transform(mesh, target, faces),
        residual=float(residual),
        mean_residual=float(mean_residual),
        coarse=result.P,
        local=result.q,
        stats=stats,
        scaled=None if choice.local is None or choice.rho == 1.0 else choice.s_loc,
        path=None if stats.fell_back_to_mean else result.path,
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
