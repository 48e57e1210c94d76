r"""Geodesics solved coarse to fine: on a groupwise-decimated mesh first, then at full resolution.

    a, b  --decimate_groupwise-->  a_c, b_c  --geodesic-->  s^c_1 .. s^c_{K-1}
          --Prolongation (details of a and b)-->  start s_1 .. s_{K-1}  --geodesic-->  the result

The coarse mesh has no slivers (the decimation's quality guards) and no faces far smaller than
the median (its small-face pass), and a coarse Newton step costs a fraction of a fine one, so the
large-scale motion of the path (limbs swinging, a body curling) is found there; the fine solve
then only settles the detail. Between far poses of the animal sets (many hinges folded over) a
fine solve from the blended start does not converge at all, and from the prolonged coarse path
it does or comes close (docs/design.md, "Coarse to fine for far poses"). The result is the full-resolution
minimiser, judged on its own residual: the coarse path is only its start.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..energy.deformation_energy import DeformationEnergy
from ..energy.shell_energy import shell_energy_for
from ..errors import ConvergenceError, ParameterError
from ..geodesics.geodesic import Geodesic, geodesic
from ..mesh.topology import check_vertices
from ..solvers.newton import NewtonOptions
from .decimation import Decimation, decimate_groupwise
from .prolongation import Prolongation

#: The Newton cap of each stage: between far animal poses the fine solve from the prolonged path
#: takes several hundred steps (docs/design.md, "Coarse to fine for far poses").
COARSE_TO_FINE_MAX_ITER = 1000


@dataclass
class MultiresolutionGeodesic:
    """The full-resolution `geodesic`, the `coarse` one it started from, the `decimation` between
    them and the `seconds` of each stage ('decimation', 'coarse', 'fine')."""

    geodesic: Geodesic
    coarse: Geodesic
    decimation: Decimation
    seconds: dict = field(default_factory=dict)


def multiresolution_geodesic(
    energy: DeformationEnergy,
    a: np.ndarray,
    b: np.ndarray,
    K: int = 4,
    coarse_vertices: int = 1000,
    init="rotation",
    options: NewtonOptions = NewtonOptions(max_iter=COARSE_TO_FINE_MAX_ITER),
    callback=None,
    cascade: bool = False,
    on_stage: Callable[[str], None] | None = None,
) -> MultiresolutionGeodesic:
    """The K-geodesic from a to b at full resolution, started from the K-geodesic between a and b
    decimated together to `coarse_vertices` (`decimate_groupwise`) and prolonged back
    (`Prolongation`, fitted on a and b). `energy` must be a `ShellEnergy`: the coarse one has its
    parameters on the coarse mesh. init and cascade apply to the coarse solve, options and
    callback to both; on_stage(name) is called as each stage starts ('decimation', 'coarse',
    'fine'). A solve that does not converge raises ConvergenceError naming the stage."""
    if int(coarse_vertices) != coarse_vertices or coarse_vertices < 4:
        raise ParameterError(f"coarse_vertices must be an integer >= 4, got {coarse_vertices}")
    params = getattr(energy, "params", None)
    if params is None:
        raise ParameterError("coarse to fine needs a ShellEnergy (its parameters on a new mesh)")
    topology = energy.topology
    ends = np.stack(
        [
            check_vertices(a, topology, name="start shape"),
            check_vertices(b, topology, name="end shape"),
        ]
    )
    stage = on_stage or (lambda name: None)
    seconds = {}
    stage("decimation")
    t0 = time.perf_counter()
    decimation = decimate_groupwise(ends, topology.faces, target_vertices=int(coarse_vertices))
    coarse_ends = decimation.restrict(ends)
    coarse_energy = shell_energy_for(decimation.faces, decimation.n_vertices, **params)
    seconds["decimation"] = time.perf_counter() - t0

    stage("coarse")
    t0 = time.perf_counter()
    try:
        coarse = geodesic(
            coarse_energy, *coarse_ends, K, init, options, callback=callback, cascade=cascade
        )
    except ConvergenceError as exc:
        raise ConvergenceError(
            f"the coarse geodesic ({decimation.n_vertices} vertices): {exc}", exc.report
        ) from exc
    seconds["coarse"] = time.perf_counter() - t0

    stage("fine")
    t0 = time.perf_counter()
    prolong = Prolongation.fit(decimation, ends)
    start = np.stack([prolong(x) for x in coarse.nodes[1:-1]])
    try:
        fine = geodesic(energy, ends[0], ends[1], K, start, options, callback=callback)
    except ConvergenceError as exc:
        raise ConvergenceError(
            f"the full-resolution geodesic from the prolonged coarse path: {exc}", exc.report
        ) from exc
    seconds["fine"] = time.perf_counter() - t0
    return MultiresolutionGeodesic(fine, coarse, decimation, seconds)
