"""Rigid motions: the 6 gauge constraints of a free shape, and best rigid alignment.

W[s, t] is invariant under a rigid motion of either argument, so every free shape of a variational
problem has 6 directions of zero energy. They are fixed, as docs/design.md says ("Rigid gauge"), by linear constraints
against a reference x_ref with lumped masses m_i:
    sum_i m_i (x_i - x_ref_i) = 0                (translation, 3 rows)
    sum_i m_i x_ref_i x (x_i - x_ref_i) = 0      (infinitesimal rotation, 3 rows)
"""

from __future__ import annotations

import numpy as np

from .topology import lumped_masses


def rigid_constraint_matrix(x_ref: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(6, 3M) matrix C with C vec(x - x_ref) = 0 fixing translation and rotation of x.

    Rows are scaled to unit norm so that the constraint block is well conditioned next to a Hessian.
    The reference is taken about its mass centre (the rotation rows then do not mix with the
    translation rows); dofs are ordered (x0, y0, z0, x1, ...).
    """
    m = lumped_masses(x_ref, faces)
    centred = x_ref - (m[:, None] * x_ref).sum(0) / m.sum()
    n = x_ref.shape[0]
    C = np.zeros((6, n, 3))
    for c in range(3):
        C[c, :, c] = m
    ax, ay, az = centred.T
    # (a x d)_x = a_y d_z - a_z d_y, and cyclic.
    C[3, :, 2], C[3, :, 1] = m * ay, -m * az
    C[4, :, 0], C[4, :, 2] = m * az, -m * ax
    C[5, :, 1], C[5, :, 0] = m * ax, -m * ay
    C = C.reshape(6, 3 * n)
    return C / np.linalg.norm(C, axis=1, keepdims=True)


def rigid_alignment(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None):
    """Rotation R and translation b minimising sum_i w_i |R source_i + b - target_i|^2 (Kabsch)."""
    w = np.ones(source.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    cs, ct = w @ source, w @ target
    cov = (source - cs).T @ (w[:, None] * (target - ct))
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    R = (u @ np.diag([1.0, 1.0, d]) @ vt).T
    return R, ct - R @ cs


def align_rigidly(source: np.ndarray, target: np.ndarray, faces: np.ndarray | None = None):
    """`source` moved rigidly onto `target` (mass-weighted when faces are given)."""
    w = None if faces is None else lumped_masses(target, faces)
    R, b = rigid_alignment(source, target, w)
    return source @ R.T + b


def random_rigid_motion(rng: np.random.Generator, scale: float = 1.0):
    """A random rotation (uniform) and translation of size ~scale: (R, b)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    return R, rng.normal(size=3) * scale
