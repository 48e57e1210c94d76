r"""A model ready for use: its energies, polyhedra and resolution maps, built once and cached.

Projection, reconstruction, editing and fitting all need the model's shell energy on the coarse
mesh (where the model is solved), sometimes on the input (fine) mesh, the coarse -> fine
prolongation and the polyhedron of its variations (`polyhedron.py`). Building these costs a
topology analysis and a block pattern per mesh; a `ModelSpace` holds them, so a server keeps one
per loaded model.

The submanifold M^J (eq. 16) is the polyhedron C^J extended by geodesic extrapolation from the
mean: a point is named by canonical weights alpha (2J, see `polyhedron.py`) and a scale rho in
(0, 1]: P = I(mean, q[alpha], 1 / rho).
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
import scipy.sparse as sp

from ..energy.shell_energy import ShellEnergy
from ..errors import MeshError
from ..mesh.topology import Topology, check_vertices
from ..multiresolution.decimation import Decimation
from ..multiresolution.prolongation import Prolongation
from .build import model_decimation, model_prolongation
from .model import ShapeModel
from .polyhedron import Polyhedron


def _corners(variations: np.ndarray, reflections: np.ndarray) -> np.ndarray:
    """(2J, m, 3) in `polyhedron.corner_order`: p_-J..p_-1, p_1..p_J."""
    return np.concatenate([reflections[::-1], variations])


class ModelSpace:
    """A `ShapeModel` with its solvers' fixed parts cached (see the module docstring)."""

    def __init__(self, model: ShapeModel):
        if model.J < 1:
            raise MeshError("the model has no principal variations (J = 0): nothing to project on")
        self.model = model

    @property
    def J(self) -> int:
        return self.model.J

    @cached_property
    def digest(self) -> str:
        """The model's content digest (`model_file.model_digest`): its id in files and servers."""
        from .model_file import model_digest

        return model_digest(self.model)

    @cached_property
    def known_digests(self) -> frozenset[str]:
        """`digest` and the digest earlier releases gave the model (`earlier_model_digest`): the
        ids a sequence fitted to this model may carry."""
        from .model_file import earlier_model_digest

        return frozenset((self.digest, earlier_model_digest(self.model)))

    @cached_property
    def coarse_topology(self) -> Topology:
        return Topology.from_faces(self.model.coarse_faces, self.model.coarse_vertices)

    @cached_property
    def fine_topology(self) -> Topology:
        return Topology.from_faces(self.model.faces, self.model.vertices)

    @cached_property
    def coarse_energy(self) -> ShellEnergy:
        return ShellEnergy(self.coarse_topology, **self.model.energy_params)

    @cached_property
    def fine_energy(self) -> ShellEnergy:
        return ShellEnergy(self.fine_topology, **self.model.energy_params)

    @cached_property
    def decimation(self) -> Decimation:
        return model_decimation(self.model)

    @cached_property
    def prolongation(self) -> Prolongation:
        return model_prolongation(self.model)

    @cached_property
    def linear_prolongation(self) -> sp.csr_matrix:
        """(M, m) sparse: the prolongation without its detail offsets (a kept vertex is itself, a
        removed one its attachment point, barycentric on a coarse face)."""
        m, pro = self.model, self.prolongation
        kept, removed = m.kept, pro.removed
        rows = np.r_[kept, np.repeat(removed, 3)]
        cols = np.r_[np.arange(kept.size), m.coarse_faces[pro.face].ravel()]
        vals = np.r_[np.ones(kept.size), pro.bary.ravel()]
        return sp.csr_matrix((vals, (rows, cols)), shape=(m.vertices, m.coarse_vertices))

    @property
    def is_multiresolution(self) -> bool:
        return self.model.coarse_vertices != self.model.vertices

    @cached_property
    def coarse_polyhedron(self) -> Polyhedron:
        m = self.model
        return Polyhedron(
            self.coarse_energy,
            m.mean_coarse,
            _corners(m.variations_coarse, m.reflections_coarse),
        )

    @cached_property
    def fine_polyhedron(self) -> Polyhedron:
        m = self.model
        return Polyhedron(self.fine_energy, m.mean, _corners(m.variations, m.reflections))

    @cached_property
    def corner_distances(self) -> np.ndarray:
        """sqrt W[mean, p_k] for the 2J corners on the coarse mesh (the scale of C^J)."""
        poly = self.coarse_polyhedron
        mean = np.broadcast_to(poly.mean, poly.corners.shape)
        return np.sqrt(np.maximum(self.coarse_energy.energy_batch(mean, poly.corners), 0.0))

    def rescale_step(self, options) -> float:
        """Longest rescaling step (sqrt(W) units): options.max_step times the model's scale."""
        return options.max_step * float(self.corner_distances.max())

    def check_fine(self, vertices, name: str = "mesh") -> np.ndarray:
        """A shape at the input resolution (M, 3), validated against the model's topology."""
        return check_vertices(vertices, self.fine_topology, name=name)

    def restrict(self, fine: np.ndarray) -> np.ndarray:
        """The coarse version (m, 3) of a fine shape: its kept vertices."""
        return self.decimation.restrict(fine[None])[0]

    def prolong(self, coarse: np.ndarray) -> np.ndarray:
        return self.prolongation(coarse)


def as_model_space(model) -> ModelSpace:
    """A `ModelSpace` for a `ShapeModel` (built here) or the space itself."""
    return model if isinstance(model, ModelSpace) else ModelSpace(model)
