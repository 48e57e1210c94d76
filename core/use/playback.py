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

from ..errors import ParameterError, SequenceError
from ..model.model_space import as_model_space
from .projection import apply_rigid
from .projection_options import ProjectionOptions
from .rescaling import rescale_path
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
    space = as_model_space(model)
    if sequence.model_id not in space.known_digests:
        raise SequenceError(
            f"the sequence was fitted to model {sequence.model_id[:12]}, not {space.digest[:12]}"
        )
    if level not in ("coarse", "full"):
        raise ParameterError(f"level must be 'coarse' or 'full', got {level!r}")
    ks = range(sequence.frames) if frames is None else [int(k) for k in frames]
    for k in ks:
        if not 0 <= k < sequence.frames:
            raise ParameterError(f"frame {k} is out of range: the sequence has {sequence.frames}")
    return _decode(space, sequence, ks, level, options)


def _decode(space, sequence, ks, level, options) -> Iterator[np.ndarray]:
    poly, energy = space.coarse_polyhedron, space.coarse_energy
    step = space.rescale_step(options)
    q = nodes = None
    for k in ks:
        rho = min(float(sequence.rho[k]), 1.0)
        q, _ = poly.point(sequence.alpha[k], q, options.newton)
        nodes = rescale_path(energy, poly.mean, q, 1.0 / rho, step, options, warm=nodes)
        shape = nodes[-1] if level == "coarse" else space.prolong(nodes[-1])
        yield apply_rigid(sequence.rigid[k], shape)
