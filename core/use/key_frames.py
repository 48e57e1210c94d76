r"""Keyframes of a playback: a frame decoded exactly, with the derivative of its mesh in its
model coordinates.

Frame k names X(theta_k) = I(mean, q[beta_k], t_k), theta = (beta, t) in R^{J + 1}, beta the
canonical coordinates of alpha (`polyhedron.py`) and t = 1 / min(rho, 1). At a keyframe the
Newton systems that defined X are differentiated (implicit functions):
    dq / dbeta        the polyhedron's tangents (its Hessian sum_k alpha_k W_,22[p_k, q])
    dX / dq, dX / dt  the rescaling path's tangents, node by node (`rescaling_tangents`)
so D = dX / dtheta (J + 1, m, 3) costs one symmetric and N unsymmetric sparse factorisations (N
the path's steps), with all J + 1 directions as right-hand sides. X is the coarse model-frame
mesh; prolongation and the frame's rigid motion are applied after.

X is piecewise smooth: N = ceil(t dist(mean, q) / step) changes along a motion, and X jumps
there by the discretisation's error of the path (about 1e-4 of the bounding-box diagonal on the
cactus model at N = 1..3, docs/design.md); D is the derivative of the path with the keyframe's N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SequenceError
from ..model.model_space import ModelSpace, as_model_space
from ..model.polyhedron import coordinates_from_alpha
from .projection_derivatives import rescaling_tangents
from .projection_options import ProjectionOptions
from .rescaling import rescale_path


@dataclass(frozen=True, eq=False)
class KeyFrame:
    """Frame `frame` decoded exactly: theta (J + 1,) = (beta, t), `shape` X(theta) (m, 3) (coarse,
    model frame), `tangents` dX / dtheta (J + 1, m, 3), `steps` the rescaling path's N."""

    frame: int
    theta: np.ndarray
    shape: np.ndarray
    tangents: np.ndarray | None
    steps: int


def fitted_space(model, sequence) -> ModelSpace:
    """The model's `ModelSpace`, after checking that `sequence` was fitted to it."""
    space = as_model_space(model)
    if sequence.model_id not in space.known_digests:
        raise SequenceError(
            f"the sequence was fitted to model {sequence.model_id[:12]}, not {space.digest[:12]}"
        )
    return space


def frame_theta(sequence, k: int) -> np.ndarray:
    """theta_k = (beta_k, 1 / min(rho_k, 1)) of frame k."""
    beta = coordinates_from_alpha(sequence.alpha[k])
    return np.r_[beta, 1.0 / min(float(sequence.rho[k]), 1.0)]


def key_frame(
    space,
    sequence,
    k: int,
    options: ProjectionOptions = ProjectionOptions(),
    warm: tuple | None = None,
    tangents: bool = True,
) -> tuple[KeyFrame, tuple]:
    """Frame k decoded exactly (`decode_frames`' solves, warm-started from `warm`, the (q, nodes)
    another keyframe returned) with its tangents (None without `tangents`); returns (the
    keyframe, its (q, nodes))."""
    poly, energy = space.coarse_polyhedron, space.coarse_energy
    q0, nodes0 = (None, None) if warm is None else warm
    theta = frame_theta(sequence, k)
    q, _ = poly.point(sequence.alpha[k], q0, options.newton)
    t = float(theta[-1])
    nodes = rescale_path(energy, poly.mean, q, t, space.rescale_step(options), options, nodes0)
    D = None
    if tangents:
        Tq = poly.tangents(theta[:-1], q)
        D = rescaling_tangents(energy, poly.mean, q, t, nodes, Tq, scale=True)
    key = KeyFrame(int(k), theta, nodes[-1], D, len(nodes) - 1)
    return key, (q, nodes)
