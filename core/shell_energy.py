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

Gradients come from JAX autodiff of the whole sum; Hessian blocks from the chain rule through the
first fundamental forms (membrane) and the dihedral angle (bending), see `_kernels`, summed into a
block pattern computed once per topology.
"""

from __future__ import annotations

import hashlib
import threading
from functools import cached_property, partial

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from . import (
    _kernels,
    jax_config,  # noqa: F401  (float64 before any kernel is traced)
    kernel_cache,
)
from ._kernels import _angle_change, _membrane_density
from .errors import ParameterError
from .sparsity import Assembly, BlockPattern
from .topology import Topology

DEFAULT_MU = 1.0
DEFAULT_LAM = 1.0
DEFAULT_ETA = 1e-3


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


# --- whole-mesh kernels (jitted once per array shape, shared by every ShellEnergy) --------------
# The element math lives in `_kernels` (structure-of-arrays form); see there for the Hessian
# formulas. Element blocks are summed by the gather plan of `sparsity.Assembly`.

_energy_parts_jit = jax.jit(_kernels.energy_parts)
_energy_jit = jax.jit(_kernels.energy)
_grad1_jit = jax.jit(jax.grad(_kernels.energy, argnums=0))
_grad2_jit = jax.jit(jax.grad(_kernels.energy, argnums=1))
_energy_batch_jit = jax.jit(
    jax.vmap(_kernels.energy, in_axes=(0, 0, None, None, None, None, None)),
)


_grad2_batch_jit = jax.jit(
    jax.vmap(jax.grad(_kernels.energy, argnums=1), in_axes=(0, None, None, None, None, None, None)),
)
_energy_sum_jit = jax.jit(_kernels.energy_sum)
_grad2_sum_jit = jax.jit(jax.grad(_kernels.energy_sum, argnums=2))


def _assemble(contrib, groups, zero_row):
    """Grouped block sums (P, 9), in the grouped order of the `Assembly`."""
    if zero_row:
        contrib = jnp.concatenate([contrib, jnp.zeros((1, contrib.shape[1]), contrib.dtype)])
    return jnp.concatenate([contrib[g].sum(axis=1) for g in groups])


@partial(jax.jit, static_argnames=("which", "zero_row"))
def _hessian_values(s, t, faces, hinges, groups, gathers, mu, lam, eta, which, zero_row):
    """For each name in `which`: grouped block sums, reordered by the flat index in `gathers`."""
    contrib = _kernels.element_hessians(s, t, faces, hinges, mu, lam, eta, which)
    return tuple(
        _assemble(contrib[name], groups, zero_row).reshape(-1)[g]
        for name, g in zip(which, gathers, strict=True)
    )


@partial(jax.jit, static_argnames=("zero_row",))
def _hessian22_sum_values(S, weights, t, faces, hinges, groups, gather, mu, lam, eta, zero_row):
    """Block values of sum_i a_i W_,22[S_i, t], reordered by `gather`."""
    contrib = _kernels.element_hessian22_sum(S, weights, t, faces, hinges, mu, lam, eta)
    return _assemble(contrib, groups, zero_row).reshape(-1)[gather]


kernel_cache.register(_hessian_values)
kernel_cache.register(_hessian22_sum_values)


def _host(x) -> np.ndarray | jax.Array:
    """A kernel argument as float64: a host array goes to the jitted kernel as it is (jit's C++
    dispatch moves it; `jnp.asarray` first takes Python's device_put path, 0.2 ms an array)."""
    return x if isinstance(x, jax.Array) else np.asarray(x, dtype=np.float64)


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
    Defaults mu = lam = 1, eta = 1e-3: the values of GOAST's examples and of the cactus test vectors.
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
        self._faces = jnp.asarray(topology.faces)
        self._hinges = jnp.asarray(topology.hinges)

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

    # --- sparsity, computed once per topology ---

    @cached_property
    def pattern(self) -> BlockPattern:
        """Block pattern shared by all Hessian blocks: vertex pairs sharing a face or a hinge."""
        return BlockPattern.from_pairs(self.topology.vertex_pairs, self.topology.n_vertices)

    @cached_property
    def _assembly(self) -> Assembly:
        return Assembly.build(self.pattern, self.topology.faces, self.topology.hinges)

    @cached_property
    def _device_plan(self):
        """Gather indices (on device) from grouped block sums to: block data, CSR data, CSR of ^T."""
        a, pat = self._assembly, self.pattern
        n = 9 * pat.n_blocks
        perm = pat.csr_structure[0]
        # transposed block data: T.ravel()[9 b + 3 i + j] = B.ravel()[9 tp[b] + 3 j + i]
        flat = np.arange(n)
        b, i, j = flat // 9, (flat // 3) % 3, flat % 3
        transposed = 9 * pat.transpose_permutation[b] + 3 * j + i
        dtype = np.int32 if n < 2**31 else np.int64
        return {
            "groups": tuple(jnp.asarray(g) for g in a.groups),
            "blocks": jnp.asarray(a.value_index(flat).astype(dtype)),
            "csr": jnp.asarray(a.value_index(perm).astype(dtype)),
            "csr_t": jnp.asarray(a.value_index(transposed[perm]).astype(dtype)),
        }

    @cached_property
    def _kernel_signature(self) -> tuple:
        """What the Hessian kernels compile for: the shapes of this topology's plan."""
        groups = tuple(g.shape for g in self._device_plan["groups"])
        return (self.topology.n_vertices, self._faces.shape, self._hinges.shape, groups)

    def _hessian_values(self, s, t, which, layouts):
        plan = self._device_plan
        kernel_cache.use(_hessian_values, self._kernel_signature)
        return _hessian_values(
            _host(s),
            _host(t),
            self._faces,
            self._hinges,
            plan["groups"],
            tuple(plan[layout] for layout in layouts),
            self._mu,
            self._lam,
            self.eta,
            which=tuple(which),
            zero_row=self._assembly.needs_zero_row,
        )

    # --- values and gradients ---

    def _args(self):
        return self._faces, self._hinges, self._mu, self._lam

    def energy(self, s, t) -> float:
        """W[s, t]."""
        return float(_energy_jit(_host(s), _host(t), *self._args(), self.eta))

    def energy_parts(self, s, t) -> tuple[float, float]:
        """(W_mem[s, t], eta * W_bend[s, t])."""
        mem, bend = _energy_parts_jit(_host(s), _host(t), *self._args())
        return float(mem), self.eta * float(bend)

    def energy_batch(self, S, T) -> np.ndarray:
        """W[S_i, T_i] for stacks S, T (n, M, 3), vectorised over pairs."""
        return np.asarray(_energy_batch_jit(_host(S), _host(T), *self._args(), self.eta))

    def grad1(self, s, t) -> np.ndarray:
        """W_,1[s, t]: derivative in the undeformed shape, (M, 3)."""
        return np.asarray(_grad1_jit(_host(s), _host(t), *self._args(), self.eta))

    def grad2(self, s, t) -> np.ndarray:
        """W_,2[s, t]: derivative in the deformed shape, (M, 3)."""
        return np.asarray(_grad2_jit(_host(s), _host(t), *self._args(), self.eta))

    def grad2_batch(self, S, t) -> np.ndarray:
        """W_,2[S_i, t] for a stack S (n, M, 3) and one t, (n, M, 3), vectorised over i."""
        return np.asarray(_grad2_batch_jit(_host(S), _host(t), *self._args(), self.eta))

    # --- sums over many undeformed shapes (elastic averages) ---

    def energy_sum(self, S, t, weights) -> float:
        """sum_i a_i W[S_i, t] for S (n, M, 3), a = weights (n,)."""
        return float(_energy_sum_jit(_host(S), _host(weights), _host(t), *self._args(), self.eta))

    def grad2_sum(self, S, t, weights) -> np.ndarray:
        """sum_i a_i W_,2[S_i, t], (M, 3)."""
        return np.asarray(
            _grad2_sum_jit(_host(S), _host(weights), _host(t), *self._args(), self.eta)
        )

    def hessian22_sum_blocks(self, S, t, weights) -> np.ndarray:
        """Block values (P, 3, 3) of sum_i a_i W_,22[S_i, t]: one vertex chain rule for all i."""
        plan = self._device_plan
        kernel_cache.use(_hessian22_sum_values, self._kernel_signature)
        values = _hessian22_sum_values(
            _host(S),
            _host(weights),
            _host(t),
            self._faces,
            self._hinges,
            plan["groups"],
            plan["blocks"],
            self._mu,
            self._lam,
            self.eta,
            zero_row=self._assembly.needs_zero_row,
        )
        return np.asarray(values).reshape(-1, 3, 3)

    # --- Hessians ---

    def hessian_blocks(self, s, t, which: tuple[str, ...] = ("11", "12", "22")) -> tuple:
        """Block values (P, 3, 3) on `pattern` of the requested second derivatives.

        "11" = W_,11 (both in s), "22" = W_,22 (both in t), "12" = W_,12 (row s, column t);
        W_,21 is the transpose of W_,12 (`pattern.transpose_data`).
        """
        which = tuple(which)
        for name in which:
            if name not in ("11", "12", "22"):
                raise ValueError(f"unknown Hessian block {name!r}; use '11', '12' or '22'")
        values = self._hessian_values(s, t, which, ("blocks",) * len(which))
        return tuple(np.asarray(v).reshape(-1, 3, 3) for v in values)

    def _csr(self, s, t, name, layout="csr"):
        (values,) = self._hessian_values(s, t, (name,), (layout,))
        return self.pattern.csr_from_values(np.asarray(values))

    def hess11(self, s, t) -> sp.csr_matrix:
        """W_,11[s, t] as a (3M, 3M) sparse matrix, dofs ordered (x0, y0, z0, x1, ...)."""
        return self._csr(s, t, "11")

    def hess22(self, s, t) -> sp.csr_matrix:
        """W_,22[s, t] as a (3M, 3M) sparse matrix."""
        return self._csr(s, t, "22")

    def hess12(self, s, t) -> sp.csr_matrix:
        """W_,12[s, t]: rows = dofs of s, columns = dofs of t."""
        return self._csr(s, t, "12")

    def hess21(self, s, t) -> sp.csr_matrix:
        """W_,21[s, t] = W_,12[s, t]^T: rows = dofs of t, columns = dofs of s."""
        return self._csr(s, t, "12", "csr_t")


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
