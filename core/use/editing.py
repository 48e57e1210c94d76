r"""Model-based mesh editing (paper section 6, eq. 21).

Given handle vertices and their new positions, find the shell s that meets the handles exactly and
is closest to the model's submanifold:

    s* = argmin_s W[s, P[s]]   subject to  s[h] = x_h  for every handle h.

Solved by alternating (the paper's scheme): hold p = P[s] (rigidly placed onto s) and minimise
W[s, p] over the free vertices (Newton, handles pinned; at least 3 non-collinear handles fix the
rigid motion), then project s again, until a round moves s by less than `tol` times its
bounding-box diagonal (RMS over vertices); the alternation is Anderson-accelerated (`anderson.py`).
The first p is the model's mean placed onto the handles; the first s is p with the handle
displacements spread smoothly (a bi-Laplacian interpolation), so that Newton starts from an
untangled shape.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import MeshError, ParameterError
from ..mesh.rigid import rigid_alignment
from ..model.model_space import as_model_space
from ..solvers.anderson import Anderson
from ..solvers.newton import NewtonOptions
from .anchored_shape import AnchoredObjective, relax_anchored
from .projection import Projection, ProjectionOptions, project


def check_handles(handle_ids, handle_positions, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Handle ids (H,) int64 and positions (H, 3) float64, validated: H >= 3 distinct ids in
    range, finite positions, not all on one line."""
    ids = np.asarray(handle_ids)
    if ids.ndim != 1 or ids.size == 0 or not np.issubdtype(ids.dtype, np.integer):
        if ids.ndim == 1 and ids.size and np.all(np.asarray(ids, dtype=float) % 1 == 0):
            ids = ids.astype(np.int64)
        else:
            raise ParameterError(f"handle ids must be a list of vertex indices, got {handle_ids!r}")
    ids = ids.astype(np.int64)
    pos = np.asarray(handle_positions, dtype=np.float64)
    if pos.shape != (ids.size, 3):
        raise ParameterError(
            f"handle positions must be ({ids.size}, 3), one point per handle id, got {pos.shape}"
        )
    if ids.size < 3:
        raise ParameterError(
            f"at least 3 handles are needed (they fix the rigid motion), got {ids.size}"
        )
    bad = np.flatnonzero((ids < 0) | (ids >= n_vertices))
    if bad.size:
        raise ParameterError(
            f"handle id {ids[bad[0]]} (handle {bad[0]}) is out of range [0, {n_vertices})"
        )
    if np.unique(ids).size != ids.size:
        raise ParameterError("handle ids repeat a vertex")
    if not np.all(np.isfinite(pos)):
        raise ParameterError(
            f"handle {np.flatnonzero(~np.isfinite(pos).all(1))[0]} has a NaN or inf position"
        )
    sv = np.linalg.svd(pos - pos.mean(0), compute_uv=False)
    if sv[0] == 0 or sv[1] <= 1e-9 * sv[0]:
        raise ParameterError(
            "handle positions are collinear (or coincide): they do not fix a rigid motion"
        )
    return ids, pos


def smooth_displacement(faces: np.ndarray, x: np.ndarray, ids: np.ndarray, targets: np.ndarray):
    """x with x[ids] = targets and the displacement spread by minimising |L d|^2 (L the uniform
    graph Laplacian): a smooth, untangled start for the elastic solve."""
    n = x.shape[0]
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(e.shape[0]), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    L = sp.diags(np.asarray(A.sum(1)).ravel()) - A
    Q = (L.T @ L).tocsr()
    free = np.setdiff1d(np.arange(n), ids)
    d = np.zeros_like(x)
    d[ids] = targets - x[ids]
    rhs = -(Q[free][:, ids] @ d[ids])
    d[free] = spla.splu((Q[free][:, free] + 1e-12 * sp.eye(free.size)).tocsc()).solve(rhs)
    out = x + d
    out[ids] = targets  # exactly, not up to the round-off of x + (targets - x)
    return out


@dataclass
class Edit:
    """s (the edited mesh, handles met exactly, at the level solved), its projection P[s]
    (`projection.alpha`, `.rho`; `projection.aligned_mesh` is P[s] placed onto s), and how the
    alternation went: `history` of W[s, P[s]] per round (accelerated rounds need not decrease
    it monotonically)."""

    shape: np.ndarray
    projection: Projection
    rounds: int
    converged: bool
    history: list = field(default_factory=list)
    seconds: float = 0.0


def edit(
    model,
    handle_ids,
    handle_positions,
    level: str = "full",
    max_rounds: int = 12,
    tol: float = 1e-4,
    acceleration: int = 3,
    options: ProjectionOptions = ProjectionOptions(),
    newton: NewtonOptions = NewtonOptions(max_iter=200),
) -> Edit:
    """Eq. 21 (see the module docstring). Handle ids index the model's input (full-resolution)
    vertices. level 'full': s is solved on the input mesh; 'coarse': on the coarse mesh (every
    handle must then be a vertex the decimation kept), the result is coarse."""
    space = as_model_space(model)
    start = time.perf_counter()
    if level not in ("full", "coarse"):
        raise ParameterError(f"level must be 'full' or 'coarse', got {level!r}")
    if int(max_rounds) != max_rounds or max_rounds < 1:
        raise ParameterError(f"max_rounds must be a positive integer, got {max_rounds}")
    m = space.model
    ids, targets = check_handles(handle_ids, handle_positions, m.vertices)
    if level == "coarse" and space.is_multiresolution:
        coarse_of = np.full(m.vertices, -1, dtype=np.int64)
        coarse_of[m.kept] = np.arange(m.coarse_vertices)
        missing = ids[coarse_of[ids] < 0]
        if missing.size:
            raise ParameterError(
                f"handle vertex {missing[0]} is not on the coarse mesh; edit at level 'full'"
            )
        ids = coarse_of[ids]
    if level == "coarse":
        energy, faces, mean = space.coarse_energy, m.coarse_faces, space.coarse_polyhedron.mean
    else:
        energy, faces, mean = (
            space.fine_energy,
            m.faces,
            space.prolong(space.coarse_polyhedron.mean),
        )
    R, b = rigid_alignment(mean[ids], targets)
    p = mean @ R.T + b
    s = smooth_displacement(faces, p, ids, targets)
    s, _ = relax_anchored(AnchoredObjective(energy, p), s, fixed_vertices=ids, options=newton)
    size = float(np.linalg.norm(np.ptp(s, axis=0)))
    history, converged, proj = [], False, None
    mixer, s_plain = Anderson(acceleration), s
    for rounds in range(1, max_rounds + 1):  # noqa: B007 (rounds is reported)
        try:
            proj = project(space, s, options, warm=proj)
        except MeshError:
            if rounds == 1 or mixer.depth == 0:
                raise
            mixer, s = Anderson(0), s_plain  # an accelerated iterate tangled: go on plainly
            proj = project(space, s, options, warm=proj)
        history.append(proj.residual)
        s_plain, _ = relax_anchored(
            AnchoredObjective(energy, proj.aligned_mesh), s, fixed_vertices=ids, options=newton
        )
        moved = float(np.sqrt(np.mean(np.sum((s_plain - s) ** 2, axis=1)))) / size
        if moved <= tol:
            converged = True
            break
        s = mixer.step(s, s_plain)
        s[ids] = targets  # a combination of iterates meets the handles up to round-off only
    return Edit(s, proj, rounds, converged, history, time.perf_counter() - start)
