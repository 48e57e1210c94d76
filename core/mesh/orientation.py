"""Which triangles a step turns over: the membrane energy cannot tell.

The membrane density depends on a face's first fundamental form alone, which is the same for a
triangle and its mirror image, so a Newton step can carry a face across zero area (through the
log-barrier of the energy, which only a continuous path would meet) and land on an inverted
triangle at a finite energy. A step is admissible when no face's normal turns by more than a
right angle: n_old . n_new > 0 for every face of every shape it moves.
"""

from __future__ import annotations

import numpy as np


def face_normals(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unnormalised normals (..., F, 3) of the shapes x (..., M, 3): (x1 - x0) x (x2 - x0)."""
    tri = np.asarray(x)[..., np.asarray(faces), :]
    return np.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])


def turned_faces(x_old: np.ndarray, x_new: np.ndarray, faces: np.ndarray) -> int:
    """How many faces (over all shapes of the stacks x_old, x_new (..., M, 3)) have a normal that
    turns by a right angle or more from x_old to x_new, or vanishes."""
    n_old, n_new = face_normals(x_old, faces), face_normals(x_new, faces)
    return int(np.count_nonzero(~(np.sum(n_old * n_new, axis=-1) > 0)))


def keeps_orientation(x: np.ndarray, x_new: np.ndarray, shape: tuple, faces: np.ndarray) -> bool:
    """Whether the step between the flat vectors x and x_new of shapes `shape` (..., M, 3) turns
    no face over: the `admissible` of the Newton objectives over shapes."""
    return turned_faces(np.reshape(x, shape), np.reshape(x_new, shape), faces) == 0
