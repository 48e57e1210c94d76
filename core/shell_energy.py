r"""The discrete shell deformation energy W[s, t] = W_mem[s, t] + eta * W_bend[s, t].

s is the undeformed shape, t the deformed one, both (M, 3) on one `Topology`.

Membrane (per face f, undeformed area a_f, G_f = g_s(f)^{-1} g_t(f) with g the first fundamental form):
    W_mem = sum_f a_f * ( mu/2 tr G + lam/4 det G - (mu/2 + lam/4) log det G - mu - lam/4 )
Bending (per interior edge e with faces f, f', signed dihedral angle theta):
    W_bend = sum_e (theta_t(e) - theta_s(e))^2 * |e_s|^2 / (a_s(f) + a_s(f'))
(Heeren et al. 2018, eq. 8; the bending weight has no factor 3, as in GOAST, so `eta` equals GOAST's
`bendWeight`.)

Gradients come from JAX autodiff of the whole sum; Hessian blocks from per-element autodiff
(faces: 3 vertices, hinges: 4), scattered into a block pattern computed once per topology.
"""

from __future__ import annotations

from functools import cached_property, partial

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from .errors import ParameterError
from .sparsity import BlockPattern, element_block_indices
from .topology import Topology

jax.config.update("jax_enable_x64", True)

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
    s11, s12, s22 = _first_fundamental_form(xs)
    t11, t12, t22 = _first_fundamental_form(xt)
    det_s = s11 * s22 - s12 * s12
    det_t = t11 * t22 - t12 * t12
    trace = (s22 * t11 - 2.0 * s12 * t12 + s11 * t22) / det_s
    det = det_t / det_s
    area = 0.5 * jnp.sqrt(det_s)
    density = (
        0.5 * mu * trace + 0.25 * lam * det - (0.5 * mu + 0.25 * lam) * jnp.log(det) - mu - 0.25 * lam
    )
    return area * density


def dihedral_angle(x):
    """Signed dihedral angle at edge x0 -> x1 between faces (x0, x1, x2) and (x1, x0, x3).

    atan2 of (n0 x n1) . e / |e| and n0 . n1: robust near flat, no normalisation of the normals.
    """
    e = x[1] - x[0]
    n0 = jnp.cross(e, x[2] - x[0])
    n1 = jnp.cross(-e, x[3] - x[1])
    return jnp.arctan2(jnp.dot(jnp.cross(n0, n1), e) / jnp.linalg.norm(e), jnp.dot(n0, n1))


def bending_element(xs, xt):
    """(theta_t - theta_s)^2 |e_s|^2 / (a_s(f) + a_s(f')) for one hinge (4, 3)."""
    e = xs[1] - xs[0]
    area_sum = 0.5 * (
        jnp.linalg.norm(jnp.cross(e, xs[2] - xs[0])) + jnp.linalg.norm(jnp.cross(e, xs[3] - xs[0]))
    )
    delta = dihedral_angle(xt) - dihedral_angle(xs)
    return delta * delta * jnp.dot(e, e) / area_sum


# --- whole-mesh kernels (jitted once per array shape, shared by every ShellEnergy) --------------


def _energy_parts(s, t, faces, hinges, mu, lam):
    mem = jax.vmap(membrane_element, in_axes=(0, 0, None, None))(s[faces], t[faces], mu, lam)
    bend = jax.vmap(bending_element)(s[hinges], t[hinges])
    return jnp.sum(mem), jnp.sum(bend)


def _energy(s, t, faces, hinges, mu, lam, eta):
    mem, bend = _energy_parts(s, t, faces, hinges, mu, lam)
    return mem + eta * bend


_energy_parts_jit = jax.jit(_energy_parts)
_energy_jit = jax.jit(_energy)
_grad1_jit = jax.jit(jax.grad(_energy, argnums=0))
_grad2_jit = jax.jit(jax.grad(_energy, argnums=1))
_energy_batch_jit = jax.jit(
    jax.vmap(_energy, in_axes=(0, 0, None, None, None, None, None)),
)


def _element_blocks(fn, which, xs, xt):
    """Hessian blocks of an element energy fn(xs, xt), xs/xt (k, 3): dict name -> (k, k, 3, 3)."""
    out = {}
    if "11" in which:
        out["11"] = jax.hessian(fn, argnums=0)(xs, xt)
    if "22" in which:
        out["22"] = jax.hessian(fn, argnums=1)(xs, xt)
    if "12" in which:
        out["12"] = jax.jacfwd(jax.grad(fn, argnums=0), argnums=1)(xs, xt)
    # [p, i, q, j] -> [p, q, i, j]: 3x3 block (p, q)
    return {k: jnp.transpose(v, (0, 2, 1, 3)) for k, v in out.items()}


@partial(jax.jit, static_argnames=("which", "n_blocks"))
def _hessian_blocks(s, t, faces, hinges, face_idx, hinge_idx, mu, lam, eta, which, n_blocks):
    mem = partial(membrane_element, mu=mu, lam=lam)

    def bend(xs, xt):
        return eta * bending_element(xs, xt)

    fb = jax.vmap(partial(_element_blocks, mem, which))(s[faces], t[faces])
    hb = jax.vmap(partial(_element_blocks, bend, which))(s[hinges], t[hinges])
    result = []
    for name in which:
        vals = jnp.concatenate([fb[name].reshape(-1, 3, 3), hb[name].reshape(-1, 3, 3)])
        idx = jnp.concatenate([face_idx.ravel(), hinge_idx.ravel()])
        result.append(jax.ops.segment_sum(vals, idx, num_segments=n_blocks))
    return tuple(result)


class ShellEnergy:
    """W[s, t] of discrete shells on one topology, with exact derivatives.

    Parameters: mu, lam (membrane Lamé-type constants, > 0) and eta (bending weight, >= 0).
    Defaults mu = lam = 1, eta = 1e-3: the values of GOAST's examples and of the cactus test vectors.
    """

    def __init__(
        self,
        topology: Topology,
        mu: float = DEFAULT_MU,
        lam: float = DEFAULT_LAM,
        eta: float = DEFAULT_ETA,
    ):
        for name, value, lower in (("mu", mu, 0.0), ("lam", lam, 0.0)):
            if not np.isfinite(value) or value <= lower:
                raise ParameterError(f"{name} must be a finite number > 0, got {value}")
        if not np.isfinite(eta) or eta < 0:
            raise ParameterError(f"eta must be a finite number >= 0, got {eta}")
        self.topology = topology
        self.mu, self.lam, self.eta = float(mu), float(lam), float(eta)
        self._faces = jnp.asarray(topology.faces)
        self._hinges = jnp.asarray(topology.hinges)

    def __repr__(self) -> str:
        return (
            f"ShellEnergy(M={self.topology.n_vertices}, F={self.topology.n_faces}, "
            f"mu={self.mu}, lam={self.lam}, eta={self.eta})"
        )

    @property
    def params(self) -> dict:
        return {"mu": self.mu, "lam": self.lam, "eta": self.eta}

    # --- sparsity, computed once per topology ---

    @cached_property
    def pattern(self) -> BlockPattern:
        """Block pattern shared by all Hessian blocks: vertex pairs sharing a face or a hinge."""
        return BlockPattern.from_pairs(self.topology.vertex_pairs, self.topology.n_vertices)

    @cached_property
    def _scatter(self):
        return (
            jnp.asarray(element_block_indices(self.pattern, self.topology.faces)),
            jnp.asarray(element_block_indices(self.pattern, self.topology.hinges)),
        )

    # --- values and gradients ---

    def _args(self):
        return self._faces, self._hinges, self.mu, self.lam

    def energy(self, s, t) -> float:
        """W[s, t]."""
        return float(_energy_jit(jnp.asarray(s), jnp.asarray(t), *self._args(), self.eta))

    def energy_parts(self, s, t) -> tuple[float, float]:
        """(W_mem[s, t], eta * W_bend[s, t])."""
        mem, bend = _energy_parts_jit(jnp.asarray(s), jnp.asarray(t), *self._args())
        return float(mem), self.eta * float(bend)

    def energy_batch(self, S, T) -> np.ndarray:
        """W[S_i, T_i] for stacks S, T (n, M, 3), vectorised over pairs."""
        return np.asarray(_energy_batch_jit(jnp.asarray(S), jnp.asarray(T), *self._args(), self.eta))

    def grad1(self, s, t) -> np.ndarray:
        """W_,1[s, t]: derivative in the undeformed shape, (M, 3)."""
        return np.asarray(_grad1_jit(jnp.asarray(s), jnp.asarray(t), *self._args(), self.eta))

    def grad2(self, s, t) -> np.ndarray:
        """W_,2[s, t]: derivative in the deformed shape, (M, 3)."""
        return np.asarray(_grad2_jit(jnp.asarray(s), jnp.asarray(t), *self._args(), self.eta))

    # --- Hessians ---

    def hessian_blocks(self, s, t, which: tuple[str, ...] = ("11", "12", "22")) -> tuple:
        """Block values (P, 3, 3) on `pattern` of the requested second derivatives.

        "11" = W_,11 (both in s), "22" = W_,22 (both in t), "12" = W_,12 (row s, column t);
        W_,21 is the transpose of W_,12 (`pattern.transpose_data`).
        """
        face_idx, hinge_idx = self._scatter
        blocks = _hessian_blocks(
            jnp.asarray(s),
            jnp.asarray(t),
            *self._args()[:2],
            face_idx,
            hinge_idx,
            self.mu,
            self.lam,
            self.eta,
            which=tuple(which),
            n_blocks=self.pattern.n_blocks,
        )
        return tuple(np.asarray(b) for b in blocks)

    def hess11(self, s, t) -> sp.csr_matrix:
        """W_,11[s, t] as a (3M, 3M) sparse matrix, dofs ordered (x0, y0, z0, x1, ...)."""
        return self.pattern.to_csr(self.hessian_blocks(s, t, ("11",))[0])

    def hess22(self, s, t) -> sp.csr_matrix:
        """W_,22[s, t] as a (3M, 3M) sparse matrix."""
        return self.pattern.to_csr(self.hessian_blocks(s, t, ("22",))[0])

    def hess12(self, s, t) -> sp.csr_matrix:
        """W_,12[s, t]: rows = dofs of s, columns = dofs of t."""
        return self.pattern.to_csr(self.hessian_blocks(s, t, ("12",))[0])

    def hess21(self, s, t) -> sp.csr_matrix:
        """W_,21[s, t] = W_,12[s, t]^T: rows = dofs of t, columns = dofs of s."""
        data = self.hessian_blocks(s, t, ("12",))[0]
        return self.pattern.to_csr(self.pattern.transpose_data(data))
