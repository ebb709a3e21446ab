"""The weighted Lp norm kernel (paper Definition 1; DESIGN.md item 5).

References used here, none of which shares code with lpjax.geometry.lp:

* a 60-digit ``decimal`` evaluation of N(x) = (sum (|x_i| / sigma_i)^p)^(1/p) and of
  its gradient sign(x_i) / sigma_i (a_i / N)^(p-1), straight from the definition
  (``decimal`` has an exponent range of 10^+-999999999, so x^1000 never overflows);
* ``jax.jacfwd`` and ``jax.jacrev`` of ``lp_norm`` (automatic differentiation of the
  value, not of the closed-form gradient);
* fourth-order central finite differences of the value.
"""

from __future__ import annotations

import decimal
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lpjax  # noqa: F401  (x64)
from lpjax.geometry import lp, lp_norm, lp_norm_and_grad, lp_norm_grad, lp_norm_hess, paper

EPS = float(np.finfo(np.float64).eps)
CTX = decimal.Context(prec=60, Emax=decimal.MAX_EMAX, Emin=decimal.MIN_EMIN)
SIGMA = np.array([2.0, 1.0, 0.5])
P_GRAD = [1.5, 2.0, 4.0, 10.0, 20.0, 200.0]
P_HESS = [2.0, 4.0, 10.0, 20.0, 200.0]

_norm = jax.jit(lp_norm)
_grad = jax.jit(lp_norm_grad)
_hess = jax.jit(lp_norm_hess)
# Automatic derivatives of the *value*: independent of the closed-form gradient.
_ad_fwd = jax.jit(jax.vmap(jax.jacfwd(lp_norm), in_axes=(0, None, None)))
_ad_rev = jax.jit(jax.vmap(jax.jacrev(lp_norm), in_axes=(0, None, None)))
_ad_hess_fwd = jax.jit(jax.vmap(jax.jacfwd(jax.jacfwd(lp_norm)), in_axes=(0, None, None)))
_ad_hess_rev = jax.jit(jax.vmap(jax.jacrev(jax.jacrev(lp_norm)), in_axes=(0, None, None)))
_ad_grad = jax.jit(jax.vmap(jax.grad(lp_norm), in_axes=(0, None, None)))


# ----------------------------------------------------------------------------- references
def ref_norm_grad(x, sigma, p):
    """N(x) and dN/dx in 60-digit decimal arithmetic, from Definition 1."""
    a = [
        CTX.divide(abs(decimal.Decimal(float(xi))), decimal.Decimal(float(s)))
        for xi, s in zip(x, sigma, strict=True)
    ]
    dp = decimal.Decimal(float(p))
    total = decimal.Decimal(0)
    for ai in a:
        total = CTX.add(total, CTX.power(ai, dp))
    if total == 0:
        return 0.0, np.zeros(len(x))
    n = CTX.power(total, CTX.divide(1, dp))
    g = []
    for xi, ai, s in zip(x, a, sigma, strict=True):
        gi = decimal.Decimal(0) if ai == 0 else CTX.power(CTX.divide(ai, n), CTX.subtract(dp, 1))
        g.append(float(np.sign(xi)) * float(CTX.divide(gi, decimal.Decimal(float(s)))))
    return float(n), np.array(g)


def fd_gradient(f, pts, h):
    """Fourth-order central differences of f (batched, (K, 3) -> (K,)) with steps h (K,)."""
    k = pts.shape[0]
    eye = np.eye(3)
    offsets = np.array([-2.0, -1.0, 1.0, 2.0])
    weights = np.array([1.0, -8.0, 8.0, -1.0]) / 12.0
    probe = pts[:, None, None, :] + (
        offsets[None, None, :, None] * h[:, None, None, None] * eye[None, :, None, :]
    )
    vals = np.asarray(f(probe.reshape(-1, 3))).reshape(k, 3, 4)
    return np.einsum("kio,o->ki", vals, weights) / h[:, None]


def fd_jacobian(f, pts, h):
    """Fourth-order central differences of a vector function f: (K, 3) -> (K, 3)."""
    k = pts.shape[0]
    eye = np.eye(3)
    offsets = np.array([-2.0, -1.0, 1.0, 2.0])
    weights = np.array([1.0, -8.0, 8.0, -1.0]) / 12.0
    probe = pts[:, None, None, :] + (
        offsets[None, None, :, None] * h[:, None, None, None] * eye[None, :, None, :]
    )
    vals = np.asarray(f(probe.reshape(-1, 3))).reshape(k, 3, 4, 3)
    # [k, j (direction), o, i (component)] -> d g_i / d x_j
    return np.einsum("kjoi,o->kij", vals, weights) / h[:, None, None]


# ----------------------------------------------------------------------------- point sets
def _unit_surface(dirs, sigma, p):
    """Radially project directions onto the unit Lp sphere (numpy, from the definition)."""
    n = (np.sum(np.abs(dirs / sigma) ** p, axis=-1)) ** (1.0 / p)
    return dirs / n[:, None]


def derivative_points(sigma, p, seed=0):
    """Points near faces, edges, corners, the origin, inside and outside, shape (K, 3).

    For p < 2 the second derivative of |t|^p is unbounded at t = 0, which spoils
    finite differences within a step of a vanishing coordinate, so small
    tangential offsets there are either exactly 0 or well above the step.
    """
    rng = np.random.default_rng(seed)
    small = [0.0, 1e-2, 0.1] if p < 2 else [0.0, 1e-9, 1e-6, 1e-3, 0.1]
    dirs = []
    for axis in range(3):  # face centres and points just off them, tangentially
        others = [i for i in range(3) if i != axis]
        for sgn in (1.0, -1.0):
            for d1, d2 in itertools.product(small, repeat=2):
                d = np.zeros(3)
                d[axis] = sgn
                d[others[0]], d[others[1]] = d1 * sigma[others[0]], -d2 * sigma[others[1]]
                dirs.append(d * np.where(np.arange(3) == axis, sigma, 1.0))
    for axis in range(3):  # edges: two coordinates at the box value, the third varied
        for s1, s2 in itertools.product((1.0, -1.0), repeat=2):
            for t in (0.0, 0.3, 0.99):
                d = np.full(3, t) * sigma
                others = [i for i in range(3) if i != axis]
                d[others[0]], d[others[1]] = s1 * sigma[others[0]], s2 * sigma[others[1]]
                dirs.append(d)
    for signs in itertools.product((1.0, -1.0), repeat=3):  # corners, and nearly corners
        c = np.array(signs) * sigma
        dirs.append(c)
        dirs.append(c * (1.0 + 1e-3 * rng.standard_normal(3)))
    dirs = np.array(dirs)
    surf = _unit_surface(dirs, sigma, p)
    pts = [surf, 0.97 * surf, 1.05 * surf]
    pts.append(rng.standard_normal((20, 3)) * 2.0)
    # near the origin: the gradient is homogeneous of degree 0, the Hessian of -1
    pts.append(surf[::7] * 1e-6)
    pts.append(surf[::11] * 1e-150)
    return np.concatenate(pts)


# ----------------------------------------------------------------------------- values
EXTREME = [0.0, 1e-300, -1e-300, 1e-150, 1.0, -3.7, 1e150, 1e300, -1e300]


@pytest.mark.parametrize("p", [200.0, 1000.0])
def test_no_overflow_or_underflow_anywhere(p):
    """Every combination of 0, 1e-300, 1e-150, O(1), 1e150, 1e300 (both signs):
    level and gradient are finite and equal the 60-digit reference."""
    pts = np.array(list(itertools.product(EXTREME, repeat=3)))
    n = np.asarray(_norm(pts, SIGMA, p))
    g = np.asarray(_grad(pts, SIGMA, p))
    h = np.asarray(_hess(pts, SIGMA, p))
    assert np.all(np.isfinite(n)) and np.all(np.isfinite(g))
    # Hessian ~ p / N: finite wherever (p - 1) / N is representable (N >= 1e-300 here).
    assert np.all(np.isfinite(h))
    for x, ni, gi in zip(pts, n, g, strict=True):
        rn, rg = ref_norm_grad(x, SIGMA, p)
        assert ni == pytest.approx(rn, rel=8 * EPS, abs=0.0), x
        # (a / N)^(p-1) amplifies the relative error of a / N by p - 1.
        np.testing.assert_allclose(gi, rg, rtol=4 * p * EPS, atol=1e-280, err_msg=str(x))


@pytest.mark.parametrize("p", [1.0, 1.5, 2.0, 3.0, 4.0, 10.0, 20.0, 200.0, 1000.0])
def test_value_and_gradient_match_decimal_reference(p):
    rng = np.random.default_rng(1)
    pts = rng.standard_normal((40, 3)) * np.exp(rng.uniform(-5, 5, (40, 1)))
    pts[:5, 0] = 0.0  # vanishing coordinates
    n = np.asarray(_norm(pts, SIGMA, p))
    g = np.asarray(_grad(pts, SIGMA, p))
    for x, ni, gi in zip(pts, n, g, strict=True):
        rn, rg = ref_norm_grad(x, SIGMA, p)
        assert ni == pytest.approx(rn, rel=8 * EPS)
        np.testing.assert_allclose(gi, rg, rtol=4 * max(p, 4.0) * EPS, atol=1e-300)


def test_large_p_tends_to_max_norm():
    """At p = 1000 N lies between max_i a_i and 3^(1/p) max_i a_i (L_inf limit)."""
    rng = np.random.default_rng(2)
    pts = rng.standard_normal((200, 3)) * 10.0 ** rng.uniform(-200, 200, (200, 1))
    n = np.asarray(_norm(pts, SIGMA, 1000.0))
    m = np.max(np.abs(pts) / SIGMA, axis=-1)
    assert np.all(n >= m * (1 - 2 * EPS))
    assert np.all(n <= m * 3.0 ** (1.0 / 1000.0) * (1 + 2 * EPS))


def test_origin_value_gradient_hessian_are_zero_and_finite():
    zero = np.zeros(3)
    for p in [1.0, 1.5, 2.0, 10.0, 200.0, 1000.0]:
        assert float(_norm(zero, SIGMA, p)) == 0.0
        np.testing.assert_array_equal(_grad(zero, SIGMA, p), zero)
        np.testing.assert_array_equal(_hess(zero, SIGMA, p), np.zeros((3, 3)))
        # the automatic derivatives of the value are finite (no NaN from 0/0) and 0
        np.testing.assert_array_equal(_ad_fwd(zero[None], SIGMA, p)[0], zero)
        np.testing.assert_array_equal(_ad_rev(zero[None], SIGMA, p)[0], zero)


def test_near_origin_gradient_finite_and_scale_free():
    """The gradient is homogeneous of degree 0: identical at x and 1e-300 x."""
    rng = np.random.default_rng(3)
    x = rng.standard_normal((30, 3))
    for p in [1.0, 1.5, 2.0, 200.0, 1000.0]:
        g1 = np.asarray(_grad(x, SIGMA, p))
        for scale in (1e-12, 1e-150, 1e-300):
            gs = np.asarray(_grad(x * scale, SIGMA, p))
            ad = np.asarray(_ad_rev(x * scale, SIGMA, p))
            assert np.all(np.isfinite(gs)) and np.all(np.isfinite(ad))
            np.testing.assert_allclose(gs, g1, rtol=4 * p * EPS, atol=1e-280)
            if scale > 1e-300:
                # (At 1e-300 reverse-mode AD forms the cotangent m r^(p-1), which XLA
                # flushes to zero as a subnormal before the division by m: the
                # closed form above is the robust one.)
                np.testing.assert_allclose(ad, g1, rtol=4 * p * EPS, atol=1e-14)


def test_hessian_tiny_norm_has_no_nan():
    """Regression: (p - 1) / N overflowed for N ~ 1e-307 and inf * 0 gave NaN."""
    pts = np.array([[1e-307, 0.0, 0.0], [1e-306, 1e-307, 0.0], [3e-307, -3e-307, 1e-307]])
    for p in [2.0, 10.0, 200.0]:
        h = np.asarray(_hess(pts, np.ones(3), p))
        assert not np.any(np.isnan(h))
        # H(x) = H(x / |x|) / |x| (homogeneous of degree -1), where representable
        h1 = np.asarray(_hess(pts * 1e300, np.ones(3), p)) * 1e300
        finite = np.isfinite(h)
        np.testing.assert_allclose(h[finite], h1[finite], rtol=1e-12, atol=0)


HUGE = [0.0, -1.0, 1e300, 5e307, -8e307]


@pytest.mark.parametrize("p", [1.5, 4.0, 200.0, 1000.0])
def test_points_beyond_2_to_the_1022(p):
    """Regression: XLA:CPU divides a vector by m as a product with 1 / m, which is
    subnormal (flushed to 0) for m > 2^1022 ~ 4.5e307: there every r_i was 0 and
    N = 0, a point at 1e308 reported at the centre. Values and gradients equal the
    60-digit reference; N overflows to inf only where the reference does."""
    pts = np.array(list(itertools.product(HUGE, repeat=3)))
    n = np.asarray(_norm(pts, SIGMA, p))
    g = np.asarray(_grad(pts, SIGMA, p))
    h = np.asarray(_hess(pts, SIGMA, p))
    assert not np.any(np.isnan(h))
    for x, ni, gi in zip(pts, n, g, strict=True):
        rn, rg = ref_norm_grad(x, SIGMA, p)
        if rn > np.finfo(np.float64).max:
            assert ni == np.inf, x
        else:
            assert ni == pytest.approx(rn, rel=8 * EPS, abs=0.0), x
        # At p = 1.5, r_i ~ 1e-300 gives r_i^(p-1) = exp(-345): the exp carries the
        # log's absolute rounding (~1e-13), so the relative error floor is ~300 eps.
        # A ratio r_i below the smallest normal number is flushed to 0 by XLA:CPU, so
        # the gradient's absolute error is up to tiny^(p-1) (1.5e-154 at p = 1.5).
        rtol = max(4 * p, 300.0) * EPS
        atol = max(1e-280, 1.01 * np.finfo(np.float64).tiny ** (p - 1.0))
        np.testing.assert_allclose(gi, rg, rtol=rtol, atol=atol, err_msg=str(x))


@pytest.mark.parametrize("p", [1.0, 1.5, 2.0, 200.0, 1000.0])
def test_infinite_coordinates(p):
    """N = inf (it was inf / inf = NaN); the gradient is the limit along the one
    infinite coordinate (sign / sigma there, and for p = 1 the constant sign(x) /
    sigma), finite with several; the Hessian (~ 1 / N) is 0; NaN still propagates."""
    inf = np.inf
    one = np.array([[inf, 0.0, 0.0], [-inf, 3.0, 1.0], [2.0, -1e300, -inf]])
    several = np.array([[inf, -inf, 0.0], [inf, inf, -inf]])
    pts = np.concatenate([one, several])
    n = np.asarray(_norm(pts, SIGMA, p))
    g = np.asarray(_grad(pts, SIGMA, p))
    h = np.asarray(_hess(pts, SIGMA, p))
    assert np.all(n == inf)
    assert np.all(np.isfinite(g)) and np.all(h == 0.0)
    if p == 1.0:
        expected = np.sign(one) / SIGMA
    else:
        expected = np.where(np.isinf(one), np.sign(one) / SIGMA, 0.0)
    np.testing.assert_array_equal(g[: len(one)], expected)
    nan = np.array([[inf, np.nan, 0.0]])
    assert np.isnan(float(_norm(nan, SIGMA, p)[0]))
    assert np.all(np.isnan(np.asarray(_grad(nan, SIGMA, p))))


def test_p1_hessian_on_a_coordinate_plane_is_inf_not_nan():
    """For p = 1 the factor (p - 1) = 0 met the unbounded t^(p-2) of a vanishing
    coordinate: 0 * inf = NaN. Unbounded there, as for every p < 2; 0 elsewhere."""
    for p in (1.0, 1.5):
        h = np.asarray(_hess(np.array([1.0, -2.0, 0.0]), SIGMA, p))
        assert h[2, 2] == np.inf and not np.any(np.isnan(h))
    np.testing.assert_array_equal(_hess(np.array([1.0, -2.0, 0.5]), SIGMA, 1.0), np.zeros((3, 3)))


def test_nan_input_propagates():
    """A NaN point must not be reported as the origin (level 0, 'inside')."""
    x = np.array([np.nan, 1.0, 0.0])
    assert np.isnan(float(_norm(x, SIGMA, 10.0)))
    assert np.all(np.isnan(np.asarray(_grad(x, SIGMA, 10.0))))


def test_broadcasting_of_sigma_and_p():
    rng = np.random.default_rng(4)
    x = rng.standard_normal((4, 5, 3))
    sig = rng.uniform(0.5, 2.0, (5, 3))
    p = np.array([1.5, 2.0, 10.0, 200.0])[:, None] * np.ones((4, 5))
    out = np.asarray(lp_norm(x, sig, p))
    assert out.shape == (4, 5)
    for i, j in itertools.product(range(4), range(5)):
        rn, _ = ref_norm_grad(x[i, j], sig[j], p[i, j])
        assert out[i, j] == pytest.approx(rn, rel=8 * EPS)
    with pytest.raises(ValueError, match="batch dimensions do not broadcast"):
        lp_norm(np.ones((4, 3)), np.ones((5, 3)), 2.0)


# ----------------------------------------------------------------------------- derivatives
def _scale(pts):
    return np.maximum(np.max(np.abs(pts), axis=-1), 1e-300)


@pytest.mark.parametrize("p", P_GRAD)
def test_gradient_three_ways(p):
    """Closed-form gradient == jacfwd == jacrev == 4th-order central differences."""
    pts = derivative_points(SIGMA, p)
    g = np.asarray(_grad(pts, SIGMA, p))
    fwd = np.asarray(_ad_fwd(pts, SIGMA, p))
    rev = np.asarray(_ad_rev(pts, SIGMA, p))
    assert np.all(np.isfinite(g))
    # rounding in (a / N)^(p-1) grows like p * eps
    tol = 8 * max(p, 4.0) * EPS
    np.testing.assert_allclose(fwd, g, rtol=tol, atol=tol)
    np.testing.assert_allclose(rev, g, rtol=tol, atol=tol)
    # N is positively homogeneous of degree 1, so the natural step is relative to |x|.
    h = 1e-4 * _scale(pts) / min(p, 20.0)
    fd = fd_gradient(lambda q: _norm(q, SIGMA, p), pts, h)
    np.testing.assert_allclose(fd, g, rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("p", P_HESS)
def test_hessian_three_ways(p):
    """Closed-form Hessian == jacfwd(jacfwd) == jacrev(jacrev) == FD of the AD gradient.

    Checked for p >= 2 only: for p < 2 it is unbounded where a coordinate vanishes.
    """
    pts = derivative_points(SIGMA, p, seed=5)
    hs = np.asarray(_hess(pts, SIGMA, p))
    assert np.all(np.isfinite(hs))
    # Scale of the comparison: |H|, floored by the natural scale 1 / (|x| sigma_min) of a
    # function homogeneous of degree -1 (H is exactly 0 at face centres for p > 2).
    size = np.maximum(
        np.max(np.abs(hs), axis=(-1, -2), keepdims=True),
        1.0 / (_scale(pts) * SIGMA.min())[:, None, None],
    )
    # AD differentiates |t| at t = 0 through sign(0) = 0, which drops the second
    # derivative of |t|^2 at a vanishing coordinate: for p = 2 compare AD only
    # where no coordinate is exactly 0 (FD below covers those points).
    ad_ok = np.all(pts != 0.0, axis=-1) if p == 2.0 else np.ones(len(pts), bool)
    for ref in (_ad_hess_fwd(pts, SIGMA, p), _ad_hess_rev(pts, SIGMA, p)):
        err = np.abs(np.asarray(ref) - hs)[ad_ok]
        assert np.all(err <= 1e-12 * size[ad_ok]), float(np.max(err / size[ad_ok]))
    h = 1e-4 * _scale(pts) / min(p, 20.0)
    fd = fd_jacobian(lambda q: _ad_grad(q, SIGMA, p), pts, h)
    err = np.abs(fd - hs)
    assert np.all(err <= 1e-9 * size), float(np.max(err / size))
    # Euler: N homogeneous of degree 1 => H x = 0 and x . grad N = N.
    hx = np.einsum("kij,kj->ki", hs, pts)
    assert np.all(np.abs(hx) <= 1e-12 * size[..., 0] * _scale(pts)[:, None])


def test_hessian_unbounded_below_p2_is_inf_not_nan():
    """Documented limitation: p < 2, a vanishing coordinate gives +inf on the diagonal."""
    h = np.asarray(_hess(np.array([1.0, 0.0, 0.5]), SIGMA, 1.5))
    assert np.isposinf(h[1, 1]) and not np.any(np.isnan(h))


def test_gradient_with_respect_to_sigma_and_p():
    """Shape parameters are differentiable too (used by the planner for sigma / kappa)."""
    rng = np.random.default_rng(6)
    pts = rng.standard_normal((6, 3))
    for p in [2.0, 10.0, 200.0]:
        for x in pts:
            gs = np.asarray(jax.grad(lp_norm, argnums=1)(x, SIGMA, p))
            gp = float(jax.grad(lp_norm, argnums=2)(x, SIGMA, p))
            # dN/dsigma_i = -a_i / sigma_i (a_i / N)^(p-1) (N depends on x_i / sigma_i)
            _, rg = ref_norm_grad(x, SIGMA, p)
            np.testing.assert_allclose(gs, -rg * x / SIGMA, rtol=1e-11, atol=1e-300)
            hp = 1e-4 * p
            fd = (
                -float(lp_norm(x, SIGMA, p + 2 * hp))
                + 8 * float(lp_norm(x, SIGMA, p + hp))
                - 8 * float(lp_norm(x, SIGMA, p - hp))
                + float(lp_norm(x, SIGMA, p - 2 * hp))
            ) / (12 * hp)
            assert gp == pytest.approx(fd, rel=1e-6, abs=1e-12)


# ----------------------------------------------------------------------------- paper's V
def test_literal_v_is_the_norm_gradient_on_the_surface_but_overflows():
    """Eqn V_regular (x^(p-1) / sigma^p) equals dN/dx on N = 1; off it, at p = 200,
    it overflows or underflows while the normalised gradient stays O(1)."""
    rng = np.random.default_rng(7)
    for p in [4.0, 10.0, 200.0]:
        surf = _unit_surface(rng.standard_normal((50, 3)), SIGMA, p)
        lit = np.asarray(paper.v_literal(surf, SIGMA, p))
        np.testing.assert_allclose(lit, _grad(surf, SIGMA, p), rtol=1e-12, atol=1e-300)
    far = np.array([[40.0, 1.0, 0.5], [1e-3, 2e-3, 1e-3]])
    lit = np.asarray(paper.v_literal(far, SIGMA, 200.0))
    assert np.isinf(lit[0, 0]) and np.all(lit[1] == 0.0)
    g = np.asarray(_grad(far, SIGMA, 200.0))
    assert np.all(np.isfinite(g)) and np.all(np.linalg.norm(g, axis=-1) > 0.1)


def test_shapes_of_outputs():
    x = jnp.ones((2, 3, 3))
    assert lp_norm(x, SIGMA, 4.0).shape == (2, 3)
    assert lp_norm_grad(x, SIGMA, 4.0).shape == (2, 3, 3)
    assert lp_norm_hess(x, SIGMA, 4.0).shape == (2, 3, 3, 3)


@pytest.mark.parametrize("p", [2.0, 4.0, 200.0, 1000.0])
def test_integer_exponent_powering_matches_exp_log_path(p):
    """A scalar integer p takes exact binary powering; a batch of exponents takes
    exp(e log r). Both must agree (value, gradient, Hessian, d/dp) to rounding, and
    p one ulp-ish away from the integer (general path) must be continuous with it."""
    rng = np.random.default_rng(7)
    pts = rng.standard_normal((64, 3)) * np.exp(rng.uniform(-3, 3, (64, 1)))
    pts[:4, 1] = 0.0
    batch_p = np.full(64, p)  # p.ndim > 0: the exp/log path
    for f, rtol in ((_norm, 4 * EPS), (_grad, 8 * p * EPS), (_hess, 16 * p * EPS)):
        fast = np.asarray(f(pts, SIGMA, p))
        general = np.asarray(f(pts, SIGMA, batch_p))
        np.testing.assert_allclose(fast, general, rtol=rtol, atol=1e-300)
    near = np.asarray(_norm(pts, SIGMA, p * (1.0 + 1e-12)))
    np.testing.assert_allclose(np.asarray(_norm(pts, SIGMA, p)), near, rtol=1e-10)
    # dN/dp: per point through vmap (scalar p inside), and as the gradient of the sum
    # over a batch of exponents (one exponent per point: the exp/log path).
    dndp = jax.vmap(jax.grad(lp_norm, argnums=2), in_axes=(0, None, None))(pts, SIGMA, p)
    dndp_batch = jax.grad(lambda q: jnp.sum(lp_norm(pts, SIGMA, q)))(batch_p)
    np.testing.assert_allclose(
        np.asarray(dndp), np.asarray(dndp_batch), rtol=8 * p * EPS, atol=1e-300
    )


def _sub_jaxprs(eqn):
    """The jaxprs in an equation's parameters (cond branches, jit bodies, loop bodies)."""
    for param in eqn.params.values():
        for sub in param if isinstance(param, (tuple, list)) else (param,):
            inner = getattr(sub, "jaxpr", sub)
            if hasattr(inner, "eqns"):
                yield inner


def _conds(jaxpr, depth=0):
    """(depth, enclosing jaxpr) of each cond equation of a jaxpr, sub-jaxprs included;
    depth counts the conds around it."""
    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "cond":
            found.append((depth, jaxpr))
        for inner in _sub_jaxprs(eqn):
            found += _conds(inner, depth + (eqn.primitive.name == "cond"))
    return found


def _primitives(jaxpr):
    """Names of the primitives of a jaxpr and of its sub-jaxprs (the kernels' jitted
    helpers are ``jit`` equations whose body is a sub-jaxpr)."""
    names = set()
    for eqn in jaxpr.eqns:
        names.add(eqn.primitive.name)
        for inner in _sub_jaxprs(eqn):
            names |= _primitives(inner)
    return names


@pytest.mark.parametrize(
    "fn", [lp.norm_hoisted, lp.grad_hoisted, lp.norm_and_grad_hoisted], ids=["n", "g", "ng"]
)
def test_power_formula_is_chosen_once_around_the_whole_kernel(fn):
    """In the kernels of large batches (the shape methods' blocks) the integer /
    general choice of the powers is one run-time branch around the whole kernel (a
    branch inside splits XLA's fusion and writes its operands and results to
    memory), with none nested in it: beside the branch only scalars are computed. A
    batch of exponents takes exp(e log r) with no branch at all. Values equal the
    public functions' (which keep the per-power branch: faster to compile)."""
    pts = jnp.asarray(np.random.default_rng(3).standard_normal((40, 3)))
    public = {lp.norm_hoisted: lp_norm, lp.grad_hoisted: lp_norm_grad}
    ref = public.get(fn, lp_norm_and_grad)
    for p in (200.0, 7.5):
        for a, b in zip(jax.tree.leaves(jax.jit(fn)(pts, SIGMA, p)),
                        jax.tree.leaves(ref(pts, SIGMA, p)), strict=True):  # fmt: skip
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-15, atol=1e-300)
    pts = jnp.ones((5, 3))
    found = _conds(jax.make_jaxpr(fn)(pts, SIGMA, 200.0).jaxpr)
    assert [d for d, _ in found] == [0]
    beside = [e for e in found[0][1].eqns if e.primitive.name != "cond"]
    assert all(v.aval.shape == () for e in beside for v in e.outvars), beside
    (cond,) = [e for e in found[0][1].eqns if e.primitive.name == "cond"]
    for branch in cond.params["branches"]:  # the kernel from |x_i| and max_i on
        assert {"abs", "max"} <= _primitives(branch.jaxpr)
    assert _conds(jax.make_jaxpr(fn)(pts, SIGMA, jnp.full(5, 200.0)).jaxpr) == []
