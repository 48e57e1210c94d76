r"""Starting paths for geodesic solves: vertex-linear and rotation-aware blends.

For large articulations the vertex-linear blend shrinks and folds the moving parts (on the cactus
its path energy is about twice that of the geodesic, mostly bending). The rotation-aware blend
interpolates the deformation of every face in polar form, A_f = R_f S_f:
    T_f(t) = exp(t log R_f) ((1 - t) I + t S_f),
then reconstructs the shape whose edges best match the blended edges in the least-squares sense
    min_x sum_f a_f sum_{(i, j) in f} |x_i - x_j - T_f(t) (a_i - a_j)|^2
(one sparse Poisson-type solve, factorised once for all t), with the mass centre blended linearly.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial.transform import Rotation

from .rigid import align_rigidly
from .topology import face_areas, lumped_masses


def linear_blend(a: np.ndarray, b: np.ndarray, ts, faces: np.ndarray) -> np.ndarray:
    """(1 - t) a + t b' for each t, b' = b rigidly aligned to a: (len(ts), M, 3)."""
    b = align_rigidly(b, a, faces)
    ts = np.asarray(ts, dtype=np.float64)
    return (1.0 - ts)[:, None, None] * a + ts[:, None, None] * b


def _face_frames(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3, 3) columns e1, e2 and the normal scaled to length sqrt(|e1 x e2|)."""
    p = x[faces]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    n = np.cross(e1, e2)
    n /= np.sqrt(np.linalg.norm(n, axis=1, keepdims=True))
    return np.stack([e1, e2, n], axis=2)


def rotation_blend(a: np.ndarray, b: np.ndarray, ts, faces: np.ndarray) -> np.ndarray:
    """Shapes at parameters ts between a (t = 0) and b (t = 1), blending per-face rotations and
    stretches (see the module docstring); b is aligned to a first. Returns (len(ts), M, 3)."""
    a = np.asarray(a, dtype=np.float64)
    b = align_rigidly(np.asarray(b, dtype=np.float64), a, faces)
    ts = np.atleast_1d(np.asarray(ts, dtype=np.float64))
    A = _face_frames(b, faces) @ np.linalg.inv(_face_frames(a, faces))
    u, sigma, vt = np.linalg.svd(A)
    flip = np.linalg.det(u @ vt) < 0
    u[flip, :, 2] *= -1
    sigma[flip, 2] *= -1
    R = u @ vt
    S = np.einsum("fji,fj,fjk->fik", vt, sigma, vt)
    rotvec = Rotation.from_matrix(R).as_rotvec()

    # Least-squares edge matching: half-edges (i -> j) of every face, weighted by the face area.
    n_vertices, F = a.shape[0], faces.shape[0]
    i = faces.ravel()
    j = np.roll(faces, -1, axis=1).ravel()
    w = np.repeat(face_areas(a, faces), 3)
    rows = np.arange(3 * F)
    D = sp.csr_matrix(
        (np.r_[np.ones(3 * F), -np.ones(3 * F)], (np.r_[rows, rows], np.r_[i, j])),
        shape=(3 * F, n_vertices),
    )
    L = (D.T @ sp.diags(w) @ D).tocsc()
    keep = np.arange(1, n_vertices)  # vertex 0 carries the translation; fixed, then re-centred
    solve = spla.splu(L[keep][:, keep]).solve
    rest = a[i] - a[j]
    m = lumped_masses(a, faces)
    centre_a, centre_b = m @ a / m.sum(), m @ b / m.sum()

    out = np.empty((ts.size,) + a.shape)
    for n, t in enumerate(ts):
        Rt = Rotation.from_rotvec(t * rotvec).as_matrix()
        Tt = Rt @ ((1.0 - t) * np.eye(3) + t * S)
        target = np.einsum("fij,fkj->fki", Tt, rest.reshape(F, 3, 3)).reshape(3 * F, 3)
        rhs = D.T @ (w[:, None] * target)
        x = np.zeros_like(a)
        x[keep] = solve(rhs[keep])
        centre = (1.0 - t) * centre_a + t * centre_b
        out[n] = x - m @ x / m.sum() + centre
    return out


INITIAL_PATHS = {"linear": linear_blend, "rotation": rotation_blend}
