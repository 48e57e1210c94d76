"""The discrete shell energy W[s, t] (core.shell_energy): values, derivatives, invariances, limits.

Every derivative is checked against central finite differences of the level below it (gradients
against the energy, Hessians against the gradients), along random directions and along a few
coordinate axes (full columns), on small random meshes and on real GOAST meshes. The checkers are
themselves shown to reject wrong derivatives (a flipped sign, a transposed mixed block), so a pass
means something.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import grid_faces
from scipy.sparse.linalg import norm as spnorm
from shellpga.core.energy.shell_energy import ShellEnergy
from shellpga.core.errors import ParameterError
from shellpga.core.io.mesh_io import load_mesh_set
from shellpga.core.mesh.topology import Topology

# Test vectors (mu = lam = 1, eta = 1e-3; GOAST's value and an independent numpy one).
W_01 = 3.3472197219e-2
W_10 = 3.0557563454e-2
W_05 = 2.2546596846e-3
W_01_MEMBRANE = 3.280952e-2
W_01_BENDING = 6.626820e-4  # eta * W_bend

FD_STEP = 1e-6  # relative to the bounding-box diagonal of the mesh
RTOL_GRAD = 1e-6
RTOL_HESS = 1e-6


# --- helpers -----------------------------------------------------------------------------------


def size_of(x) -> float:
    """Bounding-box diagonal."""
    return float(np.linalg.norm(np.ptp(x, axis=0)))


def random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def fd_directions(x, rng, n_random=3, n_columns=3) -> list[np.ndarray]:
    """Unit directions (M, 3): random ones, then coordinate axes (giving full matrix columns)."""
    dirs = []
    for _ in range(n_random):
        d = rng.normal(size=x.shape)
        dirs.append(d / np.linalg.norm(d))
    for j in rng.choice(x.size, size=n_columns, replace=False):
        e = np.zeros(x.size)
        e[j] = 1.0
        dirs.append(e.reshape(x.shape))
    return dirs


def gradient_error(f, g, x, directions) -> float:
    """max over d of |(f(x + h d) - f(x - h d)) / 2h - g(x) . d| / |g(x)| (central differences)."""
    h = FD_STEP * size_of(x)
    gx = np.asarray(g(x)).ravel()
    scale = np.linalg.norm(gx)
    assert scale > 0
    err = 0.0
    for d in directions:
        fd = (f(x + h * d) - f(x - h * d)) / (2 * h)
        err = max(err, abs(fd - gx @ d.ravel()) / scale)
    return err


def hessian_error(g, H, x, directions) -> float:
    """max over d of |(g(x + h d) - g(x - h d)) / 2h - H d| / max(|H d|, |fd|)."""
    h = FD_STEP * size_of(x)
    err = 0.0
    for d in directions:
        fd = (np.asarray(g(x + h * d)) - np.asarray(g(x - h * d))).ravel() / (2 * h)
        an = H @ d.ravel()
        scale = max(np.linalg.norm(an), np.linalg.norm(fd))
        assert scale > 0
        err = max(err, np.linalg.norm(fd - an) / scale)
    return err


def rigid_fields(x) -> list[np.ndarray]:
    """The 6 infinitesimal rigid motions at x: 3 translations, 3 rotations (omega x x_i), (3M,)."""
    fields = []
    for k in range(3):
        t = np.zeros_like(x)
        t[:, k] = 1.0
        fields.append(t.ravel())
    c = x - x.mean(axis=0)
    for k in range(3):
        omega = np.zeros(3)
        omega[k] = 1.0
        fields.append(np.cross(omega, c).ravel())
    return fields


def translation_fields(x) -> list[np.ndarray]:
    return rigid_fields(x)[:3]


# --- cases: (s, t) pairs on which every derivative is checked ---------------------------------


# Two weightings of the same kernels (mu, lam, eta are traced, so no recompilation): the defaults,
# where the membrane dominates, and a bending-dominated one, so that an error in the bending
# derivatives cannot hide below the tolerance.
WEIGHTS = {"default": {}, "bending": {"mu": 1e-2, "lam": 1e-2, "eta": 1.0}}


class Case:
    """One (s, t) pair with its energies and lazily computed Hessians."""

    def __init__(self, name, s, t, topology, seed):
        self.name, self.s, self.t, self.topology = name, np.asarray(s), np.asarray(t), topology
        self.energies = {k: ShellEnergy(topology, **kw) for k, kw in WEIGHTS.items()}
        self.W = self.energies["default"]
        self.seed = seed
        self._hess = {}

    def rng(self):
        return np.random.default_rng(self.seed)

    def hess(self, which, weights="default") -> sp.csr_matrix:
        if (which, weights) not in self._hess:
            W = self.energies[weights]
            self._hess[which, weights] = getattr(W, f"hess{which}")(self.s, self.t)
        return self._hess[which, weights]


def _deformed(s, rng, noise, bend=None):
    """A deformation of s: optional bend (s -> displacement), then noise, then a rigid motion."""
    t = np.array(s, dtype=float)
    if bend is not None:
        t = t + bend(t)
    t = t + rng.normal(scale=noise, size=t.shape)
    return t @ random_rotation(rng).T + rng.normal(size=3)


def _bend_grid(x):
    u = x[:, 0] - 0.5
    d = np.zeros_like(x)
    d[:, 2] = 0.6 * u * u - 0.2 * x[:, 1] * u
    return d


def folded_grid(angle_degrees, n=6, noise=0.0, seed=0):
    """n x n grid on the unit square, its part x > 0.4 turned about the grid line x = 0.4 by
    `angle_degrees`: the hinges on that line get a dihedral angle of about +-angle (near +-180,
    the sheet folds flat onto itself, and past 180 through itself). n = 6: the sizes of
    `open_mesh`, so the two cases share compiled kernels."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(0.0, 1.0, n), np.linspace(0.0, 1.0, n), indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    a = np.radians(angle_degrees)
    right = v[:, 0] > 0.4 + 1e-9
    u = v[right, 0] - 0.4
    v[right, 0] = 0.4 + u * np.cos(a)
    v[right, 2] = u * np.sin(a)
    return v + rng.normal(scale=noise, size=v.shape), Topology.from_faces(grid_faces(n), n * n)


CASE_NAMES = ["closed", "open", "plate", "square", "folded"]


@pytest.fixture(scope="module", params=CASE_NAMES)
def case(request):
    name = request.param
    if name == "closed":
        s, topology = request.getfixturevalue("closed_mesh")
        t = _deformed(s, np.random.default_rng(10), noise=0.05)
    elif name == "open":
        s, topology = request.getfixturevalue("open_mesh")
        t = _deformed(s, np.random.default_rng(11), noise=0.02, bend=_bend_grid)
    elif name == "folded":
        # The fold hinges' signed angles lie on both sides of the atan2 branch cut (about 170
        # and -170 degrees): the derivatives are checked next to it.
        s, topology = folded_grid(170.0, noise=0.01, seed=3)
        t = folded_grid(190.0, noise=0.01, seed=4)[0]
    else:
        data_path = request.getfixturevalue("data_path")
        files = {
            "plate": ("goast/plate/plate121.ply", "goast/plate/plate121_rolledA.ply"),
            "square": ("goast/simple/square4.ply", "goast/simple/square4_bent.ply"),
        }[name]
        (s, t), topology = load_mesh_set([data_path(f) for f in files])
    return Case(name, s, t, topology, seed=CASE_NAMES.index(name))


@pytest.fixture(scope="module")
def closed_case(closed_mesh):
    s, topology = closed_mesh
    return Case("closed", s, _deformed(s, np.random.default_rng(10), noise=0.05), topology, 0)


@pytest.fixture(scope="module")
def cactus(data_path):
    shapes, topology = load_mesh_set([data_path(f"goast/cactus/cactus{i}.ply") for i in (0, 1, 5)])
    return shapes, topology, ShellEnergy(topology)


# --- (a) test vectors --------------------------------------------------------------------------


def test_cactus_test_vectors(cactus):
    (c0, c1, c5), _, W = cactus
    assert W.energy(c0, c1) == pytest.approx(W_01, rel=1e-9)
    assert W.energy(c1, c0) == pytest.approx(W_10, rel=1e-9)
    assert W.energy(c0, c5) == pytest.approx(W_05, rel=1e-9)
    membrane, bending = W.energy_parts(c0, c1)
    assert membrane == pytest.approx(W_01_MEMBRANE, rel=1e-6)
    assert bending == pytest.approx(W_01_BENDING, rel=1e-6)
    assert membrane + bending == pytest.approx(W.energy(c0, c1), rel=1e-13)


def test_cactus_batch_and_zero(cactus):
    (c0, c1, c5), _, W = cactus
    values = W.energy_batch(np.stack([c0, c1, c0, c0]), np.stack([c1, c0, c5, c0]))
    np.testing.assert_allclose(values[:3], [W_01, W_10, W_05], rtol=1e-9)
    assert abs(values[3]) < 1e-14 * W_01
    assert abs(W.energy(c1, c1)) < 1e-14 * W_01


# --- (b) finite differences --------------------------------------------------------------------


@pytest.mark.parametrize("weights", list(WEIGHTS))
def test_grad1_matches_energy(case, weights):
    W = case.energies[weights]
    err = gradient_error(
        lambda x: W.energy(x, case.t),
        lambda x: W.grad1(x, case.t),
        case.s,
        fd_directions(case.s, case.rng()),
    )
    assert err < RTOL_GRAD, f"{case.name}: grad1 vs finite differences of W, rel. error {err:.2e}"


@pytest.mark.parametrize("weights", list(WEIGHTS))
def test_grad2_matches_energy(case, weights):
    W = case.energies[weights]
    err = gradient_error(
        lambda x: W.energy(case.s, x),
        lambda x: W.grad2(case.s, x),
        case.t,
        fd_directions(case.t, case.rng()),
    )
    assert err < RTOL_GRAD, f"{case.name}: grad2 vs finite differences of W, rel. error {err:.2e}"


# which Hessian -> (gradient it differentiates, argument varied)
HESSIAN_FD = {
    "11": ("grad1", "s"),  # W_,11 d = d/de W_,1[s + e d, t]
    "22": ("grad2", "t"),  # W_,22 d = d/de W_,2[s, t + e d]
    "12": ("grad1", "t"),  # W_,12 d = d/de W_,1[s, t + e d]   (rows s, columns t)
    "21": ("grad2", "s"),  # W_,21 d = d/de W_,2[s + e d, t]   (rows t, columns s)
}


def _hessian_fd_error(case, which, H=None, weights="default"):
    grad_name, arg = HESSIAN_FD[which]
    grad = getattr(case.energies[weights], grad_name)
    if arg == "s":
        g, x = (lambda y: grad(y, case.t)), case.s
    else:
        g, x = (lambda y: grad(case.s, y)), case.t
    H = case.hess(which, weights) if H is None else H
    return hessian_error(g, H, x, fd_directions(x, case.rng()))


@pytest.mark.parametrize("weights", list(WEIGHTS))
@pytest.mark.parametrize("which", list(HESSIAN_FD))
def test_hessian_matches_gradient(case, which, weights):
    H = case.hess(which, weights)
    n = 3 * case.topology.n_vertices
    assert H.shape == (n, n)
    assert np.all(np.isfinite(H.data))
    err = _hessian_fd_error(case, which, weights=weights)
    assert err < RTOL_HESS, (
        f"{case.name} ({weights}): hess{which} vs finite differences, rel. error {err:.2e}"
    )


def test_hessian_symmetries(case):
    """W_,11 and W_,22 are symmetric; W_,21 is the transpose of W_,12, which itself is not."""
    for which in ("11", "22"):
        H = case.hess(which)
        asym = spnorm(H - H.T) / spnorm(H)
        assert asym < 1e-12, f"hess{which} not symmetric ({asym:.1e})"
    h12, h21 = case.hess("12"), case.hess("21")
    assert spnorm(h21 - h12.T) <= 1e-14 * spnorm(h12)
    assert spnorm(h12 - h12.T) > 1e-3 * spnorm(h12)


def test_translations_are_null(case):
    """W[s + b, t] = W[s, t + b] = W[s, t]: gradients sum to zero, Hessians kill translations."""
    s, t, W = case.s, case.t, case.W
    for g, x in ((W.grad1(s, t), s), (W.grad2(s, t), t)):
        assert np.linalg.norm(g.sum(axis=0)) < 1e-12 * np.linalg.norm(g) * np.sqrt(len(g))
        torque = np.cross(x, g).sum(axis=0)  # rotation invariance in each argument
        assert np.linalg.norm(torque) < 1e-11 * np.linalg.norm(g) * size_of(x) * np.sqrt(len(g))
    for which in HESSIAN_FD:
        H = case.hess(which)
        scale = spnorm(H)
        for b in translation_fields(s):
            assert np.linalg.norm(H @ b) < 1e-11 * scale * np.linalg.norm(b), which


def test_hessian_blocks_match_methods(closed_case):
    """`hessian_blocks` (block layout) gives the same matrices as hess11/22/12/21 (CSR layouts)."""
    c = closed_case
    pattern = c.W.pattern
    for which in ("11", "22", "12"):
        (data,) = c.W.hessian_blocks(c.s, c.t, which=(which,))
        assert data.shape == (pattern.n_blocks, 3, 3)
        diff = spnorm(pattern.to_csr(data) - c.hess(which))
        assert diff <= 1e-14 * spnorm(c.hess(which)), which
        if which == "12":
            diff = spnorm(pattern.to_csr(pattern.transpose_data(data)) - c.hess("21"))
            assert diff <= 1e-14 * spnorm(c.hess("21"))
    with pytest.raises(ValueError, match="21"):
        c.W.hessian_blocks(c.s, c.t, which=("21",))


@pytest.mark.parametrize("mesh", ["closed_mesh", "open_mesh"])
def test_sums_over_undeformed_shapes(request, mesh):
    """energy_sum, grad2_sum and hessian22_sum_blocks equal the weighted sums of single terms (the
    batched kernel shares the chain rule of t; a zero weight must contribute nothing), and
    grad2_batch the single gradients."""
    s, topology = request.getfixturevalue(mesh)
    W = ShellEnergy(topology, eta=0.3)
    rng = np.random.default_rng(3)
    S = np.stack([_deformed(s, rng, noise=0.03) for _ in range(4)])
    t = _deformed(s, rng, noise=0.03)
    a = np.array([0.5, 0.0, 1.5, 0.25])
    value = sum(ai * W.energy(si, t) for ai, si in zip(a, S, strict=True))
    grad = sum(ai * W.grad2(si, t) for ai, si in zip(a, S, strict=True))
    blocks = sum(ai * W.hessian_blocks(si, t, ("22",))[0] for ai, si in zip(a, S, strict=True))
    assert W.energy_sum(S, t, a) == pytest.approx(value, rel=1e-13)
    assert np.abs(W.grad2_sum(S, t, a) - grad).max() <= 1e-13 * np.abs(grad).max()
    assert np.abs(W.hessian22_sum_blocks(S, t, a) - blocks).max() <= 1e-13 * np.abs(blocks).max()
    batch = W.grad2_batch(S, t)
    single = np.stack([W.grad2(si, t) for si in S])
    assert batch.shape == S.shape
    assert np.abs(batch - single).max() <= 1e-13 * np.abs(single).max()


def test_checkers_catch_wrong_derivatives(closed_case):
    """The finite-difference checks fail on plausible bugs, by far more than their tolerance."""
    c = closed_case
    s, t, W = c.s, c.t, c.W
    dirs_t = fd_directions(t, c.rng())
    f = lambda x: W.energy(s, x)  # noqa: E731
    wrong_gradients = {
        "sign": lambda x: -W.grad2(s, x),
        "argument": lambda x: W.grad1(s, x),
        "scale": lambda x: 1.1 * W.grad2(s, x),
    }
    for what, g in wrong_gradients.items():
        err = gradient_error(f, g, t, dirs_t)
        assert err > 1e3 * RTOL_GRAD, f"gradient check misses a wrong {what} ({err:.1e})"
    wrong_hessians = {
        "11": -c.hess("11"),  # sign
        "22": c.hess("11"),  # wrong block
        "12": c.hess("12").T.tocsr(),  # transposed mixed block
        "21": c.hess("21") + 1e-2 * spnorm(c.hess("21")) * sp.eye(3 * len(s)),
    }
    for which, H in wrong_hessians.items():
        err = _hessian_fd_error(c, which, H)
        assert err > 1e3 * RTOL_HESS, f"Hessian check misses a wrong hess{which} ({err:.1e})"


# --- (c) W[s, s] = 0 and the gauge ---------------------------------------------------------------


@pytest.mark.parametrize("mesh", ["closed_mesh", "open_mesh"])
def test_zero_at_identity(request, mesh):
    s, topology = request.getfixturevalue(mesh)
    W = ShellEnergy(topology)
    area = topology_area(s, topology)
    # Natural scales: energy ~ (mu + lam) * area, gradient ~ energy / length.
    e_scale = (W.mu + W.lam) * area
    g_scale = e_scale / size_of(s)
    assert abs(W.energy(s, s)) < 1e-13 * e_scale
    assert np.linalg.norm(W.grad1(s, s)) < 1e-12 * g_scale
    assert np.linalg.norm(W.grad2(s, s)) < 1e-12 * g_scale
    # ... and not merely small: one step away, the energy and gradients are of order one.
    t = np.array(s) + 1e-2 * size_of(s) * np.random.default_rng(5).normal(size=s.shape)
    assert W.energy(s, t) > 1e-6 * e_scale
    assert np.linalg.norm(W.grad2(s, t)) > 1e-3 * g_scale


def topology_area(x, topology) -> float:
    p = np.asarray(x)[topology.faces]
    return 0.5 * float(np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum())


def test_hessians_at_identity(closed_case):
    """At t = s: W_,11 = W_,22 = -W_,12 = -W_,21 (differentiate W_,1[s, s] = W_,2[s, s] = 0)."""
    c = closed_case
    s, W = c.s, c.W
    h11, h22, h12, h21 = W.hess11(s, s), W.hess22(s, s), W.hess12(s, s), W.hess21(s, s)
    scale = spnorm(h22)
    for name, other in (("11", h11), ("-12", -h12), ("-21", -h21)):
        assert spnorm(other - h22) < 1e-10 * scale, f"hess{name} != hess22 at (s, s)"


def test_hess22_at_identity_has_rigid_kernel(closed_case):
    """W_,22[s, s] on a closed mesh: symmetric PSD, kernel = the 6 rigid motions, nothing else."""
    c = closed_case
    H = c.W.hess22(c.s, c.s).toarray()
    assert np.abs(H - H.T).max() < 1e-13 * np.abs(H).max()
    ev = np.linalg.eigvalsh(0.5 * (H + H.T))
    top = ev[-1]
    assert ev[0] > -1e-12 * top, f"not PSD: smallest eigenvalue {ev[0]:.3e}"
    assert np.all(np.abs(ev[:6]) < 1e-12 * top), ev[:7]
    assert ev[6] > 1e6 * max(np.abs(ev[:6]).max(), 1e-300), f"7th eigenvalue {ev[6]:.3e}"
    assert ev[6] > 1e-6 * top
    for r in rigid_fields(c.s):
        assert np.linalg.norm(H @ r) < 1e-12 * top * np.linalg.norm(r)


# --- (d) rigid-motion invariance -----------------------------------------------------------------


def test_rigid_motion_invariance(closed_case):
    c = closed_case
    s, t, W = c.s, c.t, c.W
    rng = np.random.default_rng(7)
    base = W.energy(s, t)
    g1, g2 = W.grad1(s, t), W.grad2(s, t)
    for _ in range(3):
        R, b = random_rotation(rng), rng.normal(scale=3.0, size=3)
        assert W.energy(s, t @ R.T + b) == pytest.approx(base, rel=1e-11)
        assert W.energy(s @ R.T + b, t) == pytest.approx(base, rel=1e-11)
        assert W.energy(s @ R.T + b, t @ R.T - b) == pytest.approx(base, rel=1e-11)
        # Gradients rotate with their argument.
        np.testing.assert_allclose(W.grad2(s, t @ R.T + b), g2 @ R.T, atol=1e-11 * np.abs(g2).max())
        np.testing.assert_allclose(W.grad1(s @ R.T + b, t), g1 @ R.T, atol=1e-11 * np.abs(g1).max())


def test_reflection_is_not_a_symmetry(closed_case):
    """A mirror image keeps every metric but flips the signed dihedral angles: bending grows."""
    c = closed_case
    s, t, W = c.s, c.t, c.W
    mirrored = t * np.array([-1.0, 1.0, 1.0])
    mem, bend = W.energy_parts(s, t)
    mem_m, bend_m = W.energy_parts(s, mirrored)
    assert mem_m == pytest.approx(mem, rel=1e-11)
    assert bend_m > 10 * bend


def test_cactus_invariance(cactus):
    (c0, c1, _), _, W = cactus
    rng = np.random.default_rng(8)
    R, b = random_rotation(rng), rng.normal(size=3)
    assert W.energy(c0, c1 @ R.T + b) == pytest.approx(W_01, rel=1e-9)
    assert W.energy(c0 @ R.T + b, c1) == pytest.approx(W_01, rel=1e-9)


# --- (e) batch, parts, parameters ----------------------------------------------------------------


def test_energy_batch_matches_loop(closed_case):
    c = closed_case
    rng = np.random.default_rng(9)
    S = np.stack([c.s, c.t, c.s, c.t + 0.01 * rng.normal(size=c.s.shape)])
    T = np.stack([c.t, c.s, c.s, c.t])
    batch = c.W.energy_batch(S, T)
    assert batch.shape == (4,)
    loop = np.array([c.W.energy(a, b) for a, b in zip(S, T, strict=True)])
    np.testing.assert_allclose(batch, loop, rtol=1e-12, atol=1e-15)
    assert batch[0] != pytest.approx(batch[1], rel=1e-3)  # W is not symmetric


def test_parts_and_parameters(closed_case):
    """W = W_mem + eta W_bend, linear in (mu, lam) and in eta; W_mem does not depend on eta."""
    c = closed_case
    topology, s, t = c.topology, c.s, c.t
    mem, bend = c.W.energy_parts(s, t)
    assert mem + bend == pytest.approx(c.W.energy(s, t), rel=1e-13)
    assert ShellEnergy(topology, eta=0.0).energy(s, t) == pytest.approx(mem, rel=1e-13)
    mem2, bend2 = ShellEnergy(topology, eta=5e-3).energy_parts(s, t)
    assert mem2 == pytest.approx(mem, rel=1e-13)
    assert bend2 == pytest.approx(5 * bend, rel=1e-12)
    scaled = ShellEnergy(topology, mu=2.5, lam=2.5, eta=2.5e-3).energy(s, t)
    assert scaled == pytest.approx(2.5 * c.W.energy(s, t), rel=1e-12)
    only_mu = ShellEnergy(topology, mu=2.0, lam=1.0, eta=0.0).energy(s, t)
    assert only_mu != pytest.approx(mem, rel=1e-6)  # mu enters
    assert ShellEnergy(topology).params == {"mu": 1.0, "lam": 1.0, "eta": 1e-3, "length_scale": 1.0}
    # the unit of length: W_L[c s, c t] with L = c equals W[s, t], part by part
    mem_c, bend_c = ShellEnergy(topology, length_scale=3.0).energy_parts(3.0 * s, 3.0 * t)
    assert (mem_c, bend_c) == pytest.approx((mem, bend), rel=1e-12)


def test_an_energy_pickled_for_a_worker_is_the_same_energy(closed_case):
    """What an executor task carries to a worker process (`ShellEnergy.__reduce__`): the same
    parameters, unit of length included, and the same values."""
    import pickle

    c = closed_case
    W = ShellEnergy(c.topology, mu=2.0, lam=0.5, eta=4e-3, length_scale=3.0)
    copy = pickle.loads(pickle.dumps(W))
    assert copy.params == W.params
    assert copy.energy(c.s, c.t) == W.energy(c.s, c.t)


# --- (f) invalid parameters ----------------------------------------------------------------------


BAD_PARAMETERS = [
    {"mu": 0.0},
    {"mu": -1.0},
    {"mu": np.nan},
    {"mu": np.inf},
    {"lam": 0.0},
    {"lam": -0.5},
    {"lam": np.nan},
    {"eta": -1e-3},
    {"eta": np.nan},
    {"eta": np.inf},
]


@pytest.mark.parametrize("kwargs", BAD_PARAMETERS, ids=[str(k) for k in BAD_PARAMETERS])
def test_invalid_parameters(closed_mesh, kwargs):
    _, topology = closed_mesh
    (name,) = kwargs
    with pytest.raises(ParameterError, match=name):
        ShellEnergy(topology, **kwargs)


def test_eta_zero_allowed(closed_mesh):
    _, topology = closed_mesh
    assert ShellEnergy(topology, eta=0.0).eta == 0.0


# --- (g) degenerate deformed shapes ------------------------------------------------------------
#
# What a line search can rely on: W is +inf when a deformed triangle has collapsed onto a segment,
# NaN when it has collapsed so far that an edge has zero length (the dihedral angle at that edge is
# 0/0); either way not finite, so `not np.isfinite(W)` is the rejection test (a comparison such as
# `W_new > W_old` would accept NaN). Approaching a collapse, W grows without bound (log barrier).
# An *inverted* triangle is not seen by the membrane term (the first fundamental form ignores
# orientation): W stays finite, only bending grows. A step that jumps across a collapse therefore
# needs an orientation check of its own.


def _central_face(x, topology) -> int:
    centroids = np.asarray(x)[topology.faces].mean(axis=1)
    return int(np.argmin(np.linalg.norm(centroids[:, :2] - 0.5, axis=1)))


def test_collapsed_triangle_is_infinite(open_mesh):
    s, topology = open_mesh
    W = ShellEnergy(topology)
    a, b, c = topology.faces[_central_face(s, topology)]
    t = np.array(s)
    p = np.round(t[a] * 1024) / 1024  # dyadic points: the collapsed area is exactly zero
    t[a], t[b], t[c] = p, p + [0.25, 0.0, 0.0], p + [0.125, 0.0, 0.0]
    mem, bend = W.energy_parts(s, t)
    assert mem == np.inf
    assert np.isfinite(bend)
    assert W.energy(s, t) == np.inf
    assert not np.all(np.isfinite(W.grad2(s, t)))
    # The barrier: finite on approach, growing as the triangle flattens.
    values = []
    for height in (1e-1, 1e-3, 1e-6):
        near = t.copy()
        near[c] += [0.0, height, 0.0]
        values.append(W.energy(s, near))
    assert np.all(np.isfinite(values))
    assert np.all(np.diff(values) > 0), values
    # Closer than rounding can resolve (det G ~ 1e-18 relative), the value is +inf, NaN, or at least
    # larger again, never a small finite number.
    near = t.copy()
    near[c] += [0.0, 1e-9, 0.0]
    last = W.energy(s, near)
    assert not np.isfinite(last) or last > values[-1]


def test_collapsed_edge_is_nan(open_mesh):
    s, topology = open_mesh
    W = ShellEnergy(topology)
    a, b, _ = topology.faces[_central_face(s, topology)]
    t = np.array(s)
    t[b] = t[a]  # edge (a, b) of zero length: its two faces have zero area
    mem, bend = W.energy_parts(s, t)
    assert mem == np.inf
    assert np.isnan(bend)
    assert np.isnan(W.energy(s, t))
    assert not np.isfinite(W.energy_batch(np.asarray(s)[None], t[None])[0])


def test_inverted_triangle_stays_finite(open_mesh):
    """Documents a limit of the energy: flipping a triangle is finite (only bending grows)."""
    s, topology = open_mesh
    W = ShellEnergy(topology)
    a, b, c = topology.faces[_central_face(s, topology)]
    t = np.array(s)
    # Mirror vertex c through the line (a, b) within the face's plane: the face keeps its metric.
    e = (t[b] - t[a]) / np.linalg.norm(t[b] - t[a])
    foot = t[a] + np.dot(t[c] - t[a], e) * e
    t[c] = 2 * foot - t[c]
    mem, bend = W.energy_parts(s, t)
    assert np.isfinite(mem) and np.isfinite(bend)
    assert bend > 100 * W.energy_parts(s, _deformed(s, np.random.default_rng(2), 1e-3))[1]


def test_bending_takes_the_shorter_way_round_the_branch_cut():
    """A fold turned from 170 to 190 degrees bends its hinges by 20 degrees, as one turned back to
    150 does: the signed angle jumps from about 170 to -170 at the atan2 cut, and the change is
    wrapped into [-pi, pi]. The energy is continuous as the fold passes through 180."""
    s, topology = folded_grid(170.0)
    W = ShellEnergy(topology)
    across = W.energy_parts(s, folded_grid(190.0)[0])[1]
    back = W.energy_parts(s, folded_grid(150.0)[0])[1]
    assert across == pytest.approx(back, rel=1e-9)
    # 0.002 degrees apart: the energy moves by about 2 x 0.002 / 10 of itself, not by a 2 pi jump
    below, above = (W.energy(s, folded_grid(a)[0]) for a in (179.999, 180.001))
    assert abs(above - below) < 1e-3 * below
