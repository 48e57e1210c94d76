r"""Whole-mesh kernels of the discrete shell energy in structure-of-arrays form (private).

Every per-element quantity is written on tuples of (N,) arrays (one array per coordinate), so XLA
fuses the element math into a few loops over contiguous vectors instead of many small strided ops
on (N, k, 3) arrays.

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

Element blocks are summed into the block pattern by `sparsity.Assembly` (grouped gathers, no
scatter).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import jax_config  # noqa: F401  (float64 before any kernel is traced)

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


def _weight_flat(*x):
    return _bending_weight(*_corners12(x))


def _bend_s_flat(*args):
    *x, theta_t = args
    d = _angle_change(theta_t, _theta(*_corners12(x)))
    return d * d * _bending_weight(*_corners12(x))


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


# --- energies -----------------------------------------------------------------------------------


def energy_parts(s, t, faces, hinges, mu, lam):
    fs = _gather(s, faces)
    ft = _gather(t, faces)
    _, _, gs = _fundamental_forms(*fs)
    _, _, gt = _fundamental_forms(*ft)
    mem = _membrane_density(gs, gt, mu, lam)
    hs = _gather(s, hinges)
    ht = _gather(t, hinges)
    d = _angle_change(_theta(*ht), _theta(*hs))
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
    """[p][q] -> [i][j] nested (F,) -> (F * 9, 9): rows (face, p, q), columns (i, j)."""
    n = B[0][0][0][0].shape[0]
    # nested stacks: one concatenate with 81 operands on the minor axis is many times slower on CPU
    pairs = [
        jnp.stack([B[p][q][i][j] for i in range(3) for j in range(3)], axis=-1)
        for p in range(3)
        for q in range(3)
    ]
    return jnp.stack(pairs, axis=1).reshape(n * 9, 9)


def _stack_hinge_blocks(H):
    """12 x 12 nested (H,) [3p + i][3q + j] -> (H * 16, 9): rows (hinge, p, q), cols (i, j)."""
    n = H[0][0].shape[0]
    pairs = [
        jnp.stack([H[3 * p + i][3 * q + j] for i in range(3) for j in range(3)], axis=-1)
        for p in range(4)
        for q in range(4)
    ]
    return jnp.stack(pairs, axis=1).reshape(n * 16, 9)


def element_hessians(s, t, faces, hinges, mu, lam, eta, which):
    """dict name -> contributions (F*9 + H*16, 9), in the order of `sparsity.Assembly`."""
    fs = _gather(s, faces)
    ft = _gather(t, faces)
    us, vs, gs = _fundamental_forms(*fs)
    ut, vt, gt = _fundamental_forms(*ft)
    if "11" in which or "12" in which:
        grad, hess = _elementwise_derivs(
            lambda s11, s12, s22, t11, t12, t22: _membrane_density(
                (s11, s12, s22), (t11, t12, t22), mu, lam
            ),
            list(gs) + list(gt),
            6,
        )
    else:  # only W_,22: derivatives in g_t alone
        g3, h3 = _elementwise_derivs(
            lambda t11, t12, t22, s11, s12, s22: _membrane_density(
                (s11, s12, s22), (t11, t12, t22), mu, lam
            ),
            list(gt) + list(gs),
            3,
        )
        grad = [None] * 3 + g3
        hess = [[None] * 6 for _ in range(3)] + [[None] * 3 + row for row in h3]

    # Materialise shared intermediates: otherwise XLA fuses (duplicates) their whole producer
    # expressions into each of the many output fusions.
    grad, hess, us, vs, ut, vt = _barrier((grad, hess, us, vs, ut, vt))

    def F(a, b):
        return [[hess[a + k][b + l] for l in range(3)] for k in range(3)]

    face = {}
    if "11" in which:
        face["11"] = _vertex_blocks_face(*_edge_blocks(F(0, 0), grad[0:3], us, vs, us, vs))
    if "22" in which:
        face["22"] = _vertex_blocks_face(*_edge_blocks(F(3, 3), grad[3:6], ut, vt, ut, vt))
    if "12" in which:
        face["12"] = _vertex_blocks_face(*_edge_blocks(F(0, 3), None, us, vs, ut, vt))

    xs = _flat12(_gather(s, hinges))
    xt = _flat12(_gather(t, hinges))
    theta_t = _theta_flat(*xt)
    theta_s = _theta_flat(*xs)
    delta = _angle_change(theta_t, theta_s)
    w, gw = _weight_and_grad(*_corners12(xs))
    hinge = {}
    if "22" in which or "12" in which:
        gth_t = _theta_grad(*_corners12(xt))
        w, gw, delta, gth_t = _barrier((w, gw, delta, gth_t))
    if "22" in which:
        # 2 eta w (grad theta grad theta^T + delta Hess theta), Hess theta by JVPs of the gradient
        hth_t = _barrier(_jacobian_columns(lambda *x: _theta_grad(*_corners12(x)), xt))
        c = 2.0 * eta * w
        cd = c * delta
        hinge["22"] = [
            [c * gth_t[i] * gth_t[j] + cd * hth_t[i][j] for j in range(12)] for i in range(12)
        ]
    if "12" in which:
        gth_s = _theta_grad(*_corners12(xs))
        row = _barrier([2.0 * eta * (delta * gw[i] - w * gth_s[i]) for i in range(12)])
        hinge["12"] = [[row[i] * gth_t[j] for j in range(12)] for i in range(12)]
    if "11" in which:

        def grad_s(*x):  # d/ds of eta (theta_t - theta(s))^2 w(s)
            corners = _corners12(x)
            d = _angle_change(theta_t, _theta(*corners))
            w_, gw_ = _weight_and_grad(*corners)
            gth = _theta_grad(*corners)
            return [eta * (d * d * a - 2.0 * d * w_ * b) for a, b in zip(gw_, gth, strict=True)]

        hinge["11"] = _barrier(_jacobian_columns(grad_s, xs))

    return {
        name: jnp.concatenate([_stack_face_blocks(face[name]), _stack_hinge_blocks(hinge[name])])
        for name in which
    }


def _membrane_derivs_in_gt(gs, gt, mu, lam):
    """d/dg_t and d^2/dg_t^2 of the membrane density (per face): grad (3,), hess (3, 3) nested."""
    return _elementwise_derivs(
        lambda t11, t12, t22, s11, s12, s22: _membrane_density(
            (s11, s12, s22), (t11, t12, t22), mu, lam
        ),
        list(gt) + list(gs),
        3,
    )


def element_hessian22_sum(S, weights, t, faces, hinges, mu, lam, eta):
    """Contributions (F*9 + H*16, 9) of sum_i a_i W_,22[S_i, t], S (n, M, 3), a = weights (n,).

    The deformed shape t is shared, so everything that depends on S enters linearly through a few
    per-element scalars and the chain rule to the vertices runs once, not n times:
      membrane: sum_i a_i d^2 W_m/dg_t^2 and sum_i a_i dW_m/dg_t (3 + 6 numbers a face);
      bending:  2 eta [ (sum_i a_i w_i) grad theta grad theta^T
                        + (sum_i a_i w_i wrap(theta_t - theta_i)) Hess theta ],
    with w_i = |e|^2 / (area(f) + area(f')) and theta_i the dihedral angle, both of S_i.
    """
    ft = _gather(t, faces)
    ut, vt, gt = _fundamental_forms(*ft)

    xt = _flat12(_gather(t, hinges))
    theta_t = _theta_flat(*xt)

    def per_shape(s):
        _, _, gs = _fundamental_forms(*_gather(s, faces))
        grad, hess = _membrane_derivs_in_gt(gs, gt, mu, lam)
        xs = _gather(s, hinges)
        w = _bending_weight(*xs)
        return grad, hess, w, w * _angle_change(theta_t, _theta(*xs))

    grad, hess, w, w_delta = jax.tree_util.tree_map(
        lambda x: jnp.tensordot(weights, x, axes=1), jax.vmap(per_shape)(S)
    )
    gth_t = _theta_grad(*_corners12(xt))
    grad, hess, ut, vt, w, w_delta, gth_t = _barrier((grad, hess, ut, vt, w, w_delta, gth_t))
    face = _vertex_blocks_face(*_edge_blocks(hess, grad, ut, vt, ut, vt))
    hth_t = _barrier(_jacobian_columns(lambda *x: _theta_grad(*_corners12(x)), xt))
    c = 2.0 * eta * w
    cd = 2.0 * eta * w_delta
    hinge = [[c * gth_t[i] * gth_t[j] + cd * hth_t[i][j] for j in range(12)] for i in range(12)]
    return jnp.concatenate([_stack_face_blocks(face), _stack_hinge_blocks(hinge)])


def energy_sum(S, weights, t, faces, hinges, mu, lam, eta):
    """sum_i a_i W[S_i, t]."""
    values = jax.vmap(energy, in_axes=(0, None, None, None, None, None, None))(
        S, t, faces, hinges, mu, lam, eta
    )
    return jnp.dot(weights, values)
