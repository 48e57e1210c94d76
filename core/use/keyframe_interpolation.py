r"""Frames between two keyframes: cubic Hermite interpolation in the model coordinates, with an
estimate of its error.

Between keyframes a and b (exact X_a, X_b and tangents D_a, D_b, `key_frames.py`), a frame with
coordinates theta is split along the chord Delta = theta_b - theta_a, in the metric
G = (D_a^T D_a + D_b^T D_b) / 2 (so that the beta and t directions are weighed by how far they
move the mesh):
    s = <theta - theta_a, Delta>_G / <Delta, Delta>_G  (clipped to [0, 1]),
    perp = theta - theta_a - s Delta.
The frame's mesh is the cubic Hermite interpolant along the chord plus the tangent across it,
    H = h00(s) X_a + h10(s) D_a Delta + h01(s) X_b + h11(s) D_b Delta + ((1 - s) D_a + s D_b) perp,
exact at both keyframes and for cubic X along the chord. Its error is estimated from a
lower-order interpolant of the same data, the blend of the two first-order predictions,
    L = (1 - s) (X_a + D_a (theta - theta_a)) + s (X_b + D_b (theta - theta_b)),
whose error is second order (-s (1 - s) c for X quadratic along the chord, c = (D_b - D_a) Delta
/ 2): |H - L| estimates L's error and bounds H's where the lower order dominates (an embedded
pair, as in adaptive Runge-Kutta). The second-order term across the chord, which neither sees, is
estimated from the curvature along it: |c| |perp|_G^2 / |Delta|_G^2. X is only piecewise smooth
(its path's number of steps changes along a motion, `key_frames.py`); the jump shows in the
trapezoid residual r = X_b - X_a - (D_a + D_b) Delta / 2 (third order where X is smooth, the jump
where it is not), which is added to every frame between. The estimate is the largest vertex
distance of the three, summed. It is an estimate, not a bound: how it compares with the exact
decode is measured (benchmarks/bench_playback.py, docs/design.md).
"""

from __future__ import annotations

import numpy as np


def _metric(D: np.ndarray) -> np.ndarray:
    flat = D.reshape(D.shape[0], -1)
    return flat @ flat.T


def interpolate(a, b, thetas: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For keyframes a, b and coordinates thetas (n, J + 1): (H (n, m, 3), L (n, m, 3), cross
    (n,), off (n,)): the Hermite meshes, the first-order blends, the estimated vertex error of the
    part across the chord and of the jump (|r|) and |perp|_G^2 / |Delta|_G^2 (see the module
    docstring)."""
    thetas = np.atleast_2d(np.asarray(thetas, dtype=np.float64))
    Da, Db = a.tangents, b.tangents
    G = 0.5 * (_metric(Da) + _metric(Db))
    delta = b.theta - a.theta
    norm2 = float(delta @ G @ delta)
    d = thetas - a.theta  # (n, J + 1)
    s = np.clip(d @ G @ delta / norm2, 0.0, 1.0) if norm2 > 0 else np.zeros(len(d))
    perp = d - s[:, None] * delta
    Da_delta = np.tensordot(delta, Da, axes=1)
    Db_delta = np.tensordot(delta, Db, axes=1)
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    across = (1 - s)[:, None, None] * np.tensordot(perp, Da, axes=1)
    across += s[:, None, None] * np.tensordot(perp, Db, axes=1)
    H = (
        h00[:, None, None] * a.shape
        + h10[:, None, None] * Da_delta
        + h01[:, None, None] * b.shape
        + h11[:, None, None] * Db_delta
        + across
    )
    La = a.shape + np.tensordot(d, Da, axes=1)
    Lb = b.shape + np.tensordot(d - delta, Db, axes=1)
    L = (1 - s)[:, None, None] * La + s[:, None, None] * Lb
    c = float(np.linalg.norm(0.5 * (Db_delta - Da_delta), axis=1).max())
    ratio = np.einsum("ni,ij,nj->n", perp, G, perp) / norm2 if norm2 > 0 else np.zeros(len(d))
    jump = float(vertex_distance(b.shape - a.shape - 0.5 * (Da_delta + Db_delta), 0.0))
    return H, L, c * ratio + jump, ratio


def vertex_distance(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """max_i |x_i - y_i| over the vertices, per mesh of (n, V, 3)."""
    return np.sqrt(np.max(np.sum((x - y) ** 2, axis=-1), axis=-1))
