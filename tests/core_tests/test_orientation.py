"""Steps that turn a triangle over: detected per face, and refused by the Newton solvers."""

from __future__ import annotations

import numpy as np
from conftest import random_closed_mesh
from scipy.spatial.transform import Rotation
from shellpga.core import NewtonOptions, ShellEnergy
from shellpga.core.geodesics.elastic_average import ElasticAverageObjective
from shellpga.core.geodesics.path_energy import PathObjective
from shellpga.core.mesh.orientation import face_normals, turned_faces
from shellpga.core.solvers.newton import newton_minimize
from test_geodesic import _Rosenbrock


def _vertex_through_its_face(x, faces, f=0):
    """x with the first corner of face f moved through the opposite edge (the face turned over),
    and the face's index."""
    tri = x[faces[f]]
    mid = 0.5 * (tri[1] + tri[2])
    y = np.array(x)
    y[faces[f][0]] = mid + 0.2 * (mid - tri[0])
    return y


def test_small_rigid_motions_and_small_steps_turn_nothing():
    """A face turns by the angle of a rotation: under a right angle, nothing counts."""
    x, topology = random_closed_mesh(seed=3)
    rng = np.random.default_rng(0)
    R = Rotation.from_rotvec([0.0, 1.4, 0.3]).as_matrix()
    assert turned_faces(x, x, topology.faces) == 0
    assert turned_faces(x, x @ R.T + rng.normal(size=3), topology.faces) == 0
    assert turned_faces(x, x + 0.01 * rng.normal(size=x.shape), topology.faces) == 0


def test_a_vertex_moved_through_its_face_turns_it():
    x, topology = random_closed_mesh(seed=3)
    y = _vertex_through_its_face(x, topology.faces)
    turned = np.sum(face_normals(x, topology.faces) * face_normals(y, topology.faces), 1) <= 0
    assert turned[0] and turned_faces(x, y, topology.faces) == np.count_nonzero(turned)
    # stacks of shapes count every shape's faces
    assert turned_faces(np.stack([x, x]), np.stack([x, y]), topology.faces) == turned.sum()
    collapsed = np.array(x)
    collapsed[topology.faces[0][0]] = x[topology.faces[0][1]]  # zero area: no orientation left
    assert turned_faces(x, collapsed, topology.faces) >= 1


def test_shape_objectives_refuse_a_step_that_turns_a_face():
    x, topology = random_closed_mesh(seed=3)
    energy = ShellEnergy(topology)
    y = _vertex_through_its_face(x, topology.faces)
    path = PathObjective(energy, x, x + 0.05, 3)
    inner = np.stack([x, x]).ravel()
    assert path.admissible(inner, inner + 1e-3)
    assert not path.admissible(inner, np.stack([x, y]).ravel())
    average = ElasticAverageObjective(energy, undeformed=[(1.0, x)])
    assert average.admissible(x.ravel(), x.ravel() + 1e-3)
    assert not average.admissible(x.ravel(), y.ravel())


class _ShortSteps(_Rosenbrock):
    """Rosenbrock's valley with steps longer than `limit` inadmissible; records the steps."""

    limit = 0.3

    def __init__(self):
        self.refused, self.taken = 0, []

    def admissible(self, x, x_new):
        length = float(np.linalg.norm(x_new - x))
        if length > self.limit:
            self.refused += 1
            return False
        self.taken.append(length)
        return True


def test_newton_never_takes_an_inadmissible_step():
    """From (-1.2, 1): Newton's first trial step is longer than 0.3; with such steps
    inadmissible it still reaches (1, 1), and no step it takes is longer."""
    objective = _ShortSteps()
    x, report = newton_minimize(
        objective,
        np.array([-1.2, 1.0]),
        np.zeros(0, dtype=np.int64),
        NewtonOptions(tol=1e-10, max_iter=200),
    )
    assert report.converged and np.abs(x - 1.0).max() < 1e-8
    assert objective.refused > 0 and max(objective.taken) <= _ShortSteps.limit
