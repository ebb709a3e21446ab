"""The bent cuboid: bend map, curvature-continuous body function F, paper section V-B.

Independent references used here:

* the paper's own bend map (eqn warping_x, ``paper.bend_literal``), which the
  curvature-continuous map must reproduce for kappa > 0 and, applied to -u, for
  kappa < 0 (DESIGN.md item 2);
* B^{-1} evaluated from its definition with ``math.atan2`` and a 60-digit
  ``decimal`` polar radius (no series, no cancellation-free rewriting), then the
  Lp norm in ``decimal``;
* ``jax.jacfwd`` / ``jax.jacrev`` of the *values* and 4th-order central
  differences;
* geometry: arc length of a sampled centreline, distances from the centre of
  curvature, Monte Carlo volume against the closed-form volume of the Lp body.
"""

from __future__ import annotations

import decimal
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lpjax  # noqa: F401  (x64)
from lpjax.geometry import BentCuboid, Cuboid, bent, lp_norm, lp_norm_grad, paper

EPS = float(np.finfo(np.float64).eps)
CTX = decimal.Context(prec=60, Emax=decimal.MAX_EMAX, Emin=decimal.MIN_EMIN)
HL = np.array([2.0, 1.0, 1.0])  # the paper's Figure 1-3 body
K_FIG = 0.3927  # ~ pi / 8: bend angle pi / 2 for sigma_1 = 2

_level = jax.jit(lambda sh, v: sh.level(v))
_grad = jax.jit(lambda sh, v: sh.grad(v))
_hess = jax.jit(lambda sh, v: sh.hess(v))
_ad_fwd = jax.jit(lambda sh, v: jax.vmap(jax.jacfwd(sh.level))(v))
_ad_rev = jax.jit(lambda sh, v: jax.vmap(jax.jacrev(sh.level))(v))
_ad_hess = jax.jit(lambda sh, v: jax.vmap(jax.jacfwd(jax.jacrev(sh.level)))(v))
_ad_grad = jax.jit(lambda sh, v: jax.vmap(jax.grad(sh.level))(v))
_bend = jax.jit(lambda sh, u: sh.bend(u))
_unbend = jax.jit(lambda sh, v: sh.unbend(v))
_bend_jac = jax.jit(lambda sh, u: sh.bend_jacobian(u))
_unbend_jac = jax.jit(lambda sh, v: sh.unbend_jacobian(v))
_surface = jax.jit(lambda sh: sh.surface_points(7))
_lp = jax.jit(lp_norm)
# automatic derivatives of the single-point kernels, kappa traced (one compile each)
_kernel_jacs = {
    (name, jac.__name__): jax.jit(jax.vmap(jac(fn), in_axes=(0, None)))
    for name, fn in (("bend", bent.bend), ("unbend", bent.unbend))
    for jac in (jax.jacfwd, jax.jacrev)
}
_unbend_hess = jax.jit(jax.vmap(bent.unbend_hessian, in_axes=(0, None)))
_unbend_hess_ad = jax.jit(jax.vmap(jax.jacfwd(jax.jacfwd(bent.unbend)), in_axes=(0, None)))
_unbend_jac_kernel = jax.jit(jax.vmap(bent.unbend_jacobian, in_axes=(0, None)))


def _level_of_curvature(k, hl, p, v):
    return BentCuboid(hl, k, p).level(v)  # traced k: no validation, no recompilation


_level_k = jax.jit(jax.vmap(_level_of_curvature, in_axes=(None, None, None, 0)))
_level_dk = jax.jit(jax.vmap(jax.grad(_level_of_curvature), in_axes=(None, None, None, 0)))


# ----------------------------------------------------------------------------- references
def dec(x):
    return decimal.Decimal(float(x))


def ref_norm(u, sigma, p):
    """Definition 1 in 60-digit decimal."""
    dp = dec(p)
    total = decimal.Decimal(0)
    for ui, si in zip(u, sigma, strict=True):
        total = CTX.add(total, CTX.power(CTX.divide(abs(dec(ui)), dec(si)), dp))
    return 0.0 if total == 0 else float(CTX.power(total, CTX.divide(1, dp)))


def ref_unbend(v, k):
    """B^{-1}(v) = (atan2(-k x, 1 + k y) / k, (R_T - 1) / k, z) straight from DESIGN.md."""
    x, y, z = (float(t) for t in v)
    k = float(k)
    if k == 0.0:
        return np.array([-x, y, z])
    kx = CTX.multiply(dec(k), dec(x))
    ky = CTX.multiply(dec(k), dec(y))
    a = CTX.add(1, ky)
    t = CTX.divide(-kx, a) if a != 0 else None
    if t is not None and a > 0 and abs(t) < decimal.Decimal("1e-20"):
        # -k x would be subnormal in float64 (e.g. 1e-12 * 1e-300): atan(t) = t (1 - t^2/3)
        # is exact to 1e-40 here
        big_x = float(CTX.divide(CTX.multiply(t, 1 - t * t / 3), dec(k)))
    else:
        big_x = math.atan2(-k * x, 1.0 + k * y) / k
    r = CTX.sqrt(CTX.add(CTX.multiply(kx, kx), CTX.multiply(a, a)))
    # R_T - 1 = (R_T^2 - 1) / (R_T + 1), R_T^2 - 1 = (k x)^2 + 2 k y + (k y)^2: an identity,
    # used so that 60 digits suffice when k y ~ 1e-312 (1 + k y would round to 1).
    r2m1 = CTX.add(CTX.add(CTX.multiply(kx, kx), CTX.multiply(2, ky)), CTX.multiply(ky, ky))
    big_y = float(CTX.divide(CTX.divide(r2m1, CTX.add(r, 1)), dec(k)))
    return np.array([big_x, big_y, z])


def ref_level(v, sigma, k, p):
    return ref_norm(ref_unbend(v, k), sigma, p)


def fd_grad(f, pts, h):
    """4th-order central differences of a batched scalar f at pts (K, 3), steps h (K,)."""
    w = np.array([1.0, -8.0, 8.0, -1.0]) / 12.0
    off = np.array([-2.0, -1.0, 1.0, 2.0])
    probe = (
        pts[:, None, None, :]
        + off[None, None, :, None] * h[:, None, None, None] * np.eye(3)[None, :, None, :]
    )
    vals = np.asarray(f(probe.reshape(-1, 3))).reshape(pts.shape[0], 3, 4, *np.shape(f(pts))[1:])
    return np.moveaxis(np.einsum("kjo...,o->kj...", vals, w), 1, -1) / h.reshape(
        (-1,) + (1,) * (vals.ndim - 2)
    )


def fd_step(v, k, p):
    """Finite-difference steps: a small fraction of the local length scale, which is
    |v| (N is homogeneous), the distance R_T / |kappa| to the centre of curvature, and
    1 / p of those near edges."""
    scale = np.max(np.abs(v), axis=-1)
    if k != 0.0:
        scale = np.minimum(scale, np.hypot(k * v[:, 0], 1 + k * v[:, 1]) / abs(k))
    return 1e-4 * np.maximum(scale, 1e-300) / min(p, 20.0)


def unbent_probe_points(sigma, p, seed=0):
    """Unbent-coordinate points near faces, edges and corners of the Lp body (K, 3).

    For p < 2, |t|^p has an unbounded second derivative at t = 0, so finite
    differences within a step of a vanishing unbent coordinate are meaningless;
    there every coordinate is kept at least 5% of the half-length from 0. (In the
    bent frame a step in x moves u_y too, so exact zeros do not help as they do for
    the straight body.)
    """
    rng = np.random.default_rng(seed)
    small = [0.05, 0.1, 0.2] if p < 2 else [0.0, 1e-6, 0.05]  # same count: no recompiles
    dirs = []
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        for sgn in (1.0, -1.0):
            for d1, d2 in itertools.product(small, repeat=2):
                d = np.zeros(3)
                d[axis] = sgn * sigma[axis]
                d[others[0]], d[others[1]] = d1 * sigma[others[0]], -d2 * sigma[others[1]]
                dirs.append(d)
    for axis in range(3):
        for s1, s2 in itertools.product((1.0, -1.0), repeat=2):
            d = 0.4 * sigma.copy()
            others = [i for i in range(3) if i != axis]
            d[others[0]], d[others[1]] = s1 * sigma[others[0]], s2 * sigma[others[1]]
            dirs.append(d)
    for signs in itertools.product((1.0, -1.0), repeat=3):
        dirs.append(np.array(signs) * sigma * (1.0 + 1e-3 * rng.standard_normal(3)))
    dirs = np.array(dirs)
    n = np.sum(np.abs(dirs / sigma) ** p, axis=-1) ** (1.0 / p)
    surf = dirs / n[:, None]
    return np.concatenate([surf, 0.95 * surf, 1.04 * surf, 1e-5 * surf[::5]])


CURVATURES = [0.0, 1e-12, -1e-12, 1e-9, -1e-9, K_FIG, -K_FIG, 0.9, -0.95]


# ----------------------------------------------------------------------------- bend map
@pytest.mark.parametrize("k", [0.5, -0.5, K_FIG, -0.9, 0.95])
def test_bend_matches_paper_map(k):
    """kappa > 0: B is the paper's eqn warping_x; kappa < 0: the paper's map of -u."""
    body = BentCuboid(HL, k, 10.0)
    rng = np.random.default_rng(0)
    u = rng.uniform(-1, 1, (50, 3)) * HL
    got = np.asarray(_bend(body, u))
    lit = np.asarray(paper.bend_literal(u[:, :2] if k > 0 else -u[:, :2], HL, k))
    np.testing.assert_allclose(got[:, :2], lit, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(got[:, 2], u[:, 2])


@pytest.mark.parametrize("k", CURVATURES)
def test_bend_unbend_round_trip(k):
    rng = np.random.default_rng(1)
    body = BentCuboid(HL, k, 4.0)
    u = rng.uniform(-1, 1, (200, 3)) * HL
    v = _bend(body, u)
    np.testing.assert_allclose(_unbend(body, v), u, rtol=0, atol=1e-13)
    np.testing.assert_allclose(_bend(body, _unbend(body, v)), v, rtol=0, atol=1e-13)


def test_round_trip_up_to_almost_a_full_turn():
    """Bend angle 2 sigma_1 |kappa| up to 0.999 * 2 pi: atan2 covers the whole body."""
    hl = np.array([5.0, 0.5, 1.0])
    for k in (0.999 * math.pi / 5.0, -0.999 * math.pi / 5.0):
        body = BentCuboid(hl, k, 10.0)
        u = np.stack(np.meshgrid(*[np.linspace(-1, 1, 9)] * 3, indexing="ij"), -1).reshape(-1, 3)
        u = u * hl
        np.testing.assert_allclose(_unbend(body, _bend(body, u)), u, rtol=0, atol=1e-12)


def test_unbend_matches_definition_reference():
    """B^{-1} against atan2 + 60-digit radius, including exterior and 'behind' points."""
    rng = np.random.default_rng(2)
    v = rng.standard_normal((100, 3)) * 3.0
    v[:10, 1] = -1.0 / K_FIG - rng.uniform(0.1, 3.0, 10)  # behind the centre of curvature
    for k in (K_FIG, -K_FIG, 1e-9, -1e-12, 0.0):
        body = BentCuboid(HL, k, 4.0)
        vk = v if k >= 0 else v * [1, -1, 1]  # 'behind' the centre for either sign
        got = np.asarray(_unbend(body, vk))
        for vi, gi in zip(vk, got, strict=True):
            np.testing.assert_allclose(gi, ref_unbend(vi, k), rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("k", [0.0, 1e-9, -K_FIG, 0.9])
def test_bend_and_unbend_jacobians_three_ways(k):
    body = BentCuboid(HL, k, 4.0)
    rng = np.random.default_rng(3)
    u = rng.uniform(-1, 1, (30, 3)) * HL
    v = np.asarray(_bend(body, u))
    jb = np.asarray(_bend_jac(body, u))
    ju = np.asarray(_unbend_jac(body, v))
    for jac in ("jacfwd", "jacrev"):
        np.testing.assert_allclose(_kernel_jacs["bend", jac](u, k), jb, rtol=0, atol=1e-14)
        np.testing.assert_allclose(_kernel_jacs["unbend", jac](v, k), ju, rtol=0, atol=1e-13)
    h = np.full(len(u), 1e-3)
    np.testing.assert_allclose(fd_grad(lambda q: _bend(body, q), u, h), jb, atol=1e-10)
    np.testing.assert_allclose(fd_grad(lambda q: _unbend(body, q), v, h), ju, atol=1e-10)
    # Q-bar^{-1} = d(B^{-1})/dv, and det Q-bar = -(1 + kappa u_y)
    np.testing.assert_allclose(ju @ jb, np.broadcast_to(np.eye(3), jb.shape), atol=1e-13)
    np.testing.assert_allclose(np.linalg.det(jb), -(1.0 + k * u[:, 1]), atol=1e-13)


@pytest.mark.parametrize("k", [0.0, -1e-9, K_FIG, -0.9])
def test_unbend_hessian_matches_ad_and_fd(k):
    rng = np.random.default_rng(4)
    v = rng.standard_normal((40, 3)) * 1.5
    if k != 0.0:  # stay a unit away from the centre of curvature (singular there)
        v = v[np.hypot(k * v[:, 0], 1 + k * v[:, 1]) > abs(k)][:30]
    got = np.asarray(_unbend_hess(v, k))
    np.testing.assert_allclose(got, _unbend_hess_ad(v, k), rtol=1e-12, atol=1e-13)
    fd = fd_grad(lambda q: _unbend_jac_kernel(q, k), v, np.full(len(v), 1e-3))
    np.testing.assert_allclose(got, fd, atol=1e-9)  # [k, i, j] = d J_ki / d v_j


# ----------------------------------------------------------------------------- F and the paper
@pytest.mark.parametrize("p", [2.0, 10.0, 200.0])
@pytest.mark.parametrize("k", [0.5, -0.5, K_FIG, -K_FIG, 1e-9, 0.0])
def test_level_of_bent_point_is_lp_norm_of_unbent(k, p):
    """F(B(u)) = ||u||_(sigma, p) on both sides (u_x <> 0, inner / outer u_y), both signs."""
    hl = np.array([5.0, 1.0, 1.0]) if abs(k) == 0.5 else HL
    body = BentCuboid(hl, k, p)
    rng = np.random.default_rng(5)
    u = rng.uniform(-1.2, 1.2, (400, 3)) * hl
    quadrants = np.sign(u[:, :2])
    assert {(1, 1), (1, -1), (-1, 1), (-1, -1)} <= set(map(tuple, quadrants.astype(int)))
    got = np.asarray(_level(body, _bend(body, u)))
    want = np.asarray(_lp(u, hl, p))
    np.testing.assert_allclose(got, want, rtol=1e-13)
    # and on the parametric surface the level is exactly 1
    np.testing.assert_allclose(_level(body, _surface(body)), 1.0, rtol=1e-13)


@pytest.mark.parametrize("k", [0.5, -0.5])
def test_design_example_literal_angle_fails(k):
    """DESIGN.md item 1: sigma = (5, 1), kappa = 0.5, p = 10, u = (+-2, 0.3).

    Both images must have F = ||u|| = 0.402; the paper's literal principal-value
    arctan gives 0.857 for u_x = +2 (off by pi) for either sign of kappa.
    """
    hl = np.array([5.0, 1.0, 1.0])
    body = BentCuboid(hl, k, 10.0)
    u = np.array([[2.0, 0.3, 0.0], [-2.0, 0.3, 0.0]])
    v = np.asarray(_bend(body, u))
    want = ref_norm(u[0], hl, 10.0)
    assert want == pytest.approx(0.40219741498, abs=1e-10)
    np.testing.assert_allclose(_level(body, v), [want, want], rtol=1e-14)
    literal = np.asarray(paper.psi_literal(v, hl, k, 10.0)) / abs(k)
    assert literal[0] == pytest.approx(0.8566394385, abs=1e-9)
    assert literal[1] == pytest.approx(want, rel=1e-12)


def test_literal_psi_equals_corrected_f_where_arctan_branch_is_right():
    """Fidelity: on the half with the right branch, Psi / |kappa| = F (F is the paper's)."""
    hl = np.array([5.0, 1.0, 1.0])
    rng = np.random.default_rng(6)
    for k in (0.5, -0.5):
        body = BentCuboid(hl, k, 10.0)
        u = rng.uniform(-1, 1, (100, 3)) * hl * [0.6, 1, 1]
        v = np.asarray(_bend(body, u))
        lit = np.asarray(paper.psi_literal(v, hl, k, 10.0)) / abs(k)
        f = np.asarray(_level(body, v))
        right = v[:, 0] > 0  # x > 0 <=> u_x < 0 for either sign (the principal branch)
        assert right.any() and (~right).any()
        np.testing.assert_allclose(lit[right], f[right], rtol=1e-12)
        assert np.all(np.abs(lit[~right] - f[~right]) > 1e-3)


# ----------------------------------------------------------------------------- kappa -> 0
@pytest.mark.parametrize("k", [0.0, 1e-12, -1e-12, 1e-9, -1e-9])
def test_continuity_in_curvature_through_zero(k):
    """Values and gradients at |kappa| <= 1e-9 agree with the unbent norm to ~|kappa|,
    and the values equal the definition reference (no cancellation in (R_T - 1) / kappa)."""
    p = 10.0
    rng = np.random.default_rng(7)
    v = rng.uniform(-1.3, 1.3, (60, 3)) * HL
    body = BentCuboid(HL, k, p)
    flat = Cuboid(HL, p)
    f = np.asarray(_level(body, v))
    g = np.asarray(_grad(body, v))
    # at kappa = 0, B is the reflection x -> -x; the norm is symmetric
    f0 = np.asarray(_level(flat, v))
    g0 = np.asarray(_grad(flat, v * [-1, 1, 1])) * [-1, 1, 1]
    bound = 20.0 * abs(k) + 4 * EPS
    assert np.all(np.abs(f - f0) <= bound * np.maximum(f0, 1.0))
    assert np.all(np.abs(g - g0) <= bound + 1e-15)
    if k == 0.0:
        np.testing.assert_array_equal(f, f0)
    for vi, fi in zip(v, f, strict=True):
        assert fi == pytest.approx(ref_level(vi, HL, k, p), rel=1e-13)


def test_derivative_in_curvature_at_zero_is_smooth():
    """dF/dkappa at 0 (AD) equals the first-order expansion
    B^{-1}(v) = (-x + kappa x y, y + kappa x^2 / 2, z) + O(kappa^2), and central
    differences across 0."""
    p = 10.0
    rng = np.random.default_rng(8)
    v = rng.uniform(-1.0, 1.0, (14, 3)) * HL
    dk = np.asarray(_level_dk(0.0, HL, p, v))
    x, y, z = v.T
    g = np.asarray(lp_norm_grad(np.stack([-x, y, z], -1), HL, p))
    expansion = g[:, 0] * x * y + g[:, 1] * x * x / 2
    np.testing.assert_allclose(dk, expansion, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(dk, fd_curvature(HL, 0.0, p, v, 1e-4), rtol=1e-7, atol=1e-9)


def fd_curvature(hl, k, p, v, h):
    """4th-order central difference of F in kappa."""
    f = [np.asarray(_level_k(k + j * h, hl, p, v)) for j in (-2, -1, 1, 2)]
    return (f[0] - 8 * f[1] + 8 * f[2] - f[3]) / (12 * h)


# ----------------------------------------------------------------------------- derivatives of F
@pytest.mark.parametrize("p", [1.5, 2.0, 4.0, 10.0, 20.0, 200.0])
def test_gradient_three_ways(p):
    """grad F == jacfwd == jacrev == FD, near faces, edges, corners of the bent body,
    near its origin, for curvature 0, within 1e-9 of 0, and bent both ways."""
    for k in CURVATURES:
        body = BentCuboid(HL, k, p)
        v = np.asarray(_bend(body, unbent_probe_points(HL, p)))
        g = np.asarray(_grad(body, v))
        assert np.all(np.isfinite(g))
        size = np.maximum(np.max(np.abs(g), axis=-1, keepdims=True), 1.0)
        # rounding in (a / N)^(p-1) grows like p * eps; the chain through B^{-1} adds a few
        tol = max(8 * p * EPS, 1e-13)
        for ad in (_ad_fwd(body, v), _ad_rev(body, v)):
            assert np.all(np.abs(np.asarray(ad) - g) <= tol * size), k
        fd = fd_grad(lambda q, body=body: _level(body, q), v, fd_step(v, k, p))
        err = np.abs(fd - g) / size
        assert np.all(err <= 1e-8), (k, float(err.max()))


@pytest.mark.parametrize("p", [2.0, 4.0, 20.0, 200.0])
def test_hessian_three_ways(p):
    """Hessian of F (p >= 2) == jacfwd(jacrev) == FD of the AD gradient."""
    for k in [0.0, 1e-9, -1e-12, K_FIG, -0.9]:
        body = BentCuboid(HL, k, p)
        u = unbent_probe_points(HL, p, seed=9)
        if p == 2.0:
            # AD of |t|^2 through sign(0) = 0 drops the second derivative at t = 0:
            # move exact zeros off 0 (same number of points, so nothing recompiles)
            u = np.where(u == 0.0, 1e-3, u)
        v = np.asarray(_bend(body, u))
        hs = np.asarray(_hess(body, v))
        assert np.all(np.isfinite(hs))
        h = fd_step(v, k, p)
        size = np.maximum(np.max(np.abs(hs), axis=(1, 2)), 1e-4 / h)[:, None, None]
        err = np.abs(np.asarray(_ad_hess(body, v)) - hs)
        assert np.all(err <= max(20 * p * EPS, 1e-13) * size), (k, float(np.max(err / size)))
        fd = fd_grad(lambda q, body=body: _ad_grad(body, q), v, h)
        err = np.abs(fd - hs)
        assert np.all(err <= 3e-9 * size), (k, float(np.max(err / size)))
        np.testing.assert_allclose(hs, np.swapaxes(hs, 1, 2), rtol=0, atol=1e-12 * size.max())


def test_automatic_derivatives_accurate_at_bend_half_angle_pi_over_2():
    """Regression: where |kappa u_x| -> pi / 2 (1 + kappa y -> 0+, reachable for the
    paper's (5, 1, 1) robot with |kappa| > pi / 10), AD of the level through the old
    series branch s atan(t) / t lost every digit. jax.grad in v must equal the closed
    form and d/dkappa must equal central differences."""
    hl = np.array([5.0, 1.0, 1.0])
    for k in (0.6, -0.6):
        body = BentCuboid(hl, k, 10.0)
        ux = np.pi / 2 / abs(k) + np.array([-1e-3, -1e-7, -1e-12, 1e-12, 1e-7, 1e-3, 0.0])
        u = np.stack([ux, np.full_like(ux, 0.3), np.full_like(ux, 0.2)], -1)
        u = np.concatenate([u, u * [-1, 1, 1]])
        v = np.asarray(_bend(body, u))
        assert np.min(np.abs(1 + k * v[:, 1])) < 1e-12
        g = np.asarray(_grad(body, v))
        np.testing.assert_allclose(_ad_rev(body, v), g, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(_ad_fwd(body, v), g, rtol=1e-13, atol=1e-14)
        dk = np.asarray(_level_dk(k, hl, 10.0, v))
        np.testing.assert_allclose(dk, fd_curvature(hl, k, 10.0, v, 1e-5), rtol=1e-8, atol=1e-9)


def test_angle_formula_switch_at_small_curvature_is_seamless():
    """unbend switches (on the scalar kappa) from the series form to atan2 / kappa at
    |kappa| = 0.05: values on both sides equal the reference, d/dkappa (AD) equals
    central differences across the switch, and a vmap over kappa (where the switch
    becomes a per-element select) gives the same values."""
    rng = np.random.default_rng(12)
    v = rng.uniform(-1.2, 1.2, (14, 3)) * HL
    for k in (0.05 - 1e-9, 0.05, 0.05 + 1e-9, -0.05 + 1e-9, -0.05):
        f = np.asarray(_level_k(k, HL, 10.0, v))
        ref = np.array([ref_level(x, HL, k, 10.0) for x in v])
        np.testing.assert_allclose(f, ref, rtol=1e-13)
        dk = np.asarray(_level_dk(k, HL, 10.0, v))
        np.testing.assert_allclose(dk, fd_curvature(HL, k, 10.0, v, 1e-5), rtol=1e-7, atol=1e-9)
    ks = jnp.array([0.0, 0.01, 0.3, -0.6])
    batched = jax.vmap(lambda kk: _level_of_curvature(kk, HL, 10.0, v))(ks)
    for kk, row in zip(ks, np.asarray(batched), strict=True):
        np.testing.assert_allclose(row, _level_k(float(kk), HL, 10.0, v), rtol=1e-14)


# ----------------------------------------------------------------------------- stability
EXTREME = [0.0, 1e-300, -1e-300, 1.0, -2.5, 1e150, -1e300, 1e300]


@pytest.mark.parametrize("p", [200.0, 1000.0])
def test_no_overflow_anywhere(p):
    """Regression: the bent level was 0 ('inside') at |v| ~ 1e300 ((kappa x^2) overflowed
    to inf / inf = NaN, which the norm turned into 0). Level, gradient, Hessian finite;
    level equal to the definition reference."""
    pts = np.array(list(itertools.product(EXTREME, repeat=3)))
    for k in (K_FIG, -K_FIG, 1e-12, 0.0):
        body = BentCuboid(HL, k, p)
        f = np.asarray(_level(body, pts))
        g = np.asarray(_grad(body, pts))
        h = np.asarray(_hess(body, pts))
        assert np.all(np.isfinite(f)) and np.all(np.isfinite(g)) and np.all(np.isfinite(h))
        assert np.all(np.max(np.abs(g), axis=-1)[np.max(np.abs(pts), axis=-1) > 0] > 0.1)
        ref = np.array([ref_level(x, HL, k, p) for x in pts])
        np.testing.assert_allclose(f, ref, rtol=1e-13, atol=0)


def test_infinite_coordinates_have_level_inf():
    """The bend map's polar coordinates of a point with an infinite coordinate are
    inf - inf (NaN): the level was NaN; the body is bounded, so it is inf. A NaN
    coordinate still gives NaN. Small batches and the blocked path (> 2 blocks)."""
    inf = np.inf
    pts = np.array([[inf, 0, 0], [0, -inf, 0], [0, 0, inf], [-inf, inf, 1.0], [inf, np.nan, 0]])
    big = np.tile(pts, (2 * 50_000 // len(pts) + 1, 1))
    for k in (K_FIG, -K_FIG, 0.0):
        body = BentCuboid(HL, k, 10.0)
        for v in (pts, big):
            for f in (body.level(v), body.level_and_grad(v)[0]):
                f = np.asarray(f).reshape(-1, len(pts))
                assert np.all(f[:, :4] == inf) and np.all(np.isnan(f[:, 4]))


def test_centre_of_curvature_is_finite():
    """R_T = 0 (outside every valid body): guarded, finite values and derivatives."""
    body = BentCuboid(HL, K_FIG, 10.0)
    c = np.zeros((14, 3))  # the batch size used elsewhere in this file: no new compile
    c[:, 1] = -1.0 / K_FIG
    c[:, 2] = np.linspace(-1, 1, 14)
    for fn in (_level, _grad, _ad_fwd, _ad_rev):
        assert np.all(np.isfinite(np.asarray(fn(body, c))))
    assert np.all(np.asarray(_level(body, c)) > 1.0)


# ----------------------------------------------------------------------------- Remark 1, Prop. 2
def lp_volume(hl, p):
    """Closed-form volume of the Lp unit ball: 8 s1 s2 s3 Gamma(1+1/p)^3 / Gamma(1+3/p)."""
    return 8.0 * np.prod(hl) * math.gamma(1 + 1 / p) ** 3 / math.gamma(1 + 3 / p)


@pytest.mark.parametrize(
    ("hl", "k", "p"),
    [((5.0, 1.0, 1.0), 0.5, 10.0), ((5.0, 1.0, 1.0), -0.5, 10.0), ((2.0, 1.0, 1.0), 0.75, 4.0)],
)
def test_remark1_volume_invariant_under_bending(hl, k, p):
    """Monte Carlo volume of the bent and the unbent Lp bodies against the closed form,
    within 4 standard errors (10^6 samples each)."""
    hl = np.array(hl)
    exact = lp_volume(hl, p)
    rng = np.random.default_rng(10)
    n = 1_000_000
    results = {}
    for name, body in (("bent", BentCuboid(hl, k, p)), ("unbent", Cuboid(hl, p))):
        # The Lp body lies in the real (bent) box, whose x-y extent is attained on its
        # boundary arcs and end segments: sample those (DESIGN.md's B, in numpy).
        kk = k if name == "bent" else 1e-300
        t = np.linspace(-1, 1, 4001)
        ux = np.concatenate([t * hl[0], t * hl[0], np.full_like(t, hl[0]), -np.full_like(t, hl[0])])
        uy = np.concatenate([np.full_like(t, hl[1]), -np.full_like(t, hl[1]), t * hl[1], t * hl[1]])
        bx = -(1 + kk * uy) * ux * np.sinc(kk * ux / np.pi)
        by = uy * np.cos(kk * ux) - 0.5 * kk * ux**2 * np.sinc(kk * ux / (2 * np.pi)) ** 2
        lo = np.array([bx.min(), by.min(), -hl[2]]) - 1e-3
        hi = np.array([bx.max(), by.max(), hl[2]]) + 1e-3
        box = float(np.prod(hi - lo))
        pts = lo + (hi - lo) * rng.random((n, 3))
        frac = float(np.mean(np.asarray(_level(body, pts)) <= 1.0))
        vol = box * frac
        se = box * math.sqrt(frac * (1 - frac) / n)
        results[name] = (vol, se)
        assert abs(vol - exact) <= 4 * se, (name, vol, exact, se)
    # the test can tell: the real (p = inf) box volume 8 s1 s2 s3 is many errors away
    vol, se = results["bent"]
    assert abs(vol - 8 * np.prod(hl)) > 10 * se


_centerline = jax.jit(lambda sh: sh.centerline(20001))


@pytest.mark.parametrize("k", [0.5, -0.5, K_FIG, 1e-9, 0.0, -0.999 * math.pi / 5])
def test_proposition2_centerline_length_and_arc(k):
    """Prop. 2 / Cor. 2: the centreline is an arc of radius 1/|kappa| about (0, -1/kappa),
    through the origin, of length 2 sigma_1 (the sampled polyline), spanning the polar
    angles sign(kappa) pi/2 -+ theta_kappa / 2 (theta_kappa = 2 sigma_1 |kappa|), and
    its ends B(+-sigma_1, 0, 0) lie on the level set F = 1."""
    hl = np.array([5.0, 1.0, 1.0])
    body = BentCuboid(hl, k, 10.0)
    n = 20001
    c = np.asarray(_centerline(body))
    assert c.shape == (n, 3)
    length = np.sum(np.linalg.norm(np.diff(c, axis=0), axis=-1))
    assert length == pytest.approx(2 * hl[0], rel=1e-8)
    np.testing.assert_allclose(c[n // 2], 0.0, atol=1e-15)
    np.testing.assert_array_equal(c[:, 2], 0.0)
    if abs(k) > 1e-6:
        centre = np.array([0.0, -1.0 / k])
        d = c[:, :2] - centre
        np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0 / abs(k), rtol=1e-12)
        # the origin sits at polar angle sign(k) pi / 2 about the centre; the ends at
        # -+ theta_k / 2 from it (angles measured from the origin's direction m)
        m = d[n // 2] / np.linalg.norm(d[n // 2])
        assert np.arctan2(m[1], m[0]) == pytest.approx(np.sign(k) * np.pi / 2, abs=1e-15)
        phi = np.arctan2(m[0] * d[:, 1] - m[1] * d[:, 0], d @ m)
        theta_k = 2 * hl[0] * abs(k)
        np.testing.assert_allclose(sorted(phi[[0, -1]]), [-theta_k / 2, theta_k / 2], atol=1e-10)
        assert np.all(np.abs(phi) <= theta_k / 2 + 1e-12)
    else:
        np.testing.assert_allclose(np.abs(c[[0, -1], 0]), hl[0], rtol=1e-8)
    f = np.asarray(_level(body, c))
    np.testing.assert_allclose(f[[0, -1]], 1.0, rtol=1e-14)
    assert np.all(f[1:-1] < 1.0)


# ----------------------------------------------------------------------------- corners, surface
@pytest.mark.parametrize("k", [K_FIG, -K_FIG, 0.0])
def test_corners_are_the_bent_box_corners(k):
    """xi_i (z = +s3), chi_i (z = -s3): on the inner / outer arcs of radius 1/|k| -+ s2,
    at polar angles -+ theta_k / 2 from the symmetry axis; outside the Lp body
    (F = 3^(1/p) > 1), on the surface of the enclosing model."""
    p = 10.0
    body = BentCuboid(HL, k, p)
    cs = np.asarray(body.corners())
    assert cs.shape == (8, 3)
    np.testing.assert_array_equal(cs[:4, 2], HL[2])
    np.testing.assert_array_equal(cs[4:, 2], -HL[2])
    np.testing.assert_allclose(cs[:4], cs[4:] * [1, 1, -1], atol=1e-15)
    if k != 0.0:
        centre = np.array([0.0, -1.0 / k])
        r = np.linalg.norm(cs[:, :2] - centre, axis=-1)
        assert sorted(np.round(r, 12)) == sorted(
            np.round([1 / abs(k) + s * HL[1] for s in (1, 1, -1, -1)] * 2, 12)
        )
        phi = np.arctan2(cs[:, 0] - centre[0], np.sign(k) * (cs[:, 1] - centre[1]))
        np.testing.assert_allclose(np.abs(phi), HL[0] * abs(k), atol=1e-12)
    else:
        np.testing.assert_allclose(np.abs(cs), np.broadcast_to(HL, (8, 3)), atol=0)
    np.testing.assert_allclose(_level(body, cs), 3.0 ** (1 / p), rtol=1e-13)
    enc = BentCuboid.enclosing(HL, k, p)
    np.testing.assert_allclose(_level(enc, cs), 1.0, rtol=1e-13)


def test_enclosing_bent_model_contains_the_real_bent_box():
    """Samples of the real bent box (the bend of a dense grid of the straight box)."""
    for k, p in ((K_FIG, 10.0), (-0.6, 50.0), (0.0, 200.0)):
        enc = BentCuboid.enclosing(HL, k, p)
        plain = BentCuboid(HL, k, p)
        g = np.linspace(-1, 1, 21)
        u = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) * HL
        v = _bend(plain, u)
        assert np.all(np.asarray(_level(enc, v)) <= 1.0 + 1e-12)
        assert np.any(np.asarray(_level(plain, v)) > 1.0)  # the plain model does not


_grid_and_radius = jax.jit(lambda sh: (sh.surface_grid(7), sh.bounding_radius()))
_contains = jax.jit(lambda sh, v: sh.contains(v))
_unbent_surface = jax.jit(lambda sh: sh.unbent().surface_points(7))


def test_surface_grid_shape_and_bounding_radius():
    for k in (K_FIG, -0.9, 0.0):
        body = BentCuboid(HL, k, 20.0)
        grid, r = _grid_and_radius(body)
        grid, r = np.asarray(grid), float(r)
        assert grid.shape == (6, 7, 7, 3)
        box = np.random.default_rng(11).uniform(-1, 1, (400, 3)) * HL  # the real box
        assert np.all(np.linalg.norm(grid, axis=-1) <= r)
        assert np.all(np.linalg.norm(np.asarray(_bend(body, box)), axis=-1) <= r)
        u = np.asarray(_unbent_surface(body))
        assert np.asarray(_contains(body, _bend(body, 0.999 * u))).all()
        assert not np.asarray(_contains(body, _bend(body, 1.001 * u))).any()
        unbent = body.unbent()
        assert isinstance(unbent, Cuboid)
        np.testing.assert_array_equal(unbent.half_lengths, HL)
        assert float(unbent.p) == 20.0


def test_level_broadcasts_batch_dimensions():
    body = BentCuboid(HL, K_FIG, 10.0)
    v = jax.ShapeDtypeStruct((2, 4, 3), jnp.float64)
    for fn, shape in (
        (body.level, (2, 4)),
        (body.grad, (2, 4, 3)),
        (body.hess, (2, 4, 3, 3)),
        (body.bend, (2, 4, 3)),
        (body.unbend, (2, 4, 3)),
        (body.bend_jacobian, (2, 4, 3, 3)),
        (body.unbend_jacobian, (2, 4, 3, 3)),
    ):
        assert jax.eval_shape(fn, v).shape == shape
