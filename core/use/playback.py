r"""Playing a fitted sequence back as meshes, each frame warm-started from the one before.

Frame k of a sequence names the mesh rigid_k I(mean, q[alpha_k], 1 / rho_k) (`reconstruct_frame`).
Consecutive frames of a motion are close, so the Newton solves of one frame start well from the
last frame's solutions: the polyhedron point q[alpha_k] from q[alpha_{k-1}], and each node of
the rescaling's shooting path from its counterpart, where the path has as many steps. That gives
the same meshes as frame-by-frame reconstruction, to the solvers' tolerance, in less time
(measured, and what video rates need beyond it: docs/design.md).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np

from ..errors import ParameterError
from .key_frames import fitted_space, key_frame
from .projection import apply_rigid
from .projection_options import ProjectionOptions
from .sequence import FittedSequence


def decode_frames(
    model,
    sequence: FittedSequence,
    frames: Iterable[int] | None = None,
    level: str = "full",
    options: ProjectionOptions = ProjectionOptions(),
) -> Iterator[np.ndarray]:
    """The meshes of the sequence's `frames` (default: all, in order), each placed on its
    markers, as `reconstruct_frame(model, sequence, k, level)` gives them ('coarse': the coarse
    mesh; 'full': prolonged to the input resolution). A generator: frame k is solved when it is
    asked for, warm-started from the frame asked for before it."""
    space = fitted_space(model, sequence)
    if level not in ("coarse", "full"):
        raise ParameterError(f"level must be 'coarse' or 'full', got {level!r}")
    ks = range(sequence.frames) if frames is None else [int(k) for k in frames]
    for k in ks:
        if not 0 <= k < sequence.frames:
            raise ParameterError(f"frame {k} is out of range: the sequence has {sequence.frames}")
    return _decode(space, sequence, ks, level, options)


def _decode(space, sequence, ks, level, options) -> Iterator[np.ndarray]:
    warm = None
    for k in ks:
        key, warm = key_frame(space, sequence, k, options, warm, tangents=False)
        shape = key.shape if level == "coarse" else space.prolong(key.shape)
        yield apply_rigid(sequence.rigid[k], shape)
