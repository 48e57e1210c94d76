r"""Element math of the discrete shell energy in structure-of-arrays form (private).

The functions take the gathered corners of C elements, S and T (3, k, C) (coordinate, corner,
element), and return per-element values; `element_kernels` jits them for fixed chunk sizes.
Every per-element quantity is written on tuples of (C,) arrays (one array per coordinate), so XLA
fuses the element math into a few loops over contiguous vectors instead of many small strided ops
on (C, k, 3) arrays. Gradients are closed-form (membrane through the first fundamental forms,
bending through grad theta and grad w) and combined on stacked (3k, C) arrays.

Hessians use the structure of the energy instead of one big autodiff Hessian per element:

* membrane: a_s W(g_s^{-1} g_t) depends on the positions only through the six numbers of the two
  first fundamental forms g = (u.u, u.v, v.v) (u, v the edge vectors).  The 6x6 Hessian and the
  gradient of that scalar function (autodiff, cheap) give the 3x3 vertex blocks in closed form,
  D^T [sum_kl F_kl (dg_k)(dg_l)^T + sum_k f_k d^2 g_k] D, with d^2 g_k constant multiples of I_3.
* bending: eta delta^2 w_s, delta = theta_t - theta_s wrapped into [-pi, pi] (`_angle_change`), with w_s = |e_s|^2 / (a_s(f) + a_s(f')):
    W_,22 = 2 eta w_s (grad theta_t grad theta_t^T + delta Hess theta_t)
    W_,12 = 2 eta (delta grad w_s - w_s grad theta_s) grad theta_t^T
    W_,11 = Jacobian of the closed-form s-gradient eta (delta^2 grad w_s - 2 delta w_s grad theta_s)
  with closed-form gradients of theta and w, and Hessians as one JVP per coordinate of them.

Shared intermediates are materialised with optimization_barrier (XLA CPU otherwise duplicates
their producers into the many output fusions), and the 144 per-hinge entries are stacked in two
levels (a single 144-operand minor-axis concatenate is several times slower).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import jax_config  # noqa: F401  (float64 before any kernel is traced)

# --- small vector algebra on 3-tuples of arrays ---------------------------------------------------


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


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
        0.5 * mu * trace
        + 0.25 * lam * det
        - (0.5 * mu + 0.25 * lam) * jnp.log(det)
        - mu
        - 0.25 * lam
    )
    return area * density


def _theta(x0, x1, x2, x3):
    """Signed dihedral angle at edge x0 -> x1 (as `shell_energy.dihedral_angle`)."""
    e = _sub(x1, x0)
    n0 = _cross(e, _sub(x2, x0))
    n1 = _cross(_sub(x0, x1), _sub(x3, x1))
    return jnp.arctan2(_dot(_cross(n0, n1), e) / jnp.sqrt(_dot(e, e)), _dot(n0, n1))


def _angle_change(theta_t, theta_s):
    """theta_t - theta_s wrapped into [-pi, pi]: the change of a dihedral angle by the shorter way
    round. The signed angle has its branch cut at +-pi, so a hinge folded close to flat-back (near
    +-pi) that crosses the cut between two shapes would otherwise count a change of nearly 2 pi,
    and the energy would jump where an iterate crosses it. The wrap's offset is piecewise constant,
    so the derivatives are those of theta_t - theta_s."""
    d = theta_t - theta_s
    return d - (2.0 * jnp.pi) * jax.lax.stop_gradient(jnp.round(d / (2.0 * jnp.pi)))


def _bending_weight(x0, x1, x2, x3):
    """|e|^2 / (a(f) + a(f')) of the undeformed hinge."""
    e = _sub(x1, x0)
    c0 = _cross(e, _sub(x2, x0))
    c1 = _cross(e, _sub(x3, x0))
    area_sum = 0.5 * (jnp.sqrt(_dot(c0, c0)) + jnp.sqrt(_dot(c1, c1)))
    return _dot(e, e) / area_sum


def _corners12(x):
    return [(x[3 * i], x[3 * i + 1], x[3 * i + 2]) for i in range(4)]


def _flat12(corners):
    return [c for corner in corners for c in corner]


def _theta_flat(*x):
    return _theta(*_corners12(x))


def _elementwise_derivs(fun, args, n_vars, *, hessian=True):
    """Per-element gradient (and Hessian) of an elementwise scalar function.

    fun(*args) -> (N,), args (N,) arrays, the first `n_vars` of them the variables (the rest held
    constant). Returns grad (list of n_vars arrays) and H (nested lists, H[i][j] = d2 f / dx_i dx_j;
    columns j from one JVP each, the lower triangle aliased to the upper). Every derivative is a
    whole-array elementwise expression: no vmap over small vectors, no pad/concatenate of
    cotangents, which XLA turns into many slow small ops.
    """
    variables, consts = tuple(args[:n_vars]), tuple(args[n_vars:])

    def grad_fn(*xs):
        return jax.grad(lambda *v: jnp.sum(fun(*v, *consts)), argnums=tuple(range(n_vars)))(*xs)

    grad = list(grad_fn(*variables))
    if not hessian:
        return grad, None
    H = [[None] * n_vars for _ in range(n_vars)]
    for j in range(n_vars):

        def column(xj, j=j):
            return grad_fn(*variables[:j], xj, *variables[j + 1 :])

        _, col = jax.jvp(column, (variables[j],), (jnp.ones_like(variables[j]),))
        for i in range(j + 1):
            H[i][j] = col[i]
            H[j][i] = col[i]
    return grad, H


def _theta_grad(x0, x1, x2, x3):
    """Closed-form gradient of `_theta` in (x0, x1, x2, x3): flat list of 12 arrays.

    d theta/d x2 = -|e| n0 / |n0|^2, d theta/d x3 = -|e| n1 / |n1|^2 (n0 = e x (x2 - x0),
    n1 = (x3 - x0) x e), d theta/d x1 = -(t2 d/dx2 + t3 d/dx3) with t_k = (x_k - x0).e / |e|^2,
    and d/dx0 = -(d/dx1 + d/dx2 + d/dx3).
    """
    e = _sub(x1, x0)
    d2 = _sub(x2, x0)
    d3 = _sub(x3, x0)
    n0 = _cross(e, d2)
    n1 = _cross(d3, e)
    ee = _dot(e, e)
    le = jnp.sqrt(ee)
    c2 = -le / _dot(n0, n0)
    c3 = -le / _dot(n1, n1)
    g2 = tuple(c2 * c for c in n0)
    g3 = tuple(c3 * c for c in n1)
    t2 = _dot(d2, e) / ee
    t3 = _dot(d3, e) / ee
    g1 = tuple(-(t2 * a + t3 * b) for a, b in zip(g2, g3, strict=True))
    g0 = tuple(-(a + b + c) for a, b, c in zip(g1, g2, g3, strict=True))
    return [*g0, *g1, *g2, *g3]


def _weight_and_grad(x0, x1, x2, x3):
    """`_bending_weight` and its closed-form gradient (flat list of 12 arrays)."""
    e = _sub(x1, x0)
    d2 = _sub(x2, x0)
    d3 = _sub(x3, x0)
    m0 = _cross(e, d2)
    m1 = _cross(e, d3)
    l0 = jnp.sqrt(_dot(m0, m0))
    l1 = jnp.sqrt(_dot(m1, m1))
    area = 0.5 * (l0 + l1)
    ee = _dot(e, e)
    w = ee / area
    # d|e x d|: in e: d x m^, in d: m^ x e  (m^ = m / |m|)
    h0 = tuple(c / l0 for c in m0)
    h1 = tuple(c / l1 for c in m1)
    a_e = _vec_comb([(1.0, _cross(d2, h0)), (1.0, _cross(d3, h1))])  # d(2 area)/de
    a_2 = _cross(h0, e)
    a_3 = _cross(h1, e)
    cw = -0.5 * w / area  # dw = 2 e/area de - w/area d(area), d(area) = 0.5 d(2 area)
    g_e = tuple(2.0 * c / area + cw * a for c, a in zip(e, a_e, strict=True))
    g2 = tuple(cw * a for a in a_2)
    g3 = tuple(cw * a for a in a_3)
    g0 = tuple(-(a + b + c) for a, b, c in zip(g_e, g2, g3, strict=True))
    return w, [*g0, *g_e, *g2, *g3]


def _barrier(tree):
    return jax.lax.optimization_barrier(tree)


def _jacobian_columns(fn, x):
    """J[i][j] = d fn(x)_i / d x_j, fn elementwise from 12 arrays to 12 (one JVP per column)."""
    J = [[None] * len(x) for _ in range(len(x))]
    for j in range(len(x)):

        def fj(xj, j=j):
            return fn(*x[:j], xj, *x[j + 1 :])

        _, col = jax.jvp(fj, (x[j],), (jnp.ones_like(x[j]),))
        for i in range(len(col)):
            J[i][j] = col[i]
    return J


# --- element energies on gathered corners ---------------------------------------------------------


def corners(X):
    """X (3, k, C): coordinate, corner, element -> the k corners as 3-tuples of (C,) arrays."""
    return [(X[0, i], X[1, i], X[2, i]) for i in range(X.shape[1])]


def _as_soa(flat12):
    """12 (C,) arrays in corner-major order (x0, y0, z0, x1, ...) -> (12, C), one array (later
    arithmetic on it is one fusion; on the 12 arrays apiece XLA recomputes the shared terms in
    each output's fusion)."""
    return jnp.stack(flat12)


def _soa_layout(G):
    """(3k, C) corner-major rows -> (3, k, C), the layout of `corners`."""
    return G.reshape(-1, 3, G.shape[-1]).transpose(1, 0, 2)


def face_energy(S, T, mu, lam):
    """Membrane energy of each face, S and T (3, 3, C) its undeformed and deformed corners."""
    _, _, gs = _fundamental_forms(*corners(S))
    _, _, gt = _fundamental_forms(*corners(T))
    return _membrane_density(gs, gt, mu, lam)


def hinge_energy(S, T):
    """Bending energy (without eta) of each hinge, S and T (3, 4, C) its corners."""
    hs = corners(S)
    d = _angle_change(_theta(*corners(T)), _theta(*hs))
    return d * d * _bending_weight(*hs)


def _membrane_derivs(gs, gt, mu, lam, *, hessian=True):
    """Derivatives of the membrane density in its six numbers (g_s, g_t): grad (6,) and, with
    `hessian`, the 6x6 second derivatives (nested lists of per-face arrays)."""
    return _elementwise_derivs(
        lambda s11, s12, s22, t11, t12, t22: _membrane_density(
            (s11, s12, s22), (t11, t12, t22), mu, lam
        ),
        list(gs) + list(gt),
        6,
        hessian=hessian,
    )


def _face_gradient(X, f):
    """Corner gradient (3, 3, C) of a function of g = (u.u, u.v, v.v), f its derivatives in g:
    d/du = 2 f0 u + f1 v, d/dv = f1 u + 2 f2 v, and x0 = -(u + v) takes minus their sum."""
    u, v, _ = _fundamental_forms(*corners(X))
    U, V = jnp.stack(u), jnp.stack(v)  # (3, C): coordinates by row
    du = 2.0 * f[0] * U + f[1] * V
    dv = f[1] * U + 2.0 * f[2] * V
    return jnp.stack([-(du + dv), du, dv], axis=1)


def face_gradient(S, T, mu, lam, wrt):
    """d/dS (wrt 0) or d/dT (wrt 1) of each face's membrane energy, (3, 3, C)."""
    _, _, gs = _fundamental_forms(*corners(S))
    _, _, gt = _fundamental_forms(*corners(T))
    grad, _ = _membrane_derivs(gs, gt, mu, lam, hessian=False)
    return _face_gradient(S, grad[0:3]) if wrt == 0 else _face_gradient(T, grad[3:6])


def hinge_gradient(S, T, wrt):
    """d/dS (wrt 0) or d/dT (wrt 1) of each hinge's bending energy delta^2 w_s, (3, 4, C):
    d/dT = 2 delta w_s grad theta_t, d/dS = delta^2 grad w_s - 2 delta w_s grad theta_s."""
    hs, ht = corners(S), corners(T)
    delta = _angle_change(_theta(*ht), _theta(*hs))
    if wrt == 1:
        G = (2.0 * delta * _bending_weight(*hs)) * _as_soa(_theta_grad(*ht))
    else:
        w, gw = _weight_and_grad(*hs)
        G = (delta * delta) * _as_soa(gw) - (2.0 * delta * w) * _as_soa(_theta_grad(*hs))
    return _soa_layout(G)


# --- Hessian element blocks ----------------------------------------------------------------------


def _outer(a, b):
    return [[a[i] * b[j] for j in range(3)] for i in range(3)]


def _madd(*terms):
    """Sum of 3x3 nested-list blocks (None = zero)."""
    terms = [t for t in terms if t is not None]
    return [[sum(t[i][j] for t in terms) for j in range(3)] for i in range(3)]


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
    """[p][q] -> [i][j] nested (C,) -> (C, 81): per face the blocks (p, q), each row-major (i, j)."""
    n = B[0][0][0][0].shape[0]
    # nested stacks: one concatenate with 81 operands on the minor axis is many times slower on CPU
    pairs = [
        jnp.stack([B[p][q][i][j] for i in range(3) for j in range(3)], axis=-1)
        for p in range(3)
        for q in range(3)
    ]
    return jnp.stack(pairs, axis=1).reshape(n, 81)


def _stack_hinge_blocks(H):
    """12 x 12 nested (C,) [3p + i][3q + j] -> (C, 144): per hinge the blocks (p, q), each (i, j)."""
    n = H[0][0].shape[0]
    pairs = [
        jnp.stack([H[3 * p + i][3 * q + j] for i in range(3) for j in range(3)], axis=-1)
        for p in range(4)
        for q in range(4)
    ]
    return jnp.stack(pairs, axis=1).reshape(n, 144)


def _membrane_derivs_in_gt(gs, gt, mu, lam):
    """d/dg_t and d^2/dg_t^2 of the membrane density (per face): grad (3,), hess (3, 3) nested."""
    return _elementwise_derivs(
        lambda t11, t12, t22, s11, s12, s22: _membrane_density(
            (s11, s12, s22), (t11, t12, t22), mu, lam
        ),
        list(gt) + list(gs),
        3,
    )


# --- face Hessian blocks (C, 81) --------------------------------------------------------------------


def face_hessian(S, T, mu, lam, name):
    """W_,11 ("11") or W_,12 ("12", rows in s, columns in t) blocks of each face's membrane term."""
    us, vs, gs = _fundamental_forms(*corners(S))
    ut, vt, gt = _fundamental_forms(*corners(T))
    grad, hess = _membrane_derivs(gs, gt, mu, lam)
    # Materialise shared intermediates: otherwise XLA fuses (duplicates) their whole producer
    # expressions into each of the many output fusions.
    grad, hess, us, vs, ut, vt = _barrier((grad, hess, us, vs, ut, vt))

    def F(a, b):
        return [[hess[a + k][b + l] for l in range(3)] for k in range(3)]

    if name == "11":
        blocks = _edge_blocks(F(0, 0), grad[0:3], us, vs, us, vs)
    else:
        blocks = _edge_blocks(F(0, 3), None, us, vs, ut, vt)
    return _stack_face_blocks(_vertex_blocks_face(*blocks))


def face_terms22(S, T, mu, lam):
    """(9, C): d W_m / dg_t (3 numbers) and d^2 W_m / dg_t^2 (upper triangle, 6) of each face.

    W_,22 is linear in these (`face_blocks22`), so a weighted sum over undeformed shapes sums them."""
    _, _, gs = _fundamental_forms(*corners(S))
    _, _, gt = _fundamental_forms(*corners(T))
    grad, hess = _membrane_derivs_in_gt(gs, gt, mu, lam)
    upper = [hess[i][j] for i in range(3) for j in range(i, 3)]
    return jnp.stack([*grad, *upper])


def face_blocks22(T, terms):
    """W_,22 blocks (C, 81) of each face from its deformed corners and `face_terms22`."""
    ut, vt, _ = _fundamental_forms(*corners(T))
    c = terms
    grad = [c[0], c[1], c[2]]
    u = {(0, 0): c[3], (0, 1): c[4], (0, 2): c[5], (1, 1): c[6], (1, 2): c[7], (2, 2): c[8]}
    hess = [[u[min(i, j), max(i, j)] for j in range(3)] for i in range(3)]
    grad, hess, ut, vt = _barrier((grad, hess, ut, vt))
    return _stack_face_blocks(_vertex_blocks_face(*_edge_blocks(hess, grad, ut, vt, ut, vt)))


# --- hinge Hessian blocks (C, 144) -------------------------------------------------------------------


def hinge_hessian(S, T, eta, name):
    """W_,11 ("11") or W_,12 ("12") blocks of each hinge's bending term eta delta^2 w_s:
    W_,12 = 2 eta (delta grad w_s - w_s grad theta_s) grad theta_t^T, W_,11 the Jacobian of the
    closed-form s-gradient eta (delta^2 grad w_s - 2 delta w_s grad theta_s)."""
    xs = _flat12(corners(S))
    if name == "12":
        xt = _flat12(corners(T))
        delta = _angle_change(_theta_flat(*xt), _theta_flat(*xs))
        w, gw = _weight_and_grad(*_corners12(xs))
        gth_t = _theta_grad(*_corners12(xt))
        gth_s = _theta_grad(*_corners12(xs))
        w, gw, delta, gth_t, gth_s = _barrier((w, gw, delta, gth_t, gth_s))
        row = _barrier([2.0 * eta * (delta * gw[i] - w * gth_s[i]) for i in range(12)])
        return _stack_hinge_blocks([[row[i] * gth_t[j] for j in range(12)] for i in range(12)])
    theta_t = _theta(*corners(T))

    def grad_s(*x):
        c = _corners12(x)
        d = _angle_change(theta_t, _theta(*c))
        w_, gw_ = _weight_and_grad(*c)
        gth = _theta_grad(*c)
        return [eta * (d * d * a - 2.0 * d * w_ * b) for a, b in zip(gw_, gth, strict=True)]

    return _stack_hinge_blocks(_barrier(_jacobian_columns(grad_s, xs)))


def hinge_terms22(S, T):
    """(2, C): w_s and w_s wrap(theta_t - theta_s) of each hinge; W_,22 is linear in them."""
    hs = corners(S)
    w = _bending_weight(*hs)
    return jnp.stack([w, w * _angle_change(_theta(*corners(T)), _theta(*hs))])


def hinge_blocks22(T, terms, eta):
    """W_,22 blocks (C, 144): 2 eta [w grad theta_t grad theta_t^T + w delta Hess theta_t]."""
    xt = _flat12(corners(T))
    gth_t = _theta_grad(*_corners12(xt))
    c = 2.0 * eta * terms[0]
    cd = 2.0 * eta * terms[1]
    c, cd, gth_t = _barrier((c, cd, gth_t))
    hth_t = _barrier(_jacobian_columns(lambda *x: _theta_grad(*_corners12(x)), xt))
    return _stack_hinge_blocks(
        [[c * gth_t[i] * gth_t[j] + cd * hth_t[i][j] for j in range(12)] for i in range(12)]
    )
