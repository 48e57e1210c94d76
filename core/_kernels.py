r"""Whole-mesh kernels of the discrete shell energy in structure-of-arrays form (private).

Every per-element quantity is written on tuples of (N,) arrays (one array per coordinate), so XLA
fuses the element math into a few loops over contiguous vectors instead of many small strided ops
on (N, k, 3) arrays.

Hessians use the structure of the energy instead of one big autodiff Hessian per element:

* membrane: a_s W(g_s^{-1} g_t) depends on the positions only through the six numbers of the two
  first fundamental forms g = (u.u, u.v, v.v) (u, v the edge vectors).  The 6x6 Hessian and the
  gradient of that scalar function (autodiff, cheap) give the 3x3 vertex blocks in closed form,
  D^T [sum_kl F_kl (dg_k)(dg_l)^T + sum_k f_k d^2 g_k] D, with d^2 g_k constant multiples of I_3.
* bending: eta (theta_t - theta_s)^2 w_s with w_s = |e_s|^2 / (a_s(f) + a_s(f')):
    W_,22 = 2 eta w_s (grad theta_t grad theta_t^T + delta Hess theta_t)
    W_,12 = 2 eta (delta grad w_s - w_s grad theta_s) grad theta_t^T
    W_,11 = autodiff Hessian of the s-only function eta (theta_t - theta(x_s))^2 w(x_s)
  with the dihedral angle's gradient and Hessian from autodiff of the 12-input angle.

Element blocks are summed into the block pattern by `sparsity.Assembly` (grouped gathers, no
scatter).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)


# --- small vector algebra on 3-tuples of arrays ---------------------------------------------------


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _gather(x, elements):
    """x (M, 3), elements (N, k) -> list over the k corners of 3-tuples of (N,) arrays."""
    xt = x.T
    return [tuple(xt[c][elements[:, i]] for c in range(3)) for i in range(elements.shape[1])]


# --- element functions (elementwise on arrays of any shape) --------------------------------------


def _fundamental_forms(x0, x1, x2):
    u = _sub(x1, x0)
    v = _sub(x2, x0)
    return u, v, (_dot(u, u), _dot(u, v), _dot(v, v))


def _membrane_density(gs, gt, mu, lam):
    """a_s * W_m(g_s^{-1} g_t) from the six numbers (s11, s12, s22), (t11, t12, t22)."""
    s11, s12, s22 = gs
    t11, t12, t22 = gt
    det_s = s11 * s22 - s12 * s12
    det_t = t11 * t22 - t12 * t12
    trace = (s22 * t11 - 2.0 * s12 * t12 + s11 * t22) / det_s
    det = det_t / det_s
    area = 0.5 * jnp.sqrt(det_s)
    density = (
        0.5 * mu * trace + 0.25 * lam * det - (0.5 * mu + 0.25 * lam) * jnp.log(det) - mu - 0.25 * lam
    )
    return area * density


def _theta(x0, x1, x2, x3):
    """Signed dihedral angle at edge x0 -> x1 (as `shell_energy.dihedral_angle`)."""
    e = _sub(x1, x0)
    n0 = _cross(e, _sub(x2, x0))
    n1 = _cross(_sub(x0, x1), _sub(x3, x1))
    return jnp.arctan2(_dot(_cross(n0, n1), e) / jnp.sqrt(_dot(e, e)), _dot(n0, n1))


def _bending_weight(x0, x1, x2, x3):
    """|e|^2 / (a(f) + a(f')) of the undeformed hinge."""
    e = _sub(x1, x0)
    c0 = _cross(e, _sub(x2, x0))
    c1 = _cross(e, _sub(x3, x0))
    area_sum = 0.5 * (jnp.sqrt(_dot(c0, c0)) + jnp.sqrt(_dot(c1, c1)))
    return _dot(e, e) / area_sum


def _corners(x):
    """(12,) vector (or (12, ...) array) -> the 4 corner 3-tuples."""
    return [(x[3 * i], x[3 * i + 1], x[3 * i + 2]) for i in range(4)]


def _theta_vec(x):
    return _theta(*_corners(x))


def _weight_vec(x):
    return _bending_weight(*_corners(x))


def _bend_s_vec(x, theta_t):
    d = theta_t - _theta_vec(x)
    return d * d * _weight_vec(x)


def _stack12(corners):
    return jnp.stack([c for corner in corners for c in corner])  # (12, N)


# --- energies -----------------------------------------------------------------------------------


def energy_parts(s, t, faces, hinges, mu, lam):
    fs = _gather(s, faces)
    ft = _gather(t, faces)
    _, _, gs = _fundamental_forms(*fs)
    _, _, gt = _fundamental_forms(*ft)
    mem = _membrane_density(gs, gt, mu, lam)
    hs = _gather(s, hinges)
    ht = _gather(t, hinges)
    d = _theta(*ht) - _theta(*hs)
    bend = d * d * _bending_weight(*hs)
    return jnp.sum(mem), jnp.sum(bend)


def energy(s, t, faces, hinges, mu, lam, eta):
    mem, bend = energy_parts(s, t, faces, hinges, mu, lam)
    return mem + eta * bend


# --- Hessian element blocks ----------------------------------------------------------------------


def _outer(a, b):
    return [[a[i] * b[j] for j in range(3)] for i in range(3)]


def _madd(*terms):
    """Sum of 3x3 nested-list blocks (None = zero)."""
    terms = [t for t in terms if t is not None]
    return [[sum(t[i][j] for t in terms) for j in range(3)] for i in range(3)]


def _scale(c, m):
    return [[c * m[i][j] for j in range(3)] for i in range(3)]


def _add_identity(m, c):
    return [[m[i][j] + c if i == j else m[i][j] for j in range(3)] for i in range(3)]


def _neg(m):
    return [[-m[i][j] for j in range(3)] for i in range(3)]


def _vec_comb(terms):
    """sum c * v over (c, v) pairs, v a 3-tuple."""
    return tuple(sum(c * v[k] for c, v in terms) for k in range(3))


def _edge_blocks(F, f, ua, va, ub, vb):
    """Hessian blocks in the edge vectors (u, v) of g_a x g_b for a scalar of g = (u.u, u.v, v.v).

    F (3, 3) nested: d^2 / dg_a dg_b; f (3,) or None: d / dg (identity terms, only for a == b).
    Returns H_uu, H_uv, H_vu, H_vv (3x3 nested lists), rows in side a, columns in side b.
    """
    # p_X[l] = sum_k F[k][l] d g^a_k / dX  (grad_u g = (2u, v, 0), grad_v g = (0, u, 2v))
    pu = [_vec_comb([(2.0 * F[0][l], ua), (F[1][l], va)]) for l in range(3)]
    pv = [_vec_comb([(F[1][l], ua), (2.0 * F[2][l], va)]) for l in range(3)]
    two_ub = tuple(2.0 * c for c in ub)
    two_vb = tuple(2.0 * c for c in vb)
    Huu = _madd(_outer(pu[0], two_ub), _outer(pu[1], vb))
    Huv = _madd(_outer(pu[1], ub), _outer(pu[2], two_vb))
    Hvu = _madd(_outer(pv[0], two_ub), _outer(pv[1], vb))
    Hvv = _madd(_outer(pv[1], ub), _outer(pv[2], two_vb))
    if f is not None:
        Huu = _add_identity(Huu, 2.0 * f[0])
        Huv = _add_identity(Huv, f[1])
        Hvu = _add_identity(Hvu, f[1])
        Hvv = _add_identity(Hvv, 2.0 * f[2])
    return Huu, Huv, Hvu, Hvv


def _vertex_blocks_face(Huu, Huv, Hvu, Hvv):
    """Edge-vector blocks -> 3x3 vertex blocks (x0 = -(u+v), x1 = u, x2 = v): list [p][q]."""
    r0u = _neg(_madd(Huu, Hvu))  # (0, 1)
    r0v = _neg(_madd(Huv, Hvv))  # (0, 2)
    ru0 = _neg(_madd(Huu, Huv))  # (1, 0)
    rv0 = _neg(_madd(Hvu, Hvv))  # (2, 0)
    r00 = _madd(Huu, Huv, Hvu, Hvv)
    return [[r00, r0u, r0v], [ru0, Huu, Huv], [rv0, Hvu, Hvv]]


def _stack_face_blocks(B):
    """[p][q] -> [i][j] nested (F,) -> (F, 9, 9): contribution rows (p, q), columns (i, j)."""
    rows = [jnp.stack([B[p][q][i][j] for i in range(3) for j in range(3)], axis=-1)
            for p in range(3) for q in range(3)]
    return jnp.stack(rows, axis=1)


def _hinge_blocks(H):
    """(12, 12, N) -> (N, 16, 9): [p, i, q, j] -> [n, (p, q), (i, j)]."""
    n = H.shape[-1]
    return jnp.transpose(H.reshape(4, 3, 4, 3, n), (4, 0, 2, 1, 3)).reshape(n, 16, 9)


def _membrane_derivs(gs, gt, mu, lam, which):
    """Gradient (6,) and Hessian (6, 6) of the membrane density in (g_s, g_t), as needed."""
    G = jnp.stack(list(gs) + list(gt))  # (6, F)

    def fun(g):
        return _membrane_density((g[0], g[1], g[2]), (g[3], g[4], g[5]), mu, lam)

    hess = jax.vmap(jax.hessian(fun), in_axes=1, out_axes=-1)(G)  # (6, 6, F)
    grad = jax.vmap(jax.grad(fun), in_axes=1, out_axes=-1)(G)  # (6, F)
    return grad, hess


def element_hessians(s, t, faces, hinges, mu, lam, eta, which):
    """dict name -> (contributions (F*9 + H*16, 9)) in the order of `sparsity.Assembly`."""
    fs = _gather(s, faces)
    ft = _gather(t, faces)
    us, vs, gs = _fundamental_forms(*fs)
    ut, vt, gt = _fundamental_forms(*ft)
    grad, hess = _membrane_derivs(gs, gt, mu, lam, which)

    def F(a, b):
        return [[hess[a + k, b + l] for l in range(3)] for k in range(3)]

    face = {}
    if "11" in which:
        face["11"] = _vertex_blocks_face(*_edge_blocks(F(0, 0), grad[0:3], us, vs, us, vs))
    if "22" in which:
        face["22"] = _vertex_blocks_face(*_edge_blocks(F(3, 3), grad[3:6], ut, vt, ut, vt))
    if "12" in which:
        face["12"] = _vertex_blocks_face(*_edge_blocks(F(0, 3), None, us, vs, ut, vt))

    Xs = _stack12(_gather(s, hinges))
    Xt = _stack12(_gather(t, hinges))
    vmap_last = partial(jax.vmap, in_axes=-1, out_axes=-1)
    theta_t = _theta_vec(Xt)
    hinge = {}
    if "22" in which or "12" in which:
        gth_t = vmap_last(jax.grad(_theta_vec))(Xt)  # (12, H)
    if "22" in which or "12" in which:
        theta_s = _theta_vec(Xs)
        w = _weight_vec(Xs)
        delta = theta_t - theta_s
    if "22" in which:
        hth_t = vmap_last(jax.hessian(_theta_vec))(Xt)  # (12, 12, H)
        c = 2.0 * eta * w
        hinge["22"] = c * (gth_t[:, None] * gth_t[None, :] + delta * hth_t)
    if "12" in which:
        gw = vmap_last(jax.grad(_weight_vec))(Xs)
        gth_s = vmap_last(jax.grad(_theta_vec))(Xs)
        row = 2.0 * eta * (delta * gw - w * gth_s)
        hinge["12"] = row[:, None] * gth_t[None, :]
    if "11" in which:
        h = jax.vmap(jax.hessian(_bend_s_vec), in_axes=(-1, -1), out_axes=-1)(Xs, theta_t)
        hinge["11"] = eta * h

    out = {}
    for name in which:
        fb = _stack_face_blocks(face[name]).reshape(-1, 9)
        hb = _hinge_blocks(hinge[name]).reshape(-1, 9)
        out[name] = jnp.concatenate([fb, hb])
    return out
