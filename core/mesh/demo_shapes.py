"""Demo shapes the project makes itself: a family of bent and twisted tubes on one connectivity.

Used by the README's first command and the server's demo model; no third-party mesh is shipped.
"""

from __future__ import annotations

import numpy as np

#: (n_around, n_along) of every demo tube (192 vertices): the CLI demo and the server's demo model
#: share one mesh size, so a machine compiles its kernels once.
DEMO_GRID = (12, 16)
#: (bend, twist) of the server's demo model's five tubes (and of the tests' tube model).
DEMO_TUBES = ((0.0, 0.0), (1.0, 0.4), (0.5, -0.3), (1.4, -0.2), (0.3, 0.6))


def tube_faces(n_around: int, n_along: int) -> np.ndarray:
    """Faces of an open tube grid, (2 n_around (n_along - 1), 3), consistently oriented outwards."""
    faces = []
    for i in range(n_along - 1):
        for j in range(n_around):
            a = i * n_around + j
            b = i * n_around + (j + 1) % n_around
            c, d = a + n_around, b + n_around
            faces += [(a, b, d), (a, d, c)]
    return np.asarray(faces, dtype=np.int64)


def tube_vertices(
    n_around: int = 16,
    n_along: int = 24,
    length: float = 4.0,
    radius: float = 0.5,
    bend: float = 0.0,
    twist: float = 0.0,
) -> np.ndarray:
    """Tube around a circular-arc centreline of `length`, bent by the angle `bend` (radians) in the
    x-z plane and twisted by `twist` radians from end to end: (n_along * n_around, 3)."""
    u = np.linspace(0.0, length, n_along)
    v = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    if abs(bend) < 1e-9:
        centre = np.stack([u, 0 * u, 0 * u], 1)
        tangent = np.tile([1.0, 0.0, 0.0], (n_along, 1))
    else:
        k = bend / length
        centre = np.stack([np.sin(k * u) / k, 0 * u, (1 - np.cos(k * u)) / k], 1)
        tangent = np.stack([np.cos(k * u), 0 * u, np.sin(k * u)], 1)
    binormal = np.tile([0.0, 1.0, 0.0], (n_along, 1))
    normal = np.cross(binormal, tangent)
    phase = v[None, :] + twist * (u / length)[:, None]
    ring = np.cos(phase)[..., None] * normal[:, None] + np.sin(phase)[..., None] * binormal[:, None]
    return (centre[:, None, :] + radius * ring).reshape(-1, 3)


def demo_tubes(
    n: int = 8, n_around: int = DEMO_GRID[0], n_along: int = DEMO_GRID[1], seed: int = 0
):
    """n tubes with bends in [0, pi/2] and twists in [-pi/4, pi/4]: ((n, M, 3), faces)."""
    rng = np.random.default_rng(seed)
    bends = np.linspace(0.0, np.pi / 2, n)
    twists = rng.uniform(-np.pi / 4, np.pi / 4, n)
    shapes = np.stack(
        [
            tube_vertices(n_around, n_along, bend=b, twist=t)
            for b, t in zip(bends, twists, strict=True)
        ]
    )
    return shapes, tube_faces(n_around, n_along)
