r"""The discrete shell deformation energy W[s, t] = W_mem[s, t] + eta * W_bend[s, t].

s is the undeformed shape, t the deformed one, both (M, 3) on one `Topology`.

Membrane (per face f, undeformed area a_f, G_f = g_s(f)^{-1} g_t(f) with g the first fundamental form):
    W_mem = sum_f a_f * ( mu/2 tr G + lam/4 det G - (mu/2 + lam/4) log det G - mu - lam/4 )
Bending (per interior edge e with faces f, f', signed dihedral angle theta):
    W_bend = sum_e (theta_t(e) - theta_s(e))^2 * |e_s|^2 / (a_s(f) + a_s(f'))
with the angle change taken the shorter way round, in [-pi, pi] (a hinge folded nearly flat-back
may cross the atan2 branch cut at +-pi between two shapes without bending by 2 pi).
(Heeren et al. 2018, eq. 8; the bending weight has no factor 3, as in GOAST, so `eta` equals GOAST's
`bendWeight`.)

Gradients and Hessian blocks come from element kernels compiled once for fixed chunks of faces
and hinges (`element_kernels`; closed-form gradients, Hessians by the chain rule through the first
fundamental forms and the dihedral angle, see `_kernels`), summed into vertices and into a block
pattern by sparse matrices built once per topology (`sparsity.ElementScatter`).
"""

from __future__ import annotations

import hashlib
import threading
from functools import cached_property

import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from .. import jax_config  # noqa: F401  (float64 before any kernel is traced)
from ..errors import ParameterError
from ..mesh.topology import Topology
from ._kernels import _angle_change, _membrane_density
from .element_kernels import HEAVY_CHUNKS, ElementChunks
from .sparsity import BlockPattern, ElementScatter

DEFAULT_MU = 1.0
DEFAULT_LAM = 1.0
DEFAULT_ETA = 1e-3

#: element kinds: faces carry the membrane term, hinges the bending term
KINDS = ("face", "hinge")


# --- per-element energies -------------------------------------------------------------------------


def _first_fundamental_form(x):
    """(g11, g12, g22) of a triangle x (3, 3) in the basis of its edges x1 - x0, x2 - x0."""
    e1 = x[1] - x[0]
    e2 = x[2] - x[0]
    return jnp.dot(e1, e1), jnp.dot(e1, e2), jnp.dot(e2, e2)


def membrane_element(xs, xt, mu, lam):
    """a_s * W_m(g_s^{-1} g_t) for one face; +inf as the deformed triangle degenerates."""
    return _membrane_density(_first_fundamental_form(xs), _first_fundamental_form(xt), mu, lam)


def dihedral_angle(x):
    """Signed dihedral angle at edge x0 -> x1 between faces (x0, x1, x2) and (x1, x0, x3).

    atan2 of (n0 x n1) . e / |e| and n0 . n1: robust near flat, no normalisation of the normals.
    """
    e = x[1] - x[0]
    n0 = jnp.cross(e, x[2] - x[0])
    n1 = jnp.cross(-e, x[3] - x[1])
    return jnp.arctan2(jnp.dot(jnp.cross(n0, n1), e) / jnp.linalg.norm(e), jnp.dot(n0, n1))


def bending_element(xs, xt):
    """wrap(theta_t - theta_s)^2 |e_s|^2 / (a_s(f) + a_s(f')) for one hinge (4, 3)."""
    e = xs[1] - xs[0]
    area_sum = 0.5 * (
        jnp.linalg.norm(jnp.cross(e, xs[2] - xs[0])) + jnp.linalg.norm(jnp.cross(e, xs[3] - xs[0]))
    )
    delta = _angle_change(dihedral_angle(xt), dihedral_angle(xs))
    return delta * delta * jnp.dot(e, e) / area_sum


def _coordinates(x) -> np.ndarray:
    """A shape (M, 3), or a stack of shapes (n, M, 3), as one (3, n M) float64 array: the
    kernels' layout (coordinates by row, shape after shape)."""
    return np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 3).T)


class ShellEnergy:
    """W[s, t] of discrete shells on one topology, with exact derivatives.

    Parameters: mu, lam (membrane Lamé-type constants, > 0), eta (bending weight, >= 0) and
    length_scale (> 0): the unit of length the shapes are measured in. The membrane term is an
    area and the bending term has no units, so W changes its balance with the shapes' units;
    with length_scale L the energy is that of the shapes measured in units of L,
        W_L[s, t] = W[s / L, t / L] = W_mem[s, t] / L^2 + eta W_bend[s, t],
    and W_L[c s, c t] with L -> c L equals W_L[s, t]. `reference_length` gives an L that moves
    with the shapes (the entry points use it, so results do not depend on the mesh's units);
    L = 1 is GOAST's convention, the shapes' own units, and the default here.
    Defaults mu = lam = 1, eta = 1e-3: the values of GOAST's examples and of its test vectors.
    """

    def __init__(
        self,
        topology: Topology,
        mu: float = DEFAULT_MU,
        lam: float = DEFAULT_LAM,
        eta: float = DEFAULT_ETA,
        length_scale: float = 1.0,
    ):
        for name, value, lower in (("mu", mu, 0.0), ("lam", lam, 0.0)):
            if not np.isfinite(value) or value <= lower:
                raise ParameterError(f"{name} must be a finite number > 0, got {value}")
        if not np.isfinite(eta) or eta < 0:
            raise ParameterError(f"eta must be a finite number >= 0, got {eta}")
        if not (np.isfinite(length_scale) and length_scale > 0):
            raise ParameterError(f"length_scale must be a finite number > 0, got {length_scale}")
        self.topology = topology
        self.mu, self.lam, self.eta = float(mu), float(lam), float(eta)
        self.length_scale = float(length_scale)
        # W_mem is linear in (mu, lam) and scales with area: the unit enters as mu / L^2, lam / L^2
        self._mu, self._lam = self.mu / self.length_scale**2, self.lam / self.length_scale**2

    def __repr__(self) -> str:
        return (
            f"ShellEnergy(M={self.topology.n_vertices}, F={self.topology.n_faces}, "
            f"mu={self.mu}, lam={self.lam}, eta={self.eta}, length_scale={self.length_scale})"
        )

    @property
    def params(self) -> dict:
        return {"mu": self.mu, "lam": self.lam, "eta": self.eta, "length_scale": self.length_scale}

    def __reduce__(self):
        """Pickled as faces, vertex count and parameters (what an executor task carries to a
        worker); unpickled through `shell_energy_for`, one instance per process and topology."""
        t = self.topology
        return shell_energy_for, (
            t.faces,
            t.n_vertices,
            self.mu,
            self.lam,
            self.eta,
            self.length_scale,
        )

    # --- sparsity, chunks and the sums of element values, computed once per topology ---

    @cached_property
    def pattern(self) -> BlockPattern:
        """Block pattern shared by all Hessian blocks: vertex pairs sharing a face or a hinge."""
        return BlockPattern.from_pairs(self.topology.vertex_pairs, self.topology.n_vertices)

    def _chunks(self, kind: str, n_shapes: int = 1) -> ElementChunks:
        """This topology's faces or hinges in kernel chunks; for n_shapes > 1 those of n shapes
        stacked (shape i's vertices offset by i M), to run a kernel on all of them at once."""
        key = (kind, n_shapes)
        chunks = self._chunk_cache.get(key)
        if chunks is None:
            e = self.topology.faces if kind == "face" else self.topology.hinges
            if n_shapes > 1:
                offsets = self.topology.n_vertices * np.arange(n_shapes)
                e = (e[None] + offsets[:, None, None]).reshape(-1, e.shape[1])
            chunks = self._chunk_cache.setdefault(key, ElementChunks(kind, e))
        return chunks

    @cached_property
    def _chunk_cache(self) -> dict:
        return {}

    @cached_property
    def _scatter(self) -> dict[str, ElementScatter]:
        out = {}
        for kind in KINDS:
            chunks = self._chunks(kind)
            out[kind] = ElementScatter(self.pattern, chunks.elements, chunks.spans(HEAVY_CHUNKS))
        return out

    def _params(self, kind: str, name: str) -> tuple:
        if kind == "face":
            return (self._mu, self._lam)
        return (self.eta,) if name in ("hessian11", "hessian12", "blocks22") else ()

    def _weight(self, kind: str) -> float:
        """The factor of a kind's energy, gradients and terms (eta for bending)."""
        return 1.0 if kind == "face" else self.eta

    def _per_kind(self, name, x, y, n_shapes=1) -> dict:
        """{kind: per-element outputs (..., N) of kernel `name` on the pairs (x, y) (shapes or
        stacks of n_shapes), without padding; None for a kind the topology has no element of}.
        The shapes are put in the kernels' layout once, for both kinds."""
        coordinates = (_coordinates(x), _coordinates(y))
        out = {}
        for kind in KINDS:
            chunks = self._chunks(kind, n_shapes)
            out[kind] = None
            if chunks.n_elements:
                outputs = chunks.run(name, coordinates, params=self._params(kind, name))
                out[kind] = chunks.trimmed(name, outputs)
        return out

    # --- values and gradients ---

    def energy(self, s, t) -> float:
        """W[s, t]."""
        mem, bend = self.energy_parts(s, t)
        return mem + bend

    def energy_parts(self, s, t) -> tuple[float, float]:
        """(W_mem[s, t], eta * W_bend[s, t])."""
        e = self._per_kind("energy", s, t)
        parts = [0.0 if e[k] is None else self._weight(k) * float(np.sum(e[k])) for k in KINDS]
        return parts[0], parts[1]

    def _batch_energies(self, S, T) -> np.ndarray:
        """W[S_i, T_i] (n,) for stacks S, T (n, M, 3)."""
        n = S.shape[0]
        total = np.zeros(n)
        for kind, e in self._per_kind("energy", S, T, n).items():
            if e is not None:
                total += self._weight(kind) * e.reshape(n, -1).sum(axis=1)
        return total

    def energy_batch(self, S, T) -> np.ndarray:
        """W[S_i, T_i] for stacks S, T (n, M, 3), vectorised over pairs."""
        return self._batch_energies(np.asarray(S, dtype=np.float64), T)

    def _vertex_sum(self, per_kind: dict) -> np.ndarray:
        """The (M, 3) gradient from each kind's corner gradients (3, k, N)."""
        out = np.zeros((self.topology.n_vertices, 3))
        for kind, g in per_kind.items():
            if g is not None:
                out += self._weight(kind) * self._scatter[kind].vertex_sum(g)
        return out

    def grad1(self, s, t) -> np.ndarray:
        """W_,1[s, t]: derivative in the undeformed shape, (M, 3)."""
        return self._vertex_sum(self._per_kind("grad_s", s, t))

    def grad2(self, s, t) -> np.ndarray:
        """W_,2[s, t]: derivative in the deformed shape, (M, 3)."""
        return self._vertex_sum(self._per_kind("grad_t", s, t))

    def grad2_batch(self, S, t) -> np.ndarray:
        """W_,2[S_i, t] for a stack S (n, M, 3) and one t, (n, M, 3), vectorised over i."""
        S = np.asarray(S, dtype=np.float64)
        out = np.zeros(S.shape)
        per_kind = self._per_kind("grad_t", S, np.broadcast_to(t, S.shape), S.shape[0])
        for kind, g in per_kind.items():
            if g is not None:
                out += self._weight(kind) * self._scatter[kind].vertex_sums(g)
        return out

    # --- sums over many undeformed shapes (elastic averages) ---

    def energy_sum(self, S, t, weights) -> float:
        """sum_i a_i W[S_i, t] for S (n, M, 3), a = weights (n,)."""
        S = np.asarray(S, dtype=np.float64)
        return float(np.asarray(weights) @ self._batch_energies(S, np.broadcast_to(t, S.shape)))

    def _weighted(self, name, S, t, weights) -> dict:
        """{kind: sum_i a_i of kernel `name`'s per-element outputs (..., N) on (S_i, t)}."""
        n = S.shape[0]
        a = np.asarray(weights, dtype=np.float64)
        out = {}
        for kind, v in self._per_kind(name, S, np.broadcast_to(t, S.shape), n).items():
            stacked = None if v is None else v.reshape(v.shape[:-1] + (n, -1))
            out[kind] = None if v is None else np.tensordot(stacked, a, axes=([-2], [0]))
        return out

    def grad2_sum(self, S, t, weights) -> np.ndarray:
        """sum_i a_i W_,2[S_i, t], (M, 3)."""
        return self._vertex_sum(self._weighted("grad_t", np.asarray(S, np.float64), t, weights))

    def _blocks22(self, t, terms: dict) -> np.ndarray:
        """Pattern block values (P, 9) of W_,22 at t from each kind's (summed) terms22."""
        total = np.zeros((self.pattern.n_blocks, 9))
        coordinates = (_coordinates(t),)
        for kind in KINDS:
            if terms[kind] is not None:
                out = self._chunks(kind).run(
                    "blocks22",
                    coordinates,
                    per_element=(terms[kind],),
                    params=self._params(kind, "blocks22"),
                )
                total += self._scatter[kind].block_sum(out)
        return total

    def hessian22_sum_blocks(self, S, t, weights) -> np.ndarray:
        """Block values (P, 3, 3) of sum_i a_i W_,22[S_i, t].

        W_,22 is linear in a few per-element numbers of the undeformed shape (`_kernels`'
        face_terms22, hinge_terms22): they are summed over i, and the chain rule to the vertices
        runs once."""
        terms = self._weighted("terms22", np.asarray(S, dtype=np.float64), t, weights)
        return self._blocks22(t, terms).reshape(-1, 3, 3)

    # --- Hessians ---

    def _block_values(self, s, t, name) -> np.ndarray:
        """Pattern block values (P, 9) of W_,11, W_,12 or W_,22 at (s, t)."""
        if name == "22":
            return self._blocks22(t, self._per_kind("terms22", s, t))
        kernel = "hessian" + name
        coordinates = (_coordinates(s), _coordinates(t))
        total = np.zeros((self.pattern.n_blocks, 9))
        for kind in KINDS:
            chunks = self._chunks(kind)
            if chunks.n_elements:
                out = chunks.run(kernel, coordinates, params=self._params(kind, kernel))
                total += self._scatter[kind].block_sum(out)
        return total

    def hessian_blocks(self, s, t, which: tuple[str, ...] = ("11", "12", "22")) -> tuple:
        """Block values (P, 3, 3) on `pattern` of the requested second derivatives.

        "11" = W_,11 (both in s), "22" = W_,22 (both in t), "12" = W_,12 (row s, column t);
        W_,21 is the transpose of W_,12 (`pattern.transpose_data`).
        """
        which = tuple(which)
        for name in which:
            if name not in ("11", "12", "22"):
                raise ValueError(f"unknown Hessian block {name!r}; use '11', '12' or '22'")
        return tuple(self._block_values(s, t, name).reshape(-1, 3, 3) for name in which)

    def hess11(self, s, t) -> sp.csr_matrix:
        """W_,11[s, t] as a (3M, 3M) sparse matrix, dofs ordered (x0, y0, z0, x1, ...)."""
        return self.pattern.to_csr(self._block_values(s, t, "11"))

    def hess22(self, s, t) -> sp.csr_matrix:
        """W_,22[s, t] as a (3M, 3M) sparse matrix."""
        return self.pattern.to_csr(self._block_values(s, t, "22"))

    def hess12(self, s, t) -> sp.csr_matrix:
        """W_,12[s, t]: rows = dofs of s, columns = dofs of t."""
        return self.pattern.to_csr(self._block_values(s, t, "12"))

    def hess21(self, s, t) -> sp.csr_matrix:
        """W_,21[s, t] = W_,12[s, t]^T: rows = dofs of t, columns = dofs of s."""
        blocks = self._block_values(s, t, "12").reshape(-1, 3, 3)
        return self.pattern.to_csr(self.pattern.transpose_data(blocks))


def reference_length(x: np.ndarray, faces: np.ndarray) -> float:
    """sqrt(total area) of the shape x (M, 3) on `faces` (F, 3), or sqrt of the mean total area
    of the shapes x (n, M, 3): a length unit that moves with the shapes under scaling and stays
    fixed under rigid motions and bending (isometries), so every pose of one object gets about
    the same unit, and the unit of a set does not depend on its order. Raises ParameterError for
    a shape with no area."""
    x = np.asarray(x, dtype=np.float64)
    stack = x.reshape((-1,) + x.shape[-2:])
    tri = stack[:, np.asarray(faces)]
    cross = np.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])
    totals = 0.5 * np.sum(np.linalg.norm(cross, axis=-1), axis=-1)
    if not np.all(np.isfinite(totals) & (totals > 0)):
        bad = int(np.flatnonzero(~(np.isfinite(totals) & (totals > 0)))[0])
        raise ParameterError(f"shape {bad} has no finite positive area (got {totals[bad]})")
    return float(np.sqrt(np.mean(totals)))


# --- one instance per process and topology (executor workers) ------------------------------------

#: ShellEnergy instances of this process by (faces digest, vertex count, mu, lam, eta, unit).
_INSTANCES: dict[tuple, ShellEnergy] = {}
_INSTANCES_LOCK = threading.Lock()
_MAX_INSTANCES = 8


def shell_energy_for(
    faces,
    n_vertices: int,
    mu: float = DEFAULT_MU,
    lam: float = DEFAULT_LAM,
    eta: float = DEFAULT_ETA,
    length_scale: float = 1.0,
) -> ShellEnergy:
    """The process's `ShellEnergy` on (faces, n_vertices) with these parameters.

    Built once (topology checked, sparsity plans made on first use) and reused, so a worker that
    receives the energy with every round's tasks does the per-topology work once; the jitted
    kernels are module-level and compile once per array shape in a process anyway.
    """
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    digest = hashlib.sha256(faces.tobytes()).hexdigest()
    key = (
        digest,
        faces.shape,
        int(n_vertices),
        float(mu),
        float(lam),
        float(eta),
        float(length_scale),
    )
    with _INSTANCES_LOCK:
        energy = _INSTANCES.get(key)
        if energy is None:
            energy = ShellEnergy(
                Topology.from_faces(faces, n_vertices),
                mu=mu,
                lam=lam,
                eta=eta,
                length_scale=length_scale,
            )
            if len(_INSTANCES) >= _MAX_INSTANCES:
                _INSTANCES.pop(next(iter(_INSTANCES)))
            _INSTANCES[key] = energy
        return energy
