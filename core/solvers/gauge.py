r"""The rigid gauge of free shapes, fixed by eliminating 6 dofs per shape.

W[s, t] is invariant under rigid motions of either argument, so each free shape x of a variational
problem has a 6-dimensional orbit of equivalent solutions. Newton fixes it by holding 6 coordinates
of x at their starting values: those of a far-apart vertex triple, chosen so that the rigid fields
restricted to them form a well-conditioned 6 x 6 matrix (a rigid motion that keeps them fixed is
the identity). These are 6 linear constraints, exactly as many as there are gauge directions, so
the minimiser is the same as under any other gauge up to a rigid motion per shape, and the reduced
Hessian is sparse and positive definite at a strict minimum: a plain sparse Cholesky, no dense
constraint rows. (Pinning whole vertices or rings is different: it removes real deformations.)

At the end every free shape is moved rigidly (mass-weighted Procrustes) onto its reference, which
makes the gauge constraints (docs/design.md, "Rigid gauge") hold exactly:
    sum_i m_i (x_i - x_ref_i) = 0,   sum_i m_i x_ref_i x (x_i - x_ref_i) = 0.
"""

from __future__ import annotations

import itertools

import numpy as np

from ..mesh.rigid import align_rigidly


def rigid_fields(x: np.ndarray) -> np.ndarray:
    """(3M, 6) infinitesimal rigid motions at x: 3 translations, 3 rotations about the centroid,
    the rotations divided by the shape's radius so that all six fields have unit scale."""
    c = x - x.mean(0)
    c = c / (np.linalg.norm(c, axis=1).max() or 1.0)
    n = x.shape[0]
    fields = np.zeros((n, 3, 6))
    for k in range(3):
        fields[:, k, k] = 1.0
        axis = np.zeros(3)
        axis[k] = 1.0
        fields[:, :, 3 + k] = np.cross(axis, c)
    return fields.reshape(3 * n, 6)


def far_apart_vertices(x: np.ndarray) -> np.ndarray:
    """Three well-spread, non-collinear vertex ids of a shape x (M, 3)."""
    c = x.mean(0)
    v0 = int(np.argmax(np.linalg.norm(x - c, axis=1)))
    v1 = int(np.argmax(np.linalg.norm(x - x[v0], axis=1)))
    axis = (x[v1] - x[v0]) / np.linalg.norm(x[v1] - x[v0])
    rel = x - x[v0]
    off_line = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
    return np.array([v0, v1, int(np.argmax(off_line))])


def gauge_dofs(x: np.ndarray) -> np.ndarray:
    """6 dof indices (into the flat (3M,) vector of x) that fix the rigid motions of x.

    All coordinates of v0, two of v1, one of v2 (v0, v1, v2 = `far_apart_vertices`), the choice
    maximising the smallest singular value of the rigid fields restricted to those dofs.
    """
    v0, v1, v2 = far_apart_vertices(x)
    fields = rigid_fields(x)
    best, best_sigma = None, -1.0
    for pair in itertools.combinations(range(3), 2):
        for single in range(3):
            dofs = np.array(
                [
                    3 * v0,
                    3 * v0 + 1,
                    3 * v0 + 2,
                    3 * v1 + pair[0],
                    3 * v1 + pair[1],
                    3 * v2 + single,
                ]
            )
            sigma = np.linalg.svd(fields[dofs], compute_uv=False)[-1]
            if sigma > best_sigma:
                best, best_sigma = dofs, sigma
    return best


def stacked_gauge_dofs(shapes: np.ndarray) -> np.ndarray:
    """Gauge dofs of every shape of a stack (n, M, 3), as indices into the flat (n 3M,) vector."""
    size = shapes[0].size
    return np.concatenate([k * size + gauge_dofs(x) for k, x in enumerate(shapes)])


def align_to_references(
    shapes: np.ndarray, references: np.ndarray, faces: np.ndarray
) -> np.ndarray:
    """Each shape rigidly moved onto its reference (mass-weighted Procrustes), so that the 6 linear
    gauge constraints (module docstring) hold exactly."""
    return np.stack([align_rigidly(x, r, faces) for x, r in zip(shapes, references, strict=True)])
