r"""A built PGA shape model: everything later stages (projection, editing, fitting, serving) need.

Two resolutions: the model is solved on a coarse mesh whose vertices are a subset of the input's
(coarse vertex c is input vertex `kept[c]`), and mean and variations are prolonged to the input
(fine) resolution. Without decimation the two coincide and `kept` is the identity.

Arrays (float64 unless said; n shapes, M fine and m coarse vertices, J modes):
  faces            (F, 3) int64    fine connectivity
  coarse_faces     (Fc, 3) int64   coarse connectivity (indices into the coarse vertices)
  kept             (m,) int64      fine vertex id of every coarse vertex
  inputs           (n, M, 3)       the training shapes, as given
  weights          (n,)            the Fréchet-mean weights (sum 1)
  arms             (n, K+1, m, 3)  the coarse spider: arm i runs from input i (node 0) to the mean (K)
  mean             (M, 3)          the mean, prolonged
  gram             (n, n)          the approximate Gram matrix (eq. 11 centred, or the vertex one)
  eigenvalues      (n,)            descending, clipped at 0
  eigenvectors     (n, n)          orthonormal columns
  variations_coarse, reflections_coarse  (J, m, 3)   p_j and p_-j on the coarse mesh
  variations, reflections                (J, M, 3)   the same, prolonged
  prolongation     dict[str, ndarray]   the prolongation operator's data (`Prolongation.to_arrays`)
Metadata: energy parameters (mu, lam, eta), K, a name, and build statistics (JSON-serialisable).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Version of the `.spga` layout written by `save_model`; `load_model` reads only this one.
FORMAT_VERSION = 1


@dataclass(eq=False)
class ShapeModel:
    faces: np.ndarray
    coarse_faces: np.ndarray
    kept: np.ndarray
    energy_params: dict
    K: int
    inputs: np.ndarray
    weights: np.ndarray
    arms: np.ndarray
    mean: np.ndarray
    gram: np.ndarray
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    variations_coarse: np.ndarray
    reflections_coarse: np.ndarray
    variations: np.ndarray
    reflections: np.ndarray
    prolongation: dict = field(default_factory=dict)
    name: str = "model"
    stats: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of training shapes."""
        return int(self.inputs.shape[0])

    @property
    def J(self) -> int:
        """Number of principal variations (the model has 2J variations with the reflections)."""
        return int(self.variations.shape[0])

    @property
    def vertices(self) -> int:
        """Vertex count M at the input (fine) resolution."""
        return int(self.inputs.shape[1])

    @property
    def coarse_vertices(self) -> int:
        """Vertex count m of the coarse mesh the model is solved on."""
        return int(self.kept.shape[0])

    @property
    def mean_coarse(self) -> np.ndarray:
        """The mean on the coarse mesh (the spider's centre)."""
        return self.arms[0, -1]

    @property
    def compactness(self) -> np.ndarray:
        """Fraction of the variance captured by the first j modes, j = 1..n."""
        from ..statistics.pga import (
            Spectrum,  # pga pulls in the solvers; the model itself needs only numpy
        )

        return Spectrum(self.eigenvalues, self.eigenvectors).compactness


def truncated(model: ShapeModel, J: int) -> ShapeModel:
    """The model with its first J principal variations only (1 <= J <= model.J): the first
    modes do not depend on how many are kept, so one build serves every smaller J."""
    import dataclasses

    if int(J) != J or not 1 <= J <= model.J:
        from ..errors import ParameterError

        raise ParameterError(f"J must be an integer in [1, {model.J}], got {J}")
    return dataclasses.replace(
        model,
        variations_coarse=model.variations_coarse[:J],
        reflections_coarse=model.reflections_coarse[:J],
        variations=model.variations[:J],
        reflections=model.reflections[:J],
        name=f"{model.name}-J{J}",
    )
